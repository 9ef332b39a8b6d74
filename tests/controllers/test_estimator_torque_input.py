"""The torque-input estimator: the measured torque through the design model, an acceleration-bias
state, the measured interval, per-joint missing samples, the constant-gain form against filterpy.

The data are real plant runs (the coupled plant's integrator, encoder quantisation and per-mille
torque values from :mod:`plant_emulator.sensors`), the design model a separately built plant.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise

from controllers.build import build_estimator
from controllers.estimator import (
    NIS_BOUNDS_95,
    DesignAcceleration,
    FastTorqueInputEstimator,
    FiniteDifference,
    TorqueInputEstimator,
    _q_bias,
)
from hil.core.config import default_scenario_path, load_scenario
from hil.core.errors import ConfigError
from plant_emulator.build import build_plant, initial_state
from plant_emulator.drive import ServoDrive
from plant_emulator.mechanisms.shaft import Shaft
from plant_emulator.motor import ServoMotor
from plant_emulator.plant import CoupledPlant
from plant_emulator.sensors import encoder_counts, torque_permille

T = 1e-3


def _shaft(J: float = 19e-4) -> CoupledPlant:
    drive = ServoDrive(motor=ServoMotor(J=J), current_limit=30.0, rated_current=10.0)
    return CoupledPlant(Shaft(), [drive])


def _record(
    plant: CoupledPlant, torque: np.ndarray, q0: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run ``plant`` under joint torque commands ``torque`` (m, n_act): the measured positions
    (rad), the measured joint torques (N·m, per mille quantised), the true velocities, and the
    resolution of each joint (rad)."""
    n = plant.n
    res = np.array([d.joint_rad_per_count for d in plant.drives])
    if len(res) != n:  # passive joints: a 65536-count encoder
        full = np.full(n, 2 * np.pi / 65536)
        full[list(plant.mechanism.actuated)] = res
        res = full
    rated = np.array([d.rated_torque for d in plant.drives])
    gear = np.array([d.gear_ratio for d in plant.drives])
    x = plant.initial_state(np.zeros(n) if q0 is None else q0)
    m = len(torque)
    z, tau, v = np.empty((m, n)), np.empty((m, len(plant.drives))), np.empty((m, n))
    for k in range(m):
        q, qd, _ = plant.split(x)
        z[k] = encoder_counts(q, res) * res
        tpm = torque_permille(plant.joint_torque(x, torque[k]), gear, rated)
        tau[k] = tpm * gear * rated / 1000.0
        v[k] = qd
        x = plant.step(x, torque[k], T)
    return z, tau, v, res


