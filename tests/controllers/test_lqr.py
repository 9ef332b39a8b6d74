"""LQR design: the paper's K from the model, linearisation of coupled plants, input checks."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.base import wrap_angle
from controllers.lqr import PAPER_K, PAPER_Q, PAPER_R, gain, linearize
from hil.core.errors import ConfigError
from plant_emulator.drive import IdealTorqueDrive, ServoDrive
from plant_emulator.mechanisms import Gymnast
from plant_emulator.plant import CoupledPlant


def test_gain_from_the_model_reproduces_the_papers_K() -> None:
    g = Gymnast()
    A, B = linearize(g, g.home)
    K = gain(A, B, PAPER_Q, PAPER_R)
    np.testing.assert_allclose(K, PAPER_K, rtol=2e-3)
    # and it stabilises the linear model
    assert np.max(np.linalg.eigvals(A - B @ K).real) < 0


def test_gain_from_the_printed_rounded_A_and_B_is_far_off() -> None:
    """Why K is computed from the model: the printed A, B lose the digits K depends on."""
    g = Gymnast()
    A, B = linearize(g, g.home)
    K_printed = gain(np.round(A, 3), np.round(B, 3), PAPER_Q, PAPER_R)
    assert np.max(np.abs(K_printed / PAPER_K - 1)) > 2e-3


def test_ideal_coupled_plant_linearises_like_the_mechanism() -> None:
    g = Gymnast()
    A_m, B_m = linearize(g, g.home)
    A_c, B_c = linearize(CoupledPlant(g, [IdealTorqueDrive()] * 3), g.home)
    np.testing.assert_allclose(A_c, A_m, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(B_c, B_m, rtol=1e-6, atol=1e-9)


def test_servo_coupled_plant_has_current_states() -> None:
    g = Gymnast()
    plant = CoupledPlant(g, [ServoDrive(gear_ratio=50.0)] * 3)
    A, B = linearize(plant, g.home)
    assert A.shape == (11, 11)
    assert B.shape == (11, 3)
    # torque commands act on the currents only (through the current loop), not on q̈ directly
    np.testing.assert_allclose(B[:8], 0.0, atol=1e-9)
    assert np.all(np.abs(np.diag(B[8:])) > 0)


def test_wrap_angle_handles_case1_start() -> None:
    # Case 1 starts at q1 = -3.14: the error to the handstand pi is tiny, not -2 pi
    assert wrap_angle(-3.14 - np.pi) == pytest.approx(2 * np.pi - 3.14 - np.pi)
    assert abs(wrap_angle(-3.14 - np.pi)) < 0.01


def test_gain_rejects_bad_weights() -> None:
    g = Gymnast()
    A, B = linearize(g, g.home)
    with pytest.raises(ConfigError, match="Q has shape"):
        gain(A, B, np.eye(3), PAPER_R)
    with pytest.raises(ConfigError, match="R must be symmetric positive definite"):
        gain(A, B, PAPER_Q, np.zeros((3, 3)))
