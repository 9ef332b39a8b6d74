"""Step and balance figures against an analytic second-order response."""

from __future__ import annotations

import numpy as np
import pytest

from hil.results.metrics import balance_figures, step_figures


def _second_order(zeta: float, wn: float, t: np.ndarray) -> np.ndarray:
    wd = wn * np.sqrt(1 - zeta**2)
    phi = np.arccos(zeta)
    return 1 - np.exp(-zeta * wn * t) * np.sin(wd * t + phi) / np.sqrt(1 - zeta**2)


def test_step_figures_of_an_underdamped_response() -> None:
    zeta, wn = 0.5, 20.0
    t = np.linspace(0, 3, 30001)
    y = 2.0 + 3.0 * _second_order(zeta, wn, t)  # from 2 to 5
    f = step_figures(t, y, initial=2.0, reference=5.0)
    assert f.overshoot_pct == pytest.approx(
        100 * np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2)), rel=1e-3
    )
    wd = wn * np.sqrt(1 - zeta**2)
    assert f.rise_time_s == pytest.approx((np.pi - np.arccos(zeta)) / wd, rel=1e-3)
    assert f.steady_state_error_pct == pytest.approx(0.0, abs=1e-6)
    # settling: last time outside the 2 % band, well-known envelope estimate 4/(zeta wn)
    assert f.settling_time_s is not None
    assert 0.5 * 4 / (zeta * wn) < f.settling_time_s < 1.2 * 4 / (zeta * wn)
    assert f.rise_time_10_90_s is not None
    assert f.rise_time_s is not None
    assert 0 < f.rise_time_10_90_s < f.rise_time_s


def test_downward_step_reads_like_an_upward_one() -> None:
    t = np.linspace(0, 3, 3001)
    up = step_figures(t, _second_order(0.4, 10, t), 0.0, 1.0)
    down = step_figures(t, -_second_order(0.4, 10, t), 0.0, -1.0)
    assert up == down


def test_cycles_without_a_sample_are_left_out() -> None:
    """A bus run's first cycles without every node's sample are NaN in the records."""
    t = np.linspace(0, 3, 3001)
    y = _second_order(0.4, 10, t)
    whole = step_figures(t, y, 0.0, 1.0)
    y_gap = y.copy()
    y_gap[:5] = np.nan  # near 0 for 5 ms anyway: the figures barely move (the tail is shorter)
    gap = step_figures(t, y_gap, 0.0, 1.0)
    for name in ("overshoot_pct", "rise_time_s", "rise_time_10_90_s", "settling_time_s"):
        assert getattr(gap, name) == pytest.approx(getattr(whole, name), rel=1e-3), name
    assert step_figures(t, np.full_like(t, np.nan), 0.0, 1.0).overshoot_pct is None


def test_never_settling_has_no_settling_time() -> None:
    t = np.linspace(0, 1, 1001)
    y = 1 + 0.5 * np.sin(40 * t)
    f = step_figures(t, y, 0.0, 1.0)
    assert f.settling_time_s is None
    assert f.steady_state_error_pct is not None


def test_balance_converged_from_the_last_entry() -> None:
    t = np.arange(100) * 0.1
    err = np.zeros((100, 2))
    err[:40, 0] = 0.01
    speed = np.zeros((100, 2))
    speed[45, 1] = 0.5  # a later excursion resets the settling time
    f = balance_figures(t, err, speed, np.ones((100, 1)))
    assert f.converged
    assert f.settling_time_s == pytest.approx(4.6)
    f2 = balance_figures(t, err + 0.01, speed, np.ones((100, 1)))
    assert not f2.converged
    assert f2.settling_time_s is None


def test_rms_of_a_diverged_run_is_finite_where_the_squares_overflow() -> None:
    """A gymnast that fell under a long TPDO delay left Kalman errors near 1e200 rad/s: their
    squares overflow to inf, which report.json (JSON, no inf) cannot hold. The RMS is scaled."""
    from hil.results.figures import rms

    big = np.array([3e200, -4e200, np.nan])
    value = rms(big)
    assert value is not None
    assert np.isfinite(value)
    assert value == pytest.approx(np.sqrt((9 + 16) / 2) * 1e200, rel=1e-12)
    assert rms(np.array([3.0, -4.0])) == pytest.approx(np.sqrt(12.5), rel=1e-15)
    assert rms(np.zeros(3)) == 0.0
    assert rms(np.array([np.nan])) is None