def _run(est: object, z: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocities and NIS of an estimator over recorded samples (started from the first two)."""
    est.reset(z[0])  # type: ignore[attr-defined]
    est.start(z[0], z[1], T)  # type: ignore[attr-defined]
    vel, nis = [np.zeros(z.shape[1])] * 2, [np.full(z.shape[1], np.nan)] * 2
    for k in range(2, len(z)):
        _, w = est.update(z[k], tau[k], T)  # type: ignore[attr-defined]
        vel.append(w)
        nis.append(est.nis)  # type: ignore[attr-defined]
    return np.array(vel), np.array(nis)


def _fd(z: np.ndarray) -> np.ndarray:
    fd = FiniteDifference(z.shape[1], T)
    fd.reset(z[0])
    return np.array([np.zeros(z.shape[1])] + [fd.update(z[k]) for k in range(1, len(z))])


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e[200:] ** 2)))


def _chirp(m: int, amp: float) -> np.ndarray:
    t = np.arange(m) * T
    return (amp * np.sign(np.sin(2 * np.pi * (2 + 10 * t) * t)))[:, None]


def test_design_acceleration_of_a_shaft_is_torque_over_reflected_inertia() -> None:
    plant = _shaft(J=2e-3)
    a = DesignAcceleration(plant)
    B = plant.drives[0].motor.B  # type: ignore[union-attr]
    got = a(np.zeros(1), np.array([3.0]), np.array([1.5]))
    np.testing.assert_allclose(got, [(1.5 - B * 3.0) / 2e-3], rtol=1e-12)


def test_design_acceleration_is_the_plants_forward_dynamics_for_the_gymnast() -> None:
    v = load_scenario(default_scenario_path("gymnast_case1")).variants[1]
    plant = build_plant(v.plant)
    a = DesignAcceleration(plant)
    q, qd, tau = np.array([3.0, 0.1, -0.2, 0.05]), np.array([0.3, -0.1, 0.2, 0.0]), np.ones(3)
    x = plant.initial_state(q, qd)
    x[2 * plant.n :] = tau / np.array([d.gear_ratio * d.motor.K_T for d in plant.drives])  # type: ignore[union-attr]
    np.testing.assert_allclose(a(q, qd, tau), plant.derivatives(x, tau)[4:8], rtol=1e-9)


def test_torque_input_beats_finite_differences_and_the_old_model_with_inertia_off() -> None:
    """A bang-bang torque on the motor shaft, the design model's rotor 20 % off both ways: the
    torque-input filter stays far below the finite difference, where the constant-velocity
    filter of the shipped motor scenario (accel_std 20000) does not."""
    z, tau, v, res = _record(_shaft(), _chirp(1500, 8.0))
    fd = _rms(_fd(z) - v)
    for scale in (0.8, 1.2):
        est = FastTorqueInputEstimator(res, T, 2000.0, DesignAcceleration(_shaft(19e-4 * scale)))
        w, _ = _run(est, z, tau)
        assert _rms(w - v) < 0.3 * fd, (scale, _rms(w - v), fd)
    from controllers.estimator import FastKalmanVelocityEstimator

    w_cv, _ = _run(FastKalmanVelocityEstimator(res, T, 20000.0), z, tau)
    assert _rms(w_cv - v) > 0.5 * fd  # what the torque input fixes


def test_the_bias_state_absorbs_model_error() -> None:
    """With the rotor inertia 20 % low in the design model the model over-predicts the
    acceleration by a quarter: the bias settles at the difference, ``a (1 − 1/0.8)``."""
    plant = _shaft()
    z, tau, v, res = _record(plant, np.full((200, 1), 2.0))
    est = FastTorqueInputEstimator(res, T, 2000.0, DesignAcceleration(_shaft(19e-4 * 0.8)))
    _run(est, z, tau)
    B = plant.drives[0].motor.B  # type: ignore[union-attr]
    a_true = (tau[-1, 0] - B * v[-1, 0]) / 19e-4
    assert a_true > 500.0  # still accelerating hard
    assert est.bias[0] == pytest.approx(a_true * (1 - 1 / 0.8), rel=0.1)


def test_constant_gain_form_equals_filterpy() -> None:
    """At the nominal period, every sample present: the precomputed gains are the Kalman
    filter's, through the start transient and after (gymnast, 4 joints, one passive)."""
    v = load_scenario(default_scenario_path("gymnast_case1")).variants[1]
    plant = build_plant(v.plant)
    q0 = initial_state(plant, v.plant)[: plant.n]
    rng = np.random.default_rng(1)
    cmd = np.repeat(rng.normal(0, 3.0, (40, 3)), 20, axis=0)
    z, tau, _, res = _record(plant, cmd, q0)
    ref = TorqueInputEstimator(res, T, [1.0, 2.0, 3.0, 4.0], DesignAcceleration(plant, 5))
    fast = FastTorqueInputEstimator(res, T, [1.0, 2.0, 3.0, 4.0], DesignAcceleration(plant, 5))
    for est in (ref, fast):
        est.reset(z[0])
        est.start(z[0], z[1], T)
    for k in range(2, len(z)):
        pa, va = ref.update(z[k], tau[k], T)
        pb, vb = fast.update(z[k], tau[k], T)
        np.testing.assert_allclose(pb, pa, rtol=0, atol=1e-9)
        np.testing.assert_allclose(vb, va, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(fast.nis, ref.nis, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(fast.bias, ref.bias, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("cls", [FastTorqueInputEstimator, TorqueInputEstimator])
def test_a_missing_joint_is_predicted_alone(cls: type) -> None:
    """NaN in one joint's sample: that joint is the prediction, the others are corrected
    exactly as with every sample there."""
    plant = build_plant(load_scenario(default_scenario_path("gymnast_case1")).variants[1].plant)
    res = np.full(4, 1e-4)
    a, b = (cls(res, T, 1.0, DesignAcceleration(plant)) for _ in range(2))
    z0 = np.array([3.1, 0.0, 0.0, 0.0])
    for est in (a, b):
        est.reset(z0)
        est.start(z0, z0 + 1e-3, T)
    z = z0 + np.array([2.1e-3, 1.9e-3, 2.4e-3, 2.0e-3])
    tau = np.array([0.5, -0.2, 0.1])
    # the prediction of joint 2: a filter told nothing
    c = cls(res, T, 1.0, DesignAcceleration(plant))
    c.reset(z0)
    c.start(z0, z0 + 1e-3, T)
    pc, vc = c.update(None, tau, T)
    pa, va = a.update(z, tau, T)
    gap = z.copy()
    gap[2] = np.nan
    pb, vb = b.update(gap, tau, T)
    keep = [0, 1, 3]
    np.testing.assert_allclose(pb[keep], pa[keep], rtol=0, atol=1e-12)
    np.testing.assert_allclose(vb[keep], va[keep], rtol=0, atol=1e-9)
    assert pb[2] == pytest.approx(pc[2], abs=1e-12)
    assert vb[2] == pytest.approx(vc[2], abs=1e-9)
    assert abs(pa[2] - pc[2]) > 1e-5  # the sample did move the joint that had one
    assert np.isnan(b.nis[2])
    assert np.all(np.isfinite(b.nis[keep]))


def test_the_measured_interval_is_used() -> None:
    """A sample 2 ms after the last (a late cycle): the prediction spans 2 ms, not the period."""
    plant = _shaft()
    est = FastTorqueInputEstimator([1e-4], T, 2000.0, DesignAcceleration(plant))
    est.reset(np.zeros(1), np.array([5.0]))
    p1, _ = est.update(None, np.zeros(1), 2 * T)
    p2, _ = est.update(None, np.zeros(1), T)
    assert p1[0] == pytest.approx(5.0 * 2 * T, rel=1e-3)
    assert p2[0] - p1[0] == pytest.approx(5.0 * T, rel=1e-3)


def test_nis_is_consistent_with_the_exact_model() -> None:
    z, tau, _, res = _record(_shaft(), _chirp(1500, 8.0))
    _, nis = _run(FastTorqueInputEstimator(res, T, 2000.0, DesignAcceleration(_shaft())), z, tau)
    x = nis[200:, 0]
    lo, hi = NIS_BOUNDS_95
    assert 0.3 < float(np.mean(x)) < 3.0
    assert np.mean((x >= lo) & (x <= hi)) > 0.8


def test_the_design_model_is_needed_and_checked() -> None:
    cfg = load_scenario(default_scenario_path("motor_step")).variants[0].estimator
    assert cfg.model == "torque_input"
    with pytest.raises(ConfigError, match="design model"):
        build_estimator(cfg, np.array([1e-4]), T)
    with pytest.raises(ConfigError, match="model_every"):
        DesignAcceleration(_shaft(), 0)
    with pytest.raises(ConfigError, match="bias_std"):
        FastTorqueInputEstimator([1e-4], T, -1.0, DesignAcceleration(_shaft()))
    old = build_estimator(
        dataclasses.replace(cfg, model="constant_velocity"), np.array([1e-4]), T, _shaft()
    )
    assert type(old).__name__ == "FastKalmanVelocityEstimator"


def test_a_design_model_without_inertia_is_refused() -> None:
    from plant_emulator.drive import IdealTorqueDrive

    with pytest.raises(ConfigError, match="singular"):
        DesignAcceleration(CoupledPlant(Shaft(), [IdealTorqueDrive()]))


@pytest.mark.parametrize("T", [1e-3, 5e-3, 0.0137, 1.0])
def test_the_fast_backends_process_noise_is_filterpys(T: float) -> None:
    """The fast backend's ``Q`` (written out, so that it needs no filterpy import) is filterpy's
    continuous white noise of a constant-acceleration model."""
    want = Q_continuous_white_noise(dim=3, dt=T, spectral_density=1.0)
    np.testing.assert_allclose(_q_bias(T), want, rtol=1e-14, atol=0)


def test_the_default_controller_imports_no_filterpy() -> None:
    """filterpy's package imports scipy.stats (most of a second of every controller's start-up):
    the fast backend, the default, must not need it."""
    code = (
        "import sys; import hil.processes.controller, controllers.build, controllers.estimator; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'filterpy'))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
