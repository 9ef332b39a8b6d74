"""Dynamics of the excavator: M(q) and the bias against quantities computed independently from
the body poses, energy conservation, the workspace, the parameter checks and the drive sizing."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hil.core.errors import ModelError, SingularityError
from plant_emulator.mechanisms import Excavator as ExportedExcavator
from plant_emulator.mechanisms.base import Mechanism
from plant_emulator.mechanisms.excavator import (
    MOTOR_J,
    MOTOR_K_T,
    SIZING_PEAK_CURRENT,
    SIZING_RATED_CURRENT,
    Excavator,
)

H = 1e-6


@pytest.fixture(scope="module")
def exc() -> Excavator:
    return Excavator()


def states(exc: Excavator, n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(q, q̇)`` with q for random tip poses in the digging box, q̇ ~ N(0, 1) rad/s."""
    rng = np.random.default_rng(seed)
    lo, hi = exc.tip_box[:, 0], exc.tip_box[:, 1]
    out = [(exc.home, rng.normal(size=3))]
    for _ in range(n - 1):
        out.append((exc.inverse_tip(lo + (hi - lo) * rng.random(3)), rng.normal(size=3)))
    return out


def test_contract(exc: Excavator) -> None:
    assert ExportedExcavator is Excavator
    assert isinstance(exc, Mechanism)
    assert exc.n == 3
    assert exc.actuated == (0, 1, 2)
    assert exc.passive == ()
    assert exc.joint_names == ("theta1", "theta4", "theta5")
    assert exc.home.shape == (3,)
    assert exc.bodies(exc.home).shape == (8, 3)
    assert exc.body_inertia.shape == (8, 2)
    assert np.all(exc.body_inertia > 0)
    assert len(exc.gear_ratios) == 3


def test_kinetic_energy_matches_body_velocities(exc: Excavator) -> None:
    """½ q̇ᵀ M q̇ against Σ ½ (m v² + I ω²), v and ω by central differences of the poses."""
    mi = exc.body_inertia
    for q, qd in states(exc, 10):
        poses = (exc.bodies(q + H * qd) - exc.bodies(q - H * qd)) / (2 * H)
        t_bodies = 0.5 * np.sum(
            mi[:, 0] * (poses[:, 0] ** 2 + poses[:, 1] ** 2) + mi[:, 1] * poses[:, 2] ** 2
        )
        assert exc.kinetic_energy(q, qd) == pytest.approx(t_bodies, rel=1e-8)


def test_potential_energy_is_the_weight_of_the_bodies(exc: Excavator) -> None:
    q = states(exc, 2)[1][0]
    y = exc.bodies(q)[:, 1]
    assert exc.potential_energy(q) == pytest.approx(9.81 * float(exc.body_inertia[:, 0] @ y))


def test_gravity_is_the_gradient_of_the_potential(exc: Excavator) -> None:
    for q, _ in states(exc, 8, seed=1):
        grad = np.array([
            (exc.potential_energy(q + H * e) - exc.potential_energy(q - H * e)) / (2 * H)
            for e in np.eye(3)
        ])  # fmt: skip
        np.testing.assert_allclose(exc.gravity(q), grad, atol=1e-7)
        np.testing.assert_allclose(exc.bias(q, np.zeros(3)), grad, atol=1e-7)


def test_mass_matrix_symmetric_positive_definite(exc: Excavator) -> None:
    for q, _ in states(exc, 30, seed=2):
        M = exc.mass_matrix(q)
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(M).min() > 1e-3


def test_bias_is_lagrange_of_the_mass_matrix(exc: Excavator) -> None:
    """bias − G = Ṁ q̇ − ½ ∂(q̇ᵀ M q̇)/∂q (Christoffel form), with M differentiated numerically."""
    for q, qd in states(exc, 8, seed=3):
        Mdot = (exc.mass_matrix(q + H * qd) - exc.mass_matrix(q - H * qd)) / (2 * H)
        grad = np.array([
            (qd @ exc.mass_matrix(q + H * e) @ qd - qd @ exc.mass_matrix(q - H * e) @ qd)
            / (2 * H)
            for e in np.eye(3)
        ])  # fmt: skip
        c = exc.bias(q, qd) - exc.gravity(q)
        np.testing.assert_allclose(c, Mdot @ qd - 0.5 * grad, atol=1e-7)
        # skew symmetry of Ṁ − 2C seen along q̇: q̇ᵀ C q̇ = ½ q̇ᵀ Ṁ q̇ (no power from C)
        assert float(qd @ c) == pytest.approx(0.5 * float(qd @ Mdot @ qd), abs=1e-7)
        # quadratic in q̇
        np.testing.assert_allclose(exc.bias(q, 2 * qd) - exc.gravity(q), 4 * c, atol=1e-12)


