"""The gymnast of paper 001: model properties and the paper's linearisation."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.lqr import linearize
from hil.core.errors import ModelError
from plant_emulator.drive import IdealTorqueDrive
from plant_emulator.mechanisms import Gymnast
from plant_emulator.plant import CoupledPlant

# paper 001, Sec. 4, printed to three decimals (A[6,0] to two)
PAPER_A_LOWER = np.array(
    [
        [19.377, -65.889, 4.418, -0.540],
        [-20.973, 156.53, -22.105, 2.702],
        [2.15, -122.053, 83.828, -29.954],
        [-0.727, 41.294, -86.949, 87.271],
    ]
)
PAPER_B_LOWER = np.array(
    [
        [-0.568, 0.397, -0.134],
        [1.317, -1.261, 0.672],
        [-1.261, 3.209, -4.130],
        [0.672, -4.130, 8.789],
    ]
)
# decimals printed for each entry of A's lower block
A_DECIMALS = np.array([[3, 3, 3, 3], [3, 2, 3, 3], [2, 3, 3, 3], [3, 3, 3, 3]])

rng = np.random.default_rng(7)


def _printed(value: float, decimals: int) -> float:
    return round(value + 1e-12, decimals)  # the paper rounds half up


def test_linearisation_reproduces_the_papers_A_and_B_to_the_printed_digits() -> None:
    g = Gymnast()
    A, B = linearize(g, g.home)
    np.testing.assert_array_equal(A[:4, :4], 0.0)
    np.testing.assert_array_equal(A[:4, 4:], np.eye(4))
    np.testing.assert_allclose(A[4:, 4:], 0.0, atol=1e-9)
    for i in range(4):
        for j in range(4):
            d = A_DECIMALS[i, j]
            assert _printed(A[4 + i, j], d) == pytest.approx(PAPER_A_LOWER[i, j], abs=1e-9), (i, j)
        for j in range(3):
            assert _printed(B[4 + i, j], 3) == pytest.approx(PAPER_B_LOWER[i, j], abs=1e-9), (i, j)
    np.testing.assert_array_equal(B[:4], 0.0)


def test_home_is_the_handstand() -> None:
    g = Gymnast()
    np.testing.assert_array_equal(g.home, [np.pi, 0, 0, 0])
    np.testing.assert_allclose(g.bias(g.home, np.zeros(4)), 0.0, atol=1e-12)
    # the whole body stands above the bar
    assert np.all(g.bodies(g.home)[:, 1] > 0)
    assert g.actuated == (1, 2, 3)
    assert g.passive == (0,)


@pytest.mark.parametrize("seed", range(5))
def test_mass_matrix_symmetric_positive_definite(seed: int) -> None:
    g = Gymnast()
    q = np.random.default_rng(seed).uniform(-np.pi, np.pi, 4)
    M = g.mass_matrix(q)
    np.testing.assert_allclose(M, M.T, atol=1e-12)
    assert np.min(np.linalg.eigvalsh(M)) > 0


def test_kinetic_energy_matches_the_bodies() -> None:
    """½ q̇ᵀ M q̇ equals Σ ½ m v² + ½ I ω², velocities from finite differences of ``bodies``."""
    g = Gymnast()
    mi = g.body_inertia
    for _ in range(5):
        q = rng.uniform(-np.pi, np.pi, 4)
        qd = rng.normal(0, 2, 4)
        h = 1e-6
        vel = (g.bodies(q + h * qd) - g.bodies(q - h * qd)) / (2 * h)
        ke = 0.5 * np.sum(mi[:, 0] * (vel[:, 0] ** 2 + vel[:, 1] ** 2) + mi[:, 1] * vel[:, 2] ** 2)
        assert g.kinetic_energy(q, qd) == pytest.approx(ke, rel=1e-7)


def test_gravity_is_the_gradient_of_the_potential() -> None:
    g = Gymnast()
    q = rng.uniform(-np.pi, np.pi, 4)
    h = 1e-6
    grad = [
        (g.potential_energy(q + h * e) - g.potential_energy(q - h * e)) / (2 * h) for e in np.eye(4)
    ]
    np.testing.assert_allclose(g.bias(q, np.zeros(4)), grad, rtol=1e-7, atol=1e-7)
    # and the potential is that of the centres of mass
    y = g.bodies(q)[:, 1]
    assert g.potential_energy(q) == pytest.approx(g.g * float(g.m @ y))


def test_bias_is_consistent_with_M() -> None:
    """Velocity terms h = bias − G obey Lagrange, h = Ṁ q̇ − ½ ∂(q̇ᵀ M q̇)/∂q, so q̇ᵀ(Ṁ − 2C)q̇ = 0."""
    g = Gymnast()
    eps = 1e-6
    for _ in range(5):
        q = rng.uniform(-np.pi, np.pi, 4)
        qd = rng.normal(0, 2, 4)
        h = g.bias(q, qd) - g.bias(q, np.zeros(4))
        Mdot = (g.mass_matrix(q + eps * qd) - g.mass_matrix(q - eps * qd)) / (2 * eps)
        dT = np.array(
            [
                (qd @ g.mass_matrix(q + eps * e) @ qd - qd @ g.mass_matrix(q - eps * e) @ qd)
                / (2 * eps)
                for e in np.eye(4)
            ]
        )
        np.testing.assert_allclose(h, Mdot @ qd - 0.5 * dT, rtol=1e-6, atol=1e-6)
        assert qd @ (Mdot @ qd - 2 * h) == pytest.approx(
            0.0, abs=1e-6 * float(np.abs(qd @ Mdot @ qd)) + 1e-9
        )


def test_energy_conserved_in_free_motion() -> None:
    """From 0.05 rad off the handstand, no torque, no friction: drift over 2 s < 1e-6 of the peak
    kinetic energy at the plant's default integration step (RK4, 0.5 ms)."""
    g = Gymnast()
    plant = CoupledPlant(g, [IdealTorqueDrive()] * 3)
    x = plant.initial_state(g.home + np.array([0.05, -0.05, 0.03, 0.02]), np.array([0.1, 0, 0, 0]))
    e0 = plant.energy(x)
    drift = 0.0
    peak_ke = 0.0
    for _ in range(2000):
        x = plant.step(x, np.zeros(3), 1e-3)
        drift = max(drift, abs(plant.energy(x) - e0))
        peak_ke = max(peak_ke, g.kinetic_energy(x[:4], x[4:8]))
    assert peak_ke > 100.0  # it really fell
    assert drift < 1e-6 * peak_ke


@pytest.mark.parametrize(
    ("kwargs", "culprit"),
    [
        ({"m": [1.0, 2.0, 3.0]}, "m must have 4 values"),
        ({"I": [0.2, -1.0, 0.1, 0.1]}, r"I\[1\]"),
        ({"l": [0.5, float("nan"), 0.3, 0.3]}, r"l\[1\]"),
        ({"g": 0.0}, "g"),
    ],
)
def test_bad_parameters_name_the_culprit(kwargs: dict[str, object], culprit: str) -> None:
    with pytest.raises(ModelError, match=culprit):
        Gymnast(**kwargs)  # type: ignore[arg-type]
