"""Offline runs reproduce the papers' results (computed, not copied)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from hil.core.config import load_scenario
from hil.processes.offline import simulate

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"


@pytest.fixture(scope="module")
def motor_report() -> dict[str, Any]:
    report, _ = simulate(load_scenario(SCENARIOS / "motor_step.toml"))
    return report


def _step(report: dict[str, Any], controller: str) -> dict[str, Any]:
    (rec,) = [m for m in report["metrics"] if m["kind"] == "step" and m["controller"] == controller]
    return rec


def test_fuzzy_pid_meets_paper_000_design_targets(motor_report: dict[str, Any]) -> None:
    rec = _step(motor_report, "fuzzy_pid")
    assert rec["overshoot_pct"] <= 20.0
    assert rec["rise_time_s"] <= 0.025
    assert rec["steady_state_error_pct"] <= 2.0
    assert rec["settling_time_s"] is not None
    assert rec["joint"] == "shaft"
    assert rec["reference"] == 1.0


def test_baselines_are_worse_than_the_dual_mode(motor_report: dict[str, Any]) -> None:
    fpid = _step(motor_report, "fuzzy_pid")
    zn = _step(motor_report, "pid_zn")
    fz = _step(motor_report, "fuzzy")
    assert zn["overshoot_pct"] > fpid["overshoot_pct"]
    assert fz["steady_state_error_pct"] > fpid["steady_state_error_pct"]


def test_estimator_records(motor_report: dict[str, Any]) -> None:
    recs = [e for e in motor_report["estimator"] if e["variant"] == "fuzzy_pid"]
    assert [e["joint"] for e in recs] == ["shaft"]
    assert recs[0]["resolution_rad"] == pytest.approx(2 * 3.141592653589793 / 16384)
    assert recs[0]["kalman_rms_rad_s"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("case", [1, 2])
def test_gymnast_balance(case: int) -> None:
    report, _ = simulate(load_scenario(SCENARIOS / f"gymnast_case{case}.toml"))
    recs = {m["variant"]: m for m in report["metrics"]}
    ideal = recs["ideal_paper"]
    assert (ideal["case"], ideal["drives"], ideal["gain"]) == (case, "ideal", "paper")
    assert ideal["converged"]
    assert ideal["settling_time_s"] <= 5.0
    coupled = recs["servo_coupled"]
    assert coupled["drives"] == "servo"
    assert coupled["converged"]
    assert coupled["settling_time_s"] <= 10.0
    # the paper's K on geared servo drives is reported either way; with N = 50 it does not settle
    assert recs["servo_paper"]["drives"] == "servo"
    assert isinstance(recs["servo_paper"]["converged"], bool)


def test_cli_json(tmp_path: Path) -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil",
            "simulate",
            str(SCENARIOS / "motor_step.toml"),
            "--json",
            "--out",
            str(tmp_path / "run"),
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    report = json.loads(out.stdout)
    assert report["schema_version"] == 1
    assert report["scenario"] == "motor_step"
    assert {m["kind"] for m in report["metrics"]} == {"step"}
    assert report["estimator"]
    assert (
        json.loads((tmp_path / "run" / "report.json").read_text())["metrics"] == report["metrics"]
    )


def test_cli_names_a_missing_file(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "hil", "simulate", str(tmp_path / "missing.toml")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "missing.toml: scenario file not found" in out.stderr