def test_forward_dynamics_matches_the_contract(exc: Excavator) -> None:
    q, qd = states(exc, 2, seed=4)[1]
    tau = np.array([5.0, -2.0, 1.0])
    np.testing.assert_allclose(
        exc.forward_dynamics(q, qd, tau), Mechanism.forward_dynamics(exc, q, qd, tau), atol=1e-12
    )


def _simulate(exc: Excavator, tau: np.ndarray, qd0: np.ndarray, t_end: float) -> Any:
    def rhs(_t: float, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[3:], exc.forward_dynamics(x[:3], x[3:], tau)])

    return solve_ivp(
        rhs, (0.0, t_end), np.concatenate([exc.home, qd0]), method="DOP853",
        rtol=1e-11, atol=1e-12, t_eval=np.linspace(0.0, t_end, 301),
    )  # fmt: skip


@pytest.mark.parametrize("gravity", [False, True], ids=["free-no-gravity", "gravity-held"])
def test_energy_is_conserved_in_free_motion(gravity: bool) -> None:
    """From home with a small speed for 0.6 s the energy drifts by < 1e-5 of the peak kinetic
    energy, the motion stays in the workspace and both loops stay closed to < 1e-10 m.

    Without drives the mechanism falls out of the workspace under gravity in a few tenths of a
    second, so the gravity case holds it with the constant torques ``τ0 = G(home)`` (brakes
    released, drives holding the home load): still conservative, with energy
    ``T + V − τ0ᵀ q``. The case without gravity is the truly free motion.
    """
    exc = Excavator() if gravity else Excavator(g=0.0)
    tau = exc.gravity(exc.home)
    qd0 = np.array([0.3, -0.25, 0.4])
    sol = _simulate(exc, tau, qd0, 0.6)
    assert sol.status == 0
    q, qd = sol.y[:3].T, sol.y[3:].T
    kinetic = np.array([exc.kinetic_energy(a, b) for a, b in zip(q, qd, strict=True)])
    energy = kinetic + np.array([exc.potential_energy(a) - tau @ a for a in q])
    assert np.max(np.abs(energy - energy[0])) < 1e-5 * kinetic.max()
    assert all(exc.in_workspace(a) for a in q)
    assert max(np.max(np.abs(exc.loop_residuals(a))) for a in q) < 1e-10
    # it did move: the test would not see missing Coriolis terms in a motionless run
    assert np.max(np.abs(q - exc.home)) > 0.1


