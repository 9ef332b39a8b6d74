"""However a ``hil run`` ends, no process of it is left, and a report says what ran.

Each test starts a real ``hil run`` (three child processes on a loopback bus, lockstep), waits
until the controller cycles, then ends it the hard way: a signal to the ``hil run`` process itself
(SIGKILL, SIGTERM, SIGHUP, two SIGINTs) or to one of its children (SIGKILL, SIGSTOP). Every process
whose command line names the run directory is then looked for by pid: none may be left.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.results.rundir import load_records

REPO = Path(__file__).resolve().parents[3]
MOTOR = REPO / "scenarios" / "motor_step.toml"
#: a child that lost its supervisor must be gone within this (s): the issue's one second, plus
#: the time for the kernel to reap it
ORPHAN_GONE_S = 1.5


def _processes_of(out: Path) -> dict[int, str]:
    """pid -> command line of every live process whose command line names ``out``."""
    found = {}
    for cmd in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            argv = cmd.read_bytes().split(b"\0")
            state = (cmd.parent / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        line = b" ".join(argv).decode(errors="replace")
        if str(out) in line and state != "Z":
            found[int(cmd.parent.name)] = line
    return found


def _role_pid(role: str, out: Path) -> int:
    for pid, line in _processes_of(out).items():
        if f" -m hil {role} " in f" {line} ":
            return pid
    raise AssertionError(f"no {role} process of {out}: {_processes_of(out)}")


def _start(out: Path, *extra: str) -> subprocess.Popen[bytes]:
    """``hil run`` of a long motor step (it would run for a minute) in its own process."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hil",
            "run",
            str(MOTOR),
            *("--duration", "60", "--out", str(out), "--no-offline", "--no-recording"),
            *("--json", "--quiet", "--poll-us", "0"),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
    )


def _wait_cycling(proc: subprocess.Popen[bytes], out: Path, cycles: int = 400) -> None:
    """Until the controller has run ``cycles`` cycles (its progress file says so)."""
    deadline = time.monotonic() + 60
    while True:
        try:
            done = int((out / ".progress").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            done = 0
        if done >= cycles:
            return
        assert time.monotonic() < deadline, "the run never started cycling"
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)


def _gone_within(pids: set[int], seconds: float, out: Path) -> float:
    """Seconds until none of ``pids`` is alive (fails after ``seconds``)."""
    t0 = time.monotonic()
    while True:
        left = pids & set(_processes_of(out))
        if not left:
            return time.monotonic() - t0
        if time.monotonic() - t0 > seconds:
            for pid in left:  # leave nothing behind, then fail
                os.kill(pid, signal.SIGKILL)
            raise AssertionError(f"processes left after {seconds} s: {sorted(left)}")
        time.sleep(0.02)


def _finish(proc: subprocess.Popen[bytes], timeout: float = 60) -> tuple[int, dict[str, Any]]:
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert b"Traceback" not in stderr, stderr.decode()
    assert stdout.strip(), stderr.decode()
    return proc.returncode, json.loads(stdout)


def _interrupted(
    out: Path, act: Callable[[subprocess.Popen[bytes]], None], cycles: int = 400
) -> tuple[int, dict[str, Any], set[int]]:
    """Start ``hil run``, let it cycle, ``act`` on it (a signal to it or to a child), and let it
    end: its exit status, its report and the pids its children had (the run killed if a step
    fails)."""
    proc = _start(out)
    try:
        _wait_cycling(proc, out, cycles=cycles)
        children = set(_processes_of(out)) - {proc.pid}
        act(proc)
        code, report = _finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return code, report, children


