"""``hil run`` with a fault plan beside a fault-free lockstep run of the same scenario and variant
(the report's ``reference``), and paper 000's claim put to the test: which of the motor step's
three controllers rejects the load of ``motor_step_disturbance.toml`` better."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.results.summary import disturbance_comparison

REPO = Path(__file__).resolve().parents[3]
SCENARIOS = REPO / "scenarios"
MOTOR = SCENARIOS / "motor_step.toml"
DISTURBANCE = SCENARIOS / "motor_step_disturbance.toml"
DRIVE_FAULT = "[[faults]]\nkind = 'drive_fault'\nnode = 1\nat_s = 0.1\ncode = 0x2310\n"


def _run(
    out: Path, scenario: Path, *args: str, timeout: float = 300
) -> tuple[int, dict[str, Any], str]:
    r = subprocess.run(
        [
            *(sys.executable, "-m", "hil", "run", str(scenario), "--mode", "lockstep"),
            *("--out", str(out), "--no-offline", "--no-recording", "--quiet", *args),
        ],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        check=False,
    )
    assert (out / "report.json").exists(), r.stderr
    return r.returncode, json.loads((out / "report.json").read_text()), r.stdout


def test_a_plan_gets_a_fault_free_reference_run(tmp_path: Path) -> None:
    """A drive fault at 0.1 s fails the run; the reference run beside it (same scenario,
    variant and duration, lockstep, no fault) is ok, has no incident and no fault log, and its
    figures stand in report.md's column and in the printed summary."""
    plan = tmp_path / "plan.toml"
    plan.write_text(DRIVE_FAULT)
    out = tmp_path / "run"
    code, report, stdout = _run(out, MOTOR, "--faults", str(plan), "--duration", "0.3")
    assert code == 1
    assert report["incidents"][0]["cause"] == "emcy"
    ref = report["reference"]
    assert ref["run_dir"] == "reference_run"
    assert ref["outcome"] == "ok", ref["error"]
    assert ref["incidents"] == 0
    assert ref["mode"] == "lockstep"
    assert ref["cycles"] == 300  # the run's --duration, not the scenario's
    assert not (out / "reference_run" / "faults.json").exists()  # the emulator applied nothing
    assert not (out / "reference_run" / "plots").exists()
    (step,) = ref["metrics"]
    assert step["kind"] == "step"
    assert step["overshoot_pct"] > 5.0
    md = (out / "report.md").read_text()
    assert "| joint | figure | offline | fault-free (lockstep) | over the bus |" in md
    assert f"| {step['overshoot_pct']:.4g} |" in md
    assert "fault-free reference run (lockstep, reference_run): ok, 0 incident(s)" in stdout


def test_no_reference_and_no_plan_make_no_reference_run(tmp_path: Path) -> None:
    """``--no-reference`` skips it; a run without a plan has none to make."""
    plan = tmp_path / "plan.toml"
    plan.write_text(DRIVE_FAULT)
    for name, args in (
        ("skipped", ("--faults", str(plan), "--no-reference")),
        ("clean", ()),
    ):
        out = tmp_path / name
        _, report, _ = _run(out, MOTOR, "--duration", "0.15", *args)
        assert "reference" not in report
        assert not (out / "reference_run").exists()
        assert "fault-free (lockstep)" not in (out / "report.md").read_text()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_which_controller_rejects_the_load_better(tmp_path: Path) -> None:
    """Paper 000 claims its fuzzy-PID dual mode rejects disturbances better than fuzzy control
    alone and the Ziegler-Nichols PID, without a test. Each variant of motor_step_disturbance
    over the bus (lockstep): the load moves every one of them out of the ±2 % band; the bench's
    comparison (:func:`disturbance_comparison` of the reports' ``disturbance`` records) ranks them
    as their own measured positions do, whatever the answer (the README prints it)."""
    records, measured = {}, {}
    for v in ("fuzzy_pid", "fuzzy", "pid_zn"):
        out = tmp_path / v
        _, report, _ = _run(out, DISTURBANCE, "--variant", v, "--no-reference")
        assert report["outcome"] == "ok", report["error"]  # a load is no fault of a node
        (d,) = report["disturbance"]
        assert abs(d["peak_deviation"]) > 2 * d["band_rad"], (v, d)
        records[v] = report["disturbance"]
        with np.load(out / "control.npz") as c:  # the controller's own measurement (rad)
            after = c["t"] >= 0.4
            measured[v] = float(np.max(np.abs(c["position"][after, 0] - 1.0)))
    c = disturbance_comparison(records)
    print(c["text"], c["variants"])
    assert set(c["variants"]) == set(records)
    ranked = sorted(measured, key=measured.__getitem__)
    # the encoder's quantum (2π/16384 rad) apart at least, or the two are a tie
    if measured[ranked[1]] - measured[ranked[0]] > 1e-3:
        assert c["by_peak_deviation"] == ranked[0]
    for v, figures in c["variants"].items():
        assert figures["peak_deviation_rad"] == pytest.approx(measured[v], abs=2e-3)
    assert c["better"] in (*records, None)
    if c["better"] is not None:
        assert c["better"] == c["by_peak_deviation"] == c["by_recovery_time"]
