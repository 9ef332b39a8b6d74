"""``hil run --mode realtime`` with a fault plan: the smoke test. A drive fault at 0.2 s in a
realtime run at 250 Hz (a rate a shared host keeps: the drives' SYNC watchdog is then 24 ms): the
emulator applies it on the wall clock's SYNC, the master reacts within a period, the report says
both, and the fault-free reference run beside it is lockstep."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[3]
MOTOR = REPO / "scenarios" / "motor_step.toml"
RATE_HZ = 250.0
PERIOD = 1.0 / RATE_HZ


def _realtime_run(tmp_path: Path, plan: str, *args: str) -> tuple[int, dict[str, Any]]:
    faults = tmp_path / "plan.toml"
    faults.write_text(plan)
    out = tmp_path / "rt"
    r = subprocess.run(
        [
            *(sys.executable, "-m", "hil", "run", str(MOTOR), "--mode", "realtime"),
            *("--rate", repr(RATE_HZ), "--duration", "0.4", "--faults", str(faults)),
            *("--out", str(out), "--no-offline", "--no-recording", "--quiet", *args),
        ],
        capture_output=True,
        text=True,
        timeout=280,
        cwd=REPO,
        check=False,
    )
    assert (out / "report.json").exists(), r.stderr
    return r.returncode, json.loads((out / "report.json").read_text())


@pytest.mark.timeout(300)
def test_a_drive_fault_in_realtime_is_met_within_a_period(tmp_path: Path) -> None:
    code, report = _realtime_run(
        tmp_path, "[[faults]]\nkind = 'drive_fault'\nnode = 1\nat_s = 0.2\ncode = 0x2310\n"
    )
    assert code == 1  # on_fault = "stop": an incident fails the run
    assert report["mode"] == "realtime"
    first = report["incidents"][0]
    assert (first["node"], first["cause"], first["code"]) == (1, "emcy", 0x2310)
    # the window's first SYNC is cycle 50 (t = 0.2 s); the EMCY answers that SYNC: the master
    # meets it in that cycle, or the next where it came after the cycle's deadline
    assert 50 <= first["cycle"] <= 51, first
    (entry,) = report["fault_plan"]
    assert entry["kind"] == "drive_fault"
    assert entry["window"]["start_cycle"] == 50
    assert entry["window"]["started_s"] == pytest.approx(0.2)
    emcy = entry["observed"]["emcy"][0]
    assert (emcy["node"], emcy["code"], emcy["register"]) == (1, 0x2310, 0x03)
    states = entry["observed"]["states"]
    assert states[0]["cia402"] == "FAULT_REACTION_ACTIVE"  # CiA 402: the stop of 0x605E first
    assert states[0]["t"] == pytest.approx(0.2)
    assert entry["reaction"]["incident"] == "emcy"
    assert 0.0 <= entry["reaction"]["after_s"] <= PERIOD + 1e-9
    assert report["cycles"] <= 60  # stopped at the fault, not run on to cycle 100
    ref = report["reference"]
    assert (ref["mode"], ref["outcome"], ref["incidents"]) == ("lockstep", "ok", 0)
    assert ref["cycles"] == 100


@pytest.mark.timeout(300)
def test_a_stall_stops_the_controller_and_the_drives_lose_their_sync(tmp_path: Path) -> None:
    """``stall``: hil run stops the controller process (SIGSTOP) at 0.2 s for 50 ms, longer
    than the drives' SYNC watchdog (6 periods, 24 ms at 250 Hz): each drive reports
    the lost SYNC (EMCY 0x8100, CiA 301 communication error) and the master, continued, meets
    it and stops the run; the report says when the controller was stopped and continued."""
    code, report = _realtime_run(
        tmp_path, "[[faults]]\nkind = 'stall'\nat_s = 0.2\nduration_s = 0.05\n", "--no-reference"
    )
    assert code == 1
    (entry,) = report["fault_plan"]
    assert (entry["kind"], entry["target"]) == ("stall", "controller")
    seen = entry["observed"]
    # t = 0 as the supervisor learns it (the progress file after cycle 0) is within a period
    assert 0.2 <= seen["stopped_s"] <= 0.2 + 2 * PERIOD, seen
    assert seen["continued_s"] - seen["stopped_s"] == pytest.approx(0.05, abs=0.01)
    first = report["incidents"][0]
    assert (first["node"], first["cause"], first["code"]) == (1, "emcy", 0x8100)
    assert entry["reaction"]["incident"] == "emcy"
    assert 0.2 <= first["t_s"] <= 0.2 + 3 * PERIOD
    assert "reference" not in report