def test_sigkill_of_hil_run_leaves_no_process(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _start(out)
    try:
        _wait_cycling(proc, out)
        children = set(_processes_of(out)) - {proc.pid}
        assert len(children) == 3, _processes_of(out)
        proc.kill()
        proc.wait(10)
        took = _gone_within(children, ORPHAN_GONE_S, out)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    assert took < ORPHAN_GONE_S
    # the children wrote what they had on their way out (the controller, its records)
    control, _ = load_records(out / "control.npz")
    assert control is not None
    assert len(control["t"]) >= 400


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_stop_the_run_with_a_report(tmp_path: Path, sig: int) -> None:
    out = tmp_path / "run"
    code, report, children = _interrupted(out, lambda proc: proc.send_signal(sig))
    _gone_within(children, 0.1, out)
    assert code == 1
    assert report["outcome"] == "failed"
    assert f"interrupted ({signal.Signals(sig).name})" in report["error"]
    assert report["cycles"] >= 400
    assert report["control_complete"] is True  # stopped in order: the controller's safe stop
    assert report["exit_codes"] == {"controller": 0, "emulator": 0, "recorder": 0}
    assert (out / "report.md").exists()
    # every process said how the OS scheduled it; the recorder yields the CPU to the others (in
    # lockstep yielding after each frame at nice 0: SCHED_IDLE would starve it while the other
    # two poll the bus)
    procs = report["processes"]
    assert set(procs) == {"supervisor", "recorder", "emulator", "controller"}
    for info in procs.values():
        assert {"pid", "policy", "priority", "nice", "affinity"} <= set(info)
    assert procs["recorder"]["policy"] == "other"
    assert procs["recorder"]["nice"] == 0
    assert procs["controller"]["pid"] in children


def test_a_second_ctrl_c_still_leaves_a_report(tmp_path: Path) -> None:
    out = tmp_path / "run"

    def ctrl_c_twice(proc: subprocess.Popen[bytes]) -> None:
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
        proc.send_signal(signal.SIGINT)

    code, report, children = _interrupted(out, ctrl_c_twice)
    _gone_within(children, 0.1, out)
    assert code == 1
    assert "interrupted (Ctrl-C)" in report["error"]
    assert report["cycles"] >= 400  # what the controller had written when it was killed
    assert (out / "report.json").exists()


def test_sigkill_of_the_controller_keeps_its_records_and_the_lost_master(tmp_path: Path) -> None:
    """The controller's records survive it (all but the last 0.25 s); in lockstep the drives'
    reaction to the lost master is emulated and recorded before the emulator stops."""
    out = tmp_path / "run"
    code, report, _ = _interrupted(
        out, lambda _: os.kill(_role_pid("control", out), signal.SIGKILL), cycles=1000
    )
    assert not _processes_of(out)
    assert code == 1
    assert "controller exited with status -9" in report["error"]
    assert report["control_complete"] is False
    truth, complete = load_records(out / "truth.npz")
    assert truth is not None
    assert complete
    # the controller ran at least 1000 cycles (the progress file said so); its rows hold all of
    # them but the last 0.25 s (250 cycles at 1 kHz)
    assert report["cycles"] >= 1000 - 250
    synced = truth["synced"]
    assert int(np.sum(synced)) >= report["cycles"]
    # after the last SYNC the drives ran on until their loss-of-master reaction switched the
    # power stage off (heartbeat consumer time, then the quick stop), all on record
    assert not synced[-1]
    assert not truth["powered"][-1].any()
    assert truth["powered"][int(np.sum(synced))].all()


@pytest.mark.parametrize("role", ["record", "emulate"])
def test_sigkill_of_a_child_ends_the_run_with_a_report(tmp_path: Path, role: str) -> None:
    out = tmp_path / "run"
    code, report, _ = _interrupted(out, lambda _: os.kill(_role_pid(role, out), signal.SIGKILL))
    assert not _processes_of(out)
    assert code == 1
    name = {"record": "recorder", "emulate": "emulator"}[role]
    assert name in report["error"]
    assert report["cycles"] >= 400
    if role == "emulate":  # the truth it wrote as it went
        truth, complete = load_records(out / "truth.npz")
        assert truth is not None
        assert not complete
        assert len(truth["t"]) >= 400 - 250
    else:  # the frames log reads back to its last flush; the sidecar says it is not complete
        assert report["recorder"]["complete"] is False
        assert report["frames_logged"] > 400


@pytest.mark.parametrize("role", ["record", "emulate", "control"])
def test_sigstop_of_a_child_ends_the_run_with_a_report(tmp_path: Path, role: str) -> None:
    out = tmp_path / "run"
    code, report, _ = _interrupted(out, lambda _: os.kill(_role_pid(role, out), signal.SIGSTOP))
    assert not _processes_of(out)
    assert code == 1
    name = {"record": "recorder", "emulate": "emulator", "control": "controller"}[role]
    if role == "emulate":  # the controller's lockstep watchdog may see it first
        assert "emulator stopped" in report["error"] or "no TPDO" in report["error"]
    else:
        assert f"{name} stopped (SIGSTOP" in report["error"]
    assert report["cycles"] >= 400


def test_hil_run_asks_the_emulator_for_its_own_lost_master_limit() -> None:
    from hil.commands.emulate import LOST_MASTER_S
    from hil.processes.emulator import LOST_MASTER_LIMIT_S

    assert LOST_MASTER_S == LOST_MASTER_LIMIT_S
