"""``hil control --run-dir DIR`` (the controller alone, against ``hil emulate`` as another OS
process) and ``hil report DIR``: the report and plots of a controller-only run with the
scenario's ``[spec]`` verdicts."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from hil.core.config import load_scenario
from hil.testing import run_hil, scaled

from .conftest import MOTOR_STEP, EmulatorProcess, spec_of


def hil(*args: str) -> subprocess.CompletedProcess[str]:
    return run_hil(*args)


def test_a_controller_only_run_dir_makes_a_report(
    start_emulator: Callable[..., EmulatorProcess], tmp_path: Path
) -> None:
    spec = spec_of("loopback")
    emu = start_emulator(MOTOR_STEP, spec)
    run_dir = tmp_path / "ctl"
    done = hil(
        "control",
        str(MOTOR_STEP),
        "--bus",
        str(spec),
        "--duration",
        "0.3",
        "--run-dir",
        str(run_dir),
        "--frames",  # its own frames log
    )
    assert done.returncode == 0, done.stderr
    described = json.loads((run_dir / "run.json").read_text())
    assert described["controller_only"] is True
    assert described["exit_codes"] == {"controller": 0}
    assert not (run_dir / "truth.npz").exists()
    out = hil("report", str(run_dir), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["outcome"] == "ok", report["error"]
    assert report["controller_only"] is True
    assert report["cycles"] == 300
    # every [spec] target judged: the bus load too, from its own frames log
    assert set(load_scenario(MOTOR_STEP).spec) <= {v["target"] for v in report["verdicts"]}
    assert report["not_judged"] == []
    assert report["frames_logged"] > 300
    assert report["frames_log"]["bus_load_source"] == "frames log"  # no emulator's account here
    assert report["plots"]
    for plot in report["plots"]:
        assert (run_dir / plot["file"]).stat().st_size > 0
    assert (run_dir / "report.md").exists()
    # a second run directory where this one is would mix two runs: refused
    again = hil("control", str(MOTOR_STEP), "--bus", str(spec), "--run-dir", str(run_dir))
    assert again.returncode == 2
    assert "not empty" in again.stderr
    emu.stop()


def test_a_refused_start_up_is_a_failed_report(tmp_path: Path) -> None:
    run_dir = tmp_path / "ctl"
    # nobody on this bus: the start-up fails, the run directory says so
    done = hil(
        "control",
        *(str(MOTOR_STEP), "--bus", str(spec_of("loopback")), "--sdo-timeout", "0.1"),
        *("--run-dir", str(run_dir)),
    )
    assert done.returncode == 1
    described = json.loads((run_dir / "run.json").read_text())
    assert "no node answers" in described["failure"]
    report = json.loads(hil("report", str(run_dir), "--json").stdout)
    assert report["outcome"] == "failed"
    assert "no node answers" in report["error"]
    # no frames log: the targets that need one are named, not passed
    assert {"bus_load_peak_pct_max", "bus_load_mean_pct_max"} <= set(report["not_judged"])


def test_a_lockstep_run_slower_than_its_clock_shows_its_progress(
    start_emulator: Callable[..., EmulatorProcess], tmp_path: Path
) -> None:
    """The progress file (what the supervisor takes a hung controller by) follows the wall
    clock, not the loop's: a lockstep run whose emulator is stopped (SIGSTOP) most of the time,
    so that its 1000 cycles of 1 ms take seconds, still shows its cycles going by. (With 200
    cycles a fast loop did them in 0.97 s: some 11 cycles in each 3 ms the emulator runs.)"""
    spec = spec_of("loopback")
    emu = start_emulator(MOTOR_STEP, spec)
    progress = tmp_path / "progress"
    ctl = subprocess.Popen(
        [
            *(sys.executable, "-m", "hil", "control", str(MOTOR_STEP), "--bus", str(spec)),
            *("--duration", "1.0", "--progress", str(progress)),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen: list[int] = []
    try:
        deadline = time.monotonic() + scaled(60.0)
        while not progress.exists() and ctl.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)  # the start-up at full speed: its SDO answers are awaited
        started = time.monotonic()
        while ctl.poll() is None and time.monotonic() < deadline:
            os.kill(emu.proc.pid, signal.SIGSTOP)
            time.sleep(0.05)
            os.kill(emu.proc.pid, signal.SIGCONT)
            time.sleep(0.003)
            with contextlib.suppress(OSError, ValueError):
                done = int(progress.read_text().split()[0])
                if not seen or seen[-1] != done:
                    seen.append(done)
        took = time.monotonic() - started
    finally:
        os.kill(emu.proc.pid, signal.SIGCONT)
    _, stderr = ctl.communicate(timeout=scaled(30.0))
    assert ctl.returncode == 0, stderr
    assert took > 1.5  # slow enough to tell: seconds for what the loop's clock calls 1 s
    intermediate = [d for d in seen if 1 < d < 1000]
    assert len(intermediate) >= int(took / 0.25) // 2, (took, seen)
    assert progress.read_text().split() == ["1000", "1000"]
    emu.stop()
