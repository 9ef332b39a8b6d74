"""The report's verdicts of what a run could not show, and of the nodes' states."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from hil.core.spec import verdicts
from hil.results.report import _drives_operational, _window_verdicts

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"


def test_a_run_of_zero_cycles_fails_every_target_with_the_reason() -> None:
    spec = {"overshoot_pct_max": 20.0, "balance_within_s": 5.0, "deadline_misses_max": 0.0}
    report = {"cycles": 0, "metrics": [], "incidents": []}
    out = _window_verdicts(verdicts(spec, report), spec, report, 1e-3)
    failed = {v["target"]: v for v in out if not v["pass"]}
    assert set(failed) == {"overshoot_pct_max", "balance_within_s"}
    assert all(v["reason"] == "no control cycle ran" for v in failed.values())
    ops = _drives_operational(report)
    assert not ops["pass"]
    assert ops["reason"] == "no control cycle ran"


def test_drives_operational_fails_on_an_incident_or_an_unknown_state() -> None:
    inc = {"cycle": 3, "t_s": 0.003, "node": 2, "cause": "nmt", "code": 4, "text": "STOPPED"}
    assert _drives_operational({"cycles": 10, "incidents": []})["pass"]
    bad = _drives_operational({"cycles": 10, "incidents": [inc]})
    assert (bad["pass"], bad["value"], bad["reason"]) == (False, 1, "node 2: nmt")
    unknown = _drives_operational({"cycles": 10, "incidents": None})
    assert not unknown["pass"]
    assert "incidents.json missing" in unknown["reason"]


def test_a_run_shorter_than_the_balance_window_fails_it(tmp_path: Path) -> None:
    out = tmp_path / "run"
    done = subprocess.run(
        [
            *(sys.executable, "-m", "hil", "run", str(SCENARIOS / "gymnast_case1.toml")),
            *("--variant", "servo_coupled", "--duration", "0.2", "--out", str(out)),
            *("--no-recording", "--no-offline", "--json", "--quiet"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    report = json.loads(done.stdout)
    assert done.returncode == 3, report.get("error")
    assert report["outcome"] == "ok"
    (v,) = [v for v in report["verdicts"] if v["target"] == "balance_within_s"]
    assert not v["pass"]
    assert v["reason"] == "the run (0.2 s) is shorter than the window (10 s)"
    assert "shorter than the window" in (out / "report.md").read_text()


def test_bus_load_judges_the_run_cycles_and_reports_the_tail_apart(tmp_path: Path) -> None:
    """Three run cycles (SYNC + one TPDO) and then a safe-stop cycle crowded with EMCYs, in a
    real BLF log: the busiest cycle of the run is a run cycle; the tail's is reported apart."""
    import can

    from hil.results.frames_log import frames_summary

    log = tmp_path / "frames.blf"
    t = 0.0
    with can.BLFWriter(str(log)) as writer:
        for k in range(4):
            t += 1e-3
            writer.on_message_received(
                can.Message(timestamp=t, arbitration_id=0x080, is_extended_id=False)
            )
            burst = 1 if k < 3 else 12
            for _ in range(burst):
                writer.on_message_received(
                    can.Message(
                        timestamp=t + 1e-4,
                        arbitration_id=0x181,
                        is_extended_id=False,
                        data=bytes(8),
                    )
                )
        t += 1e-3
        writer.on_message_received(
            can.Message(timestamp=t, arbitration_id=0x080, is_extended_id=False)
        )
    whole = frames_summary(log, 1e-3)
    run = frames_summary(log, 1e-3, run_cycles=3)
    assert len(run["bus_load_per_cycle"]) == 4 == len(whole["bus_load_per_cycle"])
    per_cycle = run["bus_load_per_cycle"]
    assert per_cycle[3] > 100.0 > per_cycle[0]
    assert run["bus_load_pct"]["max"] == pytest.approx(max(per_cycle[:3]), abs=1e-3)
    assert whole["bus_load_pct"]["max"] == pytest.approx(per_cycle[3], abs=1e-3)
    tail = run["bus_load_after_run_pct"]
    assert (tail["cycles"], tail["max"]) == (1, pytest.approx(per_cycle[3], abs=1e-3))
    assert (run["cycles_not_fitting"], whole["cycles_not_fitting"]) == (0, 1)
    assert "bus_load_pct" not in frames_summary(log, 1e-3, run_cycles=0)


def test_drives_operational_under_recover_fails_on_an_incident_not_recovered_in_time() -> None:
    """Under on_fault = "recover" a recovered incident passes, one without a ``recovered``
    entry fails, one recovered later than ``[spec] recovered_within_s`` fails; under "stop" a
    recovered incident still fails."""
    inc = {"node": 1, "cause": "emcy", "code": 0x2310, "t_s": 0.1, "cycle": 100}
    recovered = [{"incident": 0, "after_s": 0.076}, {"incident": 1, "after_s": 0.076}]
    report: dict[str, Any] = {
        "cycles": 300,
        "incidents": [inc, {**inc, "cause": "statusword"}],
        "recovered": recovered,
    }
    assert _drives_operational(report, "recover")["pass"]
    assert _drives_operational(report, "recover", 0.1)["pass"]
    late = _drives_operational(report, "recover", 0.05)
    assert (late["pass"], late["value"]) == (False, 2)
    assert not _drives_operational(report, "stop")["pass"]
    one = _drives_operational({**report, "recovered": recovered[:1]}, "recover")
    assert (one["pass"], one["value"], one["reason"]) == (False, 1, "node 1: statusword")
