"""The emulated drive's own loops: gains tuned to the load, braking to standstill."""

from __future__ import annotations

import math

import pytest

from hil.core.errors import ModelError
from plant_emulator.drive_loops import (
    LoopState,
    brake_target,
    position_loop,
    tuned_gains,
    velocity_loop,
)


def test_tuned_gains() -> None:
    g = tuned_gains(0.004, 20.0)
    assert g.kv == pytest.approx(0.08)
    assert g.ti == pytest.approx(0.2)
    assert g.kp == pytest.approx(5.0)
    with pytest.raises(ModelError, match="inertia"):
        tuned_gains(0.0, 20.0)
    with pytest.raises(ModelError, match="bandwidth"):
        tuned_gains(1.0, math.inf)


@pytest.mark.parametrize(("inertia", "bandwidth"), [(0.004, 17.75), (5.0, 100.0), (1e-4, 100.0)])
def test_braking_reaches_standstill_in_a_few_loop_time_constants(
    inertia: float, bandwidth: float
) -> None:
    """A pure inertia spinning at 30 rad/s, braked with an infinite ramp: the tuned PI loop
    brings it to rest within 6 / bandwidth, with little overshoot, whatever the inertia."""
    g = tuned_gains(inertia, bandwidth)
    st = LoopState()
    omega, dt = 30.0, 1e-4
    peak_reverse = 0.0
    t_rest = None
    for k in range(int(1.0 / dt)):
        target = brake_target(omega, st, math.inf, dt)
        tau = velocity_loop(target, omega, st, g, 1e9, dt)
        omega += tau / inertia * dt
        peak_reverse = min(peak_reverse, omega)
        if t_rest is None and abs(omega) < 0.3:
            t_rest = k * dt
    assert t_rest is not None
    assert t_rest < 6.0 / bandwidth
    assert abs(omega) < 0.01 * 30.0  # and stays there (the PI zero sets the slow tail)
    assert peak_reverse > -0.25 * 30.0


def test_ramp_and_position_loop() -> None:
    st = LoopState()
    assert brake_target(10.0, st, 1000.0, 1e-3) == pytest.approx(9.0)
    assert brake_target(10.0, st, 1000.0, 1e-3) == pytest.approx(8.0)
    for _ in range(20):
        brake_target(0.0, st, 1000.0, 1e-3)
    assert st.ramp == 0.0
    assert position_loop(1.0, 0.5, tuned_gains(1.0, 40.0)) == pytest.approx(5.0)
