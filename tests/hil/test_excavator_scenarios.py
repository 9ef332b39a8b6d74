"""The excavator's offline scenarios: joint steps under gravity, the bucket tip on a dig path."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from controllers.base import wrap_angle
from hil.core.config import ControlConfig, MetricsConfig, load_scenario
from hil.core.errors import ConfigError
from hil.processes.offline import OfflineRun, run_variant, simulate
from hil.results.figures import figures
from hil.results.summary import format_summary
from plant_emulator.mechanisms import Excavator

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
JOINTS = ("theta1", "theta4", "theta5")
CONTROLLERS = ("fuzzy_pid", "fuzzy", "pid_zn")

#: steady-state error bound of the fuzzy-PID (% of the step): 0.1 % of the smallest step (8 deg)
#: is 0.14 mrad, four increments of the 12:1 joints' encoders; the integral action reaches it
#: (about 0.01 % measured) while fuzzy control alone keeps a gravity offset of 0.3..0.9 %
SSE_BOUND_PCT = 0.1
#: dig tracking bounds, 1.5..1.8 x the figures measured (4.0 mm RMS, 6.2 mm max, 0.85 deg RMS,
#: 1.6 deg max; docs/excavator.md): a 0.2 m bucket on a 0.9 m long path
TIP_RMS_M, TIP_MAX_M = 6e-3, 10e-3
ANGLE_RMS_RAD, ANGLE_MAX_RAD = 0.025, 0.05


Run = tuple[dict[str, Any], dict[str, OfflineRun]]


@pytest.fixture(scope="module")
def exc() -> Excavator:
    return Excavator()


@pytest.fixture(scope="module")
def step_run() -> Run:
    return simulate(load_scenario(SCENARIOS / "excavator_step.toml"))


@pytest.fixture(scope="module")
def dig_run() -> Run:
    return simulate(load_scenario(SCENARIOS / "excavator_dig.toml"))


def _steps(report: dict[str, Any]) -> dict[tuple[str, str], dict[str, Any]]:
    return {(m["controller"], m["joint"]): m for m in report["metrics"] if m["kind"] == "step"}


def test_step_scenario_reports_every_joint_for_every_controller(
    step_run: Run, exc: Excavator
) -> None:
    report, traces = step_run
    recs = _steps(report)
    assert set(recs) == {(c, j) for c in CONTROLLERS for j in JOINTS}
    assert len(report["metrics"]) == len(recs)
    # the steps start where the plant starts: home, under gravity and zero current
    scenario = load_scenario(SCENARIOS / "excavator_step.toml")
    for v in scenario.variants:
        assert v.plant.initial_position is not None
        np.testing.assert_allclose(np.array(v.plant.initial_position), exc.home, atol=1e-15)
        np.testing.assert_allclose(traces[v.name].trace.q_true[0], exc.home, rtol=0, atol=1e-15)
        assert [d.gear_ratio for d in v.plant.drives] == list(exc.gear_ratios)
    steps = np.array([recs[("fuzzy_pid", j)]["reference"] for j in JOINTS]) - exc.home
    np.testing.assert_allclose(np.degrees(steps), [-15.0, 10.0, 8.0], atol=1e-9)


def test_fuzzy_pid_steps_reach_their_references(step_run: Run) -> None:
    recs = _steps(step_run[0])
    for j in JOINTS:
        fpid = recs[("fuzzy_pid", j)]
        assert fpid["steady_state_error_pct"] < SSE_BOUND_PCT, j
        assert fpid["settling_time_s"] is not None, j
        assert fpid["settling_time_s"] < 0.4, j
        assert fpid["overshoot_pct"] < 5.0, j
        # the baselines: fuzzy alone holds a gravity offset, Z-N PID overshoots
        assert recs[("fuzzy", j)]["steady_state_error_pct"] > SSE_BOUND_PCT, j
        assert recs[("pid_zn", j)]["overshoot_pct"] > fpid["overshoot_pct"] + 10.0, j


def test_step_motions_stay_inside_the_workspace(step_run: Run, exc: Excavator) -> None:
    for name, run in step_run[1].items():
        assert all(exc.in_workspace(q) for q in run.trace.q_true[::5]), name


def test_dig_starts_on_its_path(exc: Excavator) -> None:
    scenario = load_scenario(SCENARIOS / "excavator_dig.toml")
    wp0 = scenario.raw["controller"]["params"]["reference"]["waypoints"][0]
    for v in scenario.variants:
        assert v.plant.initial_position is not None
        np.testing.assert_allclose(exc.tip_pose(np.array(v.plant.initial_position)), wp0, atol=1e-9)


def test_dig_tracking_error_is_within_bounds(dig_run: Run) -> None:
    report, _ = dig_run
    recs = {m["controller"]: m for m in report["metrics"] if m["kind"] == "tracking"}
    assert set(recs) == set(CONTROLLERS)
    rec = recs["fuzzy_pid"]
    assert rec["quantity"] == "tip"
    assert 0 < rec["rms_error_m"] <= rec["max_error_m"] < TIP_MAX_M
    assert rec["rms_error_m"] < TIP_RMS_M
    assert 0 < rec["rms_angle_error_rad"] <= rec["max_angle_error_rad"] < ANGLE_MAX_RAD
    assert rec["rms_angle_error_rad"] < ANGLE_RMS_RAD


def test_tracking_record_is_the_tip_error_of_the_measured_joints(
    dig_run: Run, exc: Excavator
) -> None:
    """Recompute the record from the trace and the waypoints, independently of the reference."""
    report, traces = dig_run
    ref = load_scenario(SCENARIOS / "excavator_dig.toml").raw["controller"]["params"]["reference"]
    assert ref["interpolation"] == "pchip"
    path = PchipInterpolator(ref["times"], ref["waypoints"], axis=0)
    tr = traces["fuzzy_pid"].trace
    want = path(np.clip(tr.t, ref["times"][0], ref["times"][-1]))
    got = np.array([exc.tip_pose(q) for q in tr.q_meas])
    dist = np.hypot(got[:, 0] - want[:, 0], got[:, 1] - want[:, 1])
    ang = np.abs(wrap_angle(got[:, 2] - want[:, 2]))
    (rec,) = [m for m in report["metrics"] if m["variant"] == "fuzzy_pid"]
    assert rec["rms_error_m"] == pytest.approx(np.sqrt(np.mean(dist**2)), rel=1e-9)
    assert rec["max_error_m"] == pytest.approx(dist.max(), rel=1e-9)
    assert rec["rms_angle_error_rad"] == pytest.approx(np.sqrt(np.mean(ang**2)), rel=1e-9)
    assert rec["max_angle_error_rad"] == pytest.approx(ang.max(), rel=1e-9)


def test_summary_shows_the_tracking_table(dig_run: Run) -> None:
    text = format_summary(dig_run[0])
    assert "tip tracking" in text
    rec = dig_run[0]["metrics"][0]
    assert f"{rec['rms_error_m'] * 1e3:.3g} mm" in text


def test_tracking_metrics_need_a_tip_path() -> None:
    v = load_scenario(SCENARIOS / "excavator_step.toml").variants[0]
    v = dataclasses.replace(
        v,
        control=ControlConfig(rate_hz=1000.0, duration_s=0.005),
        metrics=dataclasses.replace(v.metrics, kind="tracking"),
    )
    assert isinstance(v.metrics, MetricsConfig)
    run = run_variant(v)
    with pytest.raises(ConfigError, match=r"tracking.*tip path"):
        figures(v, run.trace, run.plant, run.reference)


def test_unknown_metrics_kind_lists_tracking(tmp_path: Path) -> None:
    text = (SCENARIOS / "excavator_dig.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('kind = "tracking"', 'kind = "trajectory"'))
    with pytest.raises(ConfigError, match=r"metrics\.kind.*tracking"):
        load_scenario(bad)


def test_a_bad_dig_waypoint_is_a_config_error(tmp_path: Path) -> None:
    text = (SCENARIOS / "excavator_dig.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[0.68, -0.40, -1.7453]", "[1.68, -0.40, -1.7453]"))
    v = load_scenario(bad).variants[0]
    with pytest.raises(ConfigError, match=r"reference\.waypoints\[4\].*out of reach"):
        run_variant(v)
