"""The AC servo motor of paper 000 (eq. 6) and its drive."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import ss2tf

from hil.core.errors import ModelError
from plant_emulator.drive import CommandMapping, IdealTorqueDrive, ServoDrive
from plant_emulator.mechanisms import Shaft
from plant_emulator.motor import ServoMotor
from plant_emulator.plant import CoupledPlant

# paper 000, Sec. 2.1
K_PI, K_E, K_T, K_I, J, R_S, L = 10.0, 1.17, 1.17, 0.51, 19e-4, 2.0, 0.1


def test_defaults_are_the_papers() -> None:
    m = ServoMotor()
    assert (m.K_pi, m.K_E, m.K_T, m.K_i, m.J, m.R_s, m.L, m.B) == (
        K_PI,
        K_E,
        K_T,
        K_I,
        J,
        R_S,
        L,
        0.0,
    )


def test_speed_tf_is_eq6_as_written() -> None:
    (num_i, den_i), (num_t, den_t) = ServoMotor().speed_tf()
    den = [1.0, (R_S + K_PI * K_I) / L, K_E * K_T / (J * L)]
    np.testing.assert_allclose(den_i, den, rtol=1e-12)
    np.testing.assert_allclose(den_t, den, rtol=1e-12)
    np.testing.assert_allclose(num_i, [K_T * K_PI / (J * L)], rtol=1e-12)
    np.testing.assert_allclose(num_t, [1.0 / J, (R_S + K_PI * K_I) / (J * L)], rtol=1e-12)
    assert all(c > 0 for c in num_i + num_t)
    # the numbers themselves, for the reader: s^2 + 71 s + 7204.7
    assert den_i[1] == pytest.approx(71.0)
    assert den_i[2] == pytest.approx(7204.7368, rel=1e-6)


def test_state_space_gives_the_same_transfer_functions() -> None:
    m = ServoMotor()
    A, B = m.state_space()
    C = np.array([[0.0, 1.0, 0.0]])  # rotor speed
    (num_i, den), (num_t, _) = m.speed_tf()
    for col, num, sign in ((0, num_i, 1.0), (1, num_t, -1.0)):
        n, d = ss2tf(A, B[:, [col]], C, np.zeros((1, 1)))
        # ss2tf includes the pure integrator of the angle state: d = s * den
        np.testing.assert_allclose(d, np.polymul(den, [1.0, 0.0]), rtol=1e-9)
        expected = sign * np.polymul(num, [1.0, 0.0])
        np.testing.assert_allclose(n[0][-len(expected) :], expected, rtol=1e-9)
        np.testing.assert_allclose(n[0][: -len(expected)], 0.0, atol=1e-9)


def test_standstill_current_gain_about_1_41() -> None:
    m = ServoMotor()
    assert m.standstill_current_gain == pytest.approx(K_PI / (R_S + K_PI * K_I))
    assert round(m.standstill_current_gain, 2) == 1.41
    # the drive with mapping "none" and a locked rotor (huge load) settles to i = 1.41 * I
    drive = ServoDrive(mapping=CommandMapping.NONE)
    plant = CoupledPlant(Shaft(inertia=1e9), [drive])
    x = plant.initial_state(np.zeros(1))
    I_cmd = 2.0
    for _ in range(400):
        x = plant.step(x, np.array([I_cmd * K_T]), 1e-3)
    assert x[2] == pytest.approx(m.standstill_current_gain * I_cmd, rel=1e-4)


@pytest.mark.parametrize(
    ("mapping", "speed_matters"),
    [(CommandMapping.BACK_EMF, False), (CommandMapping.STANDSTILL, True)],
)
def test_command_mapping_steady_current(mapping: CommandMapping, speed_matters: bool) -> None:
    """back_emf feeds the back-EMF forward (exact at any speed); standstill is exact at rest."""
    drive = ServoDrive(mapping=mapping, gear_ratio=10.0)
    torque = 20.0
    i_target = torque / (drive.gear_ratio * K_T)
    for omega in (0.0, 50.0):
        I_cmd = drive.current_command(torque, omega)
        # steady state of the current loop: 0 = K_pi (I - K_i i) - R_s i - K_E omega
        i_ss = (K_PI * I_cmd - K_E * omega) / (R_S + K_PI * K_I)
        if omega == 0.0 or not speed_matters:
            assert i_ss == pytest.approx(i_target)
        else:
            assert abs(i_ss - i_target) > 1.0


def test_current_limit_caps_the_target_current() -> None:
    drive = ServoDrive(current_limit=5.0, mapping=CommandMapping.STANDSTILL)
    assert drive.current_command(1e6, 0.0) * drive.motor.standstill_current_gain == pytest.approx(
        5.0
    )
    assert drive.peak_joint_torque == pytest.approx(5.0 * K_T)


def test_voltage_limit_bounds_di_dt() -> None:
    drive = ServoDrive(voltage_limit=24.0)
    assert drive.current_derivative(1e3, 0.0, 0.0) == pytest.approx(24.0 / L)


def test_gear_ratio_reflects_inertia_and_resolution() -> None:
    d = ServoDrive(gear_ratio=50.0, encoder_cpr=16384)
    assert d.reflected_inertia == pytest.approx(2500 * J)
    assert d.joint_rad_per_count == pytest.approx(2 * math.pi / (16384 * 50))


def test_ideal_drive_torque_is_the_command() -> None:
    plant = CoupledPlant(Shaft(inertia=2.0), [IdealTorqueDrive(torque_limit=10.0)])
    x = plant.initial_state(np.zeros(1))
    assert plant.joint_torque(x, np.array([3.0]))[0] == 3.0
    assert plant.joint_torque(x, np.array([30.0]))[0] == 10.0
    x = plant.step(x, np.array([4.0]), 0.5)
    assert x[1] == pytest.approx(4.0 / 2.0 * 0.5)  # no lag, no rotor inertia


@pytest.mark.parametrize(
    ("kwargs", "culprit"),
    [({"J": -1.0}, "J"), ({"L": float("nan")}, "L"), ({"K_T": 0.0}, "K_T"), ({"B": -0.1}, "B")],
)
def test_bad_motor_parameters_name_the_culprit(kwargs: dict[str, float], culprit: str) -> None:
    with pytest.raises(ModelError, match=rf"ServoMotor: parameter {culprit} "):
        ServoMotor(**kwargs)


def test_bad_drive_parameters_name_the_culprit() -> None:
    with pytest.raises(ModelError, match="gear_ratio"):
        ServoDrive(gear_ratio=-3.0)
    with pytest.raises(ModelError, match="encoder_cpr"):
        ServoDrive(encoder_cpr=0)
    with pytest.raises(ModelError, match="mapping"):
        ServoDrive(mapping="sideways")  # type: ignore[arg-type]