def test_energy_test_detects_a_wrong_bias() -> None:
    """The same run with the Coriolis/centrifugal terms dropped drifts far beyond the bound."""

    class NoCoriolis(Excavator):
        def dynamics(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            M, _ = super().dynamics(q, qd)
            return M, super().dynamics(q, np.zeros(3))[1]

    exc = NoCoriolis(g=0.0)
    sol = _simulate(exc, np.zeros(3), np.array([0.3, -0.25, 0.4]), 0.6)
    q, qd = sol.y[:3].T, sol.y[3:].T
    kinetic = np.array([exc.kinetic_energy(a, b) for a, b in zip(q, qd, strict=True)])
    assert np.max(np.abs(kinetic - kinetic[0])) > 1e-3 * kinetic.max()


def test_digging_box_is_inside_the_workspace(exc: Excavator) -> None:
    lo, hi = exc.tip_box[:, 0], exc.tip_box[:, 1]
    worst = np.full(5, np.inf)
    for x in np.linspace(lo[0], hi[0], 9):
        for y in np.linspace(lo[1], hi[1], 7):
            for a in np.linspace(lo[2], hi[2], 7):
                q = exc.inverse_tip(np.array([x, y, a]))
                exc.check_workspace(q)
                worst = np.minimum(worst, exc.transmission_angles(q))
    assert np.degrees(worst.min()) > 20.0  # docs/excavator.md: 21° at the least
    assert exc.tip_in_box(exc.tip_pose(exc.home))
    assert exc.in_workspace(exc.home)


def test_outside_the_workspace(exc: Excavator) -> None:
    assert not exc.tip_in_box(np.array([1.2, -0.3, -math.pi / 2]))
    # bucket crank turned up until coupler 7 and the lug are 8° from aligned: the model still
    # works (margin 5°) but the configuration is outside the workspace (15°)
    q = exc.home + np.array([0.0, 0.0, 0.45])
    assert np.all(np.isfinite(exc.mass_matrix(q)))
    assert math.degrees(exc.transmission_angles(q)[1]) == pytest.approx(8.4, abs=0.1)
    assert not exc.in_workspace(q)
    msg = r"outside the workspace: s78 transmission angle 8\.\d+ deg < workspace_margin 15 deg"
    with pytest.raises(SingularityError, match=msg):
        exc.check_workspace(q)
    # and a configuration that cannot be assembled at all
    assert not exc.in_workspace(exc.home + np.array([0.0, 0.0, -0.3]))


def test_polylines_draw_the_joints(exc: Excavator) -> None:
    q = exc.home
    lines = exc.polylines(q)
    assert all(line.ndim == 2 and line.shape[1] == 2 for line in lines)
    j = dict(zip(("O1", "B", "C", "O4", "P", "D", "O6", "E", "F", "T"), exc.joints(q), strict=True))
    np.testing.assert_allclose(lines[2], np.array([j["B"], j["C"], j["D"]]))
    bucket = lines[-1]
    for name in ("D", "F", "T"):
        assert np.min(np.linalg.norm(bucket - j[name], axis=1)) < 1e-12, name


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"l2": -0.5}, "l2"),
        ({"l7": math.nan}, "l7"),
        ({"phi": math.inf}, "phi"),
        ({"m": (0.6, 1.4, 0.4, -0.6, 1.4, 0.6, 0.6, 1.5)}, r"m\[3\]"),
        ({"m": (1.0, 2.0)}, "m must have 8 values"),
        ({"I": (0.1,) * 7 + (math.nan,)}, r"I\[7\]"),
        ({"s": (0.1, 0.4, 0.2, 0.1, 0.4, 0.1, 2.0)}, r"s\[6\]"),
        ({"g": -9.81}, "g"),
        ({"gear_ratios": (16.0, 0.0, 12.0)}, r"gear_ratios\[1\]"),
        ({"tip_box": ((0.6, 0.9), (-0.2, -0.5), (-2.0, -1.0))}, r"tip_box\[1\]"),
        ({"home": (math.pi / 2, -math.pi / 2, 1.0)}, "home"),
        ({"home": (-1.5708, 2.618, 0.4)}, "home"),
        ({"workspace_margin": 1.2}, "workspace_margin"),
        ({"tip_box": ((0.55, 0.95), (-0.5, -0.25), (-2.1, -1.0))}, "tip_box is not inside"),
        ({"l6": 0.3}, r"tip_box is not inside the workspace .* s67"),
        ({"stroke": 0.3}, "unknown design parameter.*stroke"),
    ],
)
def test_bad_parameters_are_named(overrides: dict[str, Any], match: str) -> None:
    with pytest.raises(ModelError, match=match):
        Excavator(**overrides)


def test_overrides_change_the_model() -> None:
    heavy = Excavator(m=(0.6, 2.8, 0.4, 0.6, 1.4, 0.6, 0.6, 1.5))
    base = Excavator()
    assert heavy.gravity(base.home)[0] > base.gravity(base.home)[0]
    assert Excavator(g=0.0).gravity(base.home) == pytest.approx(np.zeros(3))


def test_gear_ratios_hold_and_move_the_mechanism(exc: Excavator) -> None:
    """Holding the worst gravity load of the digging box takes at most a third of the rated
    current; with the peak current each drive still accelerates its joint at >= 100 rad/s² at the
    largest inertia of the box (rotor inertia reflected through the gear)."""
    n = np.array(exc.gear_ratios)
    g_peak = exc.peak_gravity_torque(samples=5)
    assert np.all(g_peak > 1.0)  # a real load, not a vacuous check
    assert np.all(n * MOTOR_K_T * SIZING_RATED_CURRENT >= 3.0 * g_peak)
    lo, hi = exc.tip_box[:, 0], exc.tip_box[:, 1]
    m_max = np.zeros(3)
    for x in np.linspace(lo[0], hi[0], 5):
        for y in np.linspace(lo[1], hi[1], 5):
            for a in np.linspace(lo[2], hi[2], 5):
                q = exc.inverse_tip(np.array([x, y, a]))
                m_max = np.maximum(m_max, np.diag(exc.mass_matrix(q)))
    accel = (n * MOTOR_K_T * SIZING_PEAK_CURRENT - g_peak) / (m_max + n**2 * MOTOR_J)
    assert np.all(accel >= 100.0)
