"""ControlCycle at start-up: no law call and no torque before every node's sample, no velocity
spike from an estimator started at a position the plant is not in."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from controllers.base import Commands, Controller, JointStates, PlantInfo
from controllers.cycle import ControlCycle
from controllers.estimator import FastKalmanVelocityEstimator, KalmanVelocityEstimator

PERIOD = 1e-3
RES = np.array([2 * np.pi / 16384 / 50, 2 * np.pi / 2**20])  # rad per count (geared, absolute)


class _PD(Controller):
    """A PD law that counts its calls and remembers the states it saw."""

    name = "pd"

    def __init__(self, plant: PlantInfo, **params: Any) -> None:
        super().__init__(plant, **params)
        self.seen: list[JointStates] = []
        self.resets = 0

    def reset(self, states: JointStates) -> None:
        self.resets += 1

    def _compute(self, states: JointStates, dt: float) -> Commands:
        self.seen.append(states)
        return Commands(-1000.0 * states.position[:1] - 10.0 * states.velocity[:1])


def _cycle(backend: type) -> tuple[ControlCycle, _PD]:
    info = PlantInfo(
        joint_names=("a", "b"),
        actuated=(0,),
        torque_limit=np.array([3277.0]),
        torque_per_amp=np.array([1.0]),
    )
    law = _PD(info)
    est = backend(RES, PERIOD, accel_std=50.0)
    return ControlCycle(law, est, RES, np.array([0.585]), PERIOD, actuation_delay=PERIOD), law


@pytest.mark.parametrize("backend", [FastKalmanVelocityEstimator, KalmanVelocityEstimator])
def test_no_command_and_no_velocity_spike_before_the_first_samples(backend: type) -> None:
    cycle, law = _cycle(backend)
    # the plant is far from 0 (a gymnast at q1 = -3.14) and moves at 0.2 rad/s
    q0 = np.array([-3.14, 0.5])
    w = np.array([0.2, -0.1])
    for k in range(5):  # the first cycles bring no sample
        out = cycle.step(k * PERIOD, None, None)
        np.testing.assert_array_equal(out.torque, [0.0])
        assert np.all(np.isnan(out.velocity))
        assert np.all(np.isnan(out.position))
    assert law.seen == []
    assert law.resets == 0
    vel = []
    for k in range(5, 60):
        q = q0 + w * (k - 5) * PERIOD
        out = cycle.step(k * PERIOD, np.round(q / RES), np.zeros(1))
        vel.append(out.velocity)
        assert np.all(np.abs(out.torque) < 1000.0 * 3.2 + 10.0)
    # the law's first call is the cycle of the first sample, from that sample's position
    assert law.resets == 1
    assert law.seen[0].t == pytest.approx(5 * PERIOD)
    np.testing.assert_allclose(law.seen[0].position, q0, atol=1e-5)
    np.testing.assert_array_equal(law.seen[0].velocity, [0.0, 0.0])
    vel_arr = np.array(vel)
    # from the second sample on the velocity is the plant's (two-point fit), never a spike
    np.testing.assert_allclose(vel_arr[1:], np.tile(w, (len(vel) - 1, 1)), atol=0.05)
    assert np.max(np.abs(vel_arr)) < 1.0


def test_a_missing_second_sample_is_bridged() -> None:
    cycle, law = _cycle(FastKalmanVelocityEstimator)
    q0, w = np.array([1.0, -0.5]), np.array([0.5, 0.25])
    cycle.step(0.0, np.round(q0 / RES), np.zeros(1))
    cycle.step(PERIOD, None, None)  # lost: predicted at velocity 0
    out = cycle.step(2 * PERIOD, np.round((q0 + 2 * PERIOD * w) / RES), np.zeros(1))
    np.testing.assert_allclose(out.velocity, w, atol=0.01)
    assert len(law.seen) == 3


def test_a_missing_joint_is_predicted_while_the_others_are_measured() -> None:
    """After the start, NaN in one joint's counts (its node's TPDO did not come): that joint's
    position is the estimator's prediction, the other joint's is its sample."""
    cycle, law = _cycle(FastKalmanVelocityEstimator)
    q0, w = np.array([1.0, -0.5]), np.array([0.5, 0.25])
    for k in range(20):
        cycle.step(k * PERIOD, np.round((q0 + k * PERIOD * w) / RES), np.zeros(1))
    q = np.round((q0 + 20 * PERIOD * w) / RES)
    q[1] = np.nan
    out = cycle.step(20 * PERIOD, q, np.full(1, np.nan))
    assert out.position[0] == q[0] * RES[0]
    assert out.position[1] == pytest.approx(q0[1] + 20 * PERIOD * w[1], abs=5 * RES[1])
    np.testing.assert_allclose(out.velocity, w, atol=0.02)
    assert out.nis is not None
    assert np.isnan(out.nis[1])
    assert np.isfinite(out.nis[0])
    assert len(law.seen) == 21


def test_a_missing_drive_sample_gives_the_law_its_last_torque_never_nan() -> None:
    """A law that feeds back the measured torque (the coupled LQR's motor currents) must never
    see NaN: a drive whose TPDO did not come is given its last measured torque, also when the
    sample missing is the second one, before the estimator has started."""
    cycle, law = _cycle(FastKalmanVelocityEstimator)
    q0 = np.array([1.0, -0.5])
    cycle.step(0.0, np.round(q0 / RES), np.array([100.0]))
    out = cycle.step(PERIOD, np.array([np.nan, q0[1] / RES[1]]), np.full(1, np.nan))
    assert np.isnan(out.measured_torque[0])  # the record says what came: nothing
    np.testing.assert_allclose(law.seen[-1].torque, [100.0 * 0.585])
    assert np.all(np.isfinite(out.torque))
    for k in range(2, 5):
        out = cycle.step(k * PERIOD, np.round(q0 / RES), np.array([200.0]))
    np.testing.assert_allclose(law.seen[-1].torque, [200.0 * 0.585])
    out = cycle.step(5 * PERIOD, None, None)
    np.testing.assert_allclose(law.seen[-1].torque, [200.0 * 0.585])
    assert np.all(np.isfinite(out.torque))
