"""Servo drives: a motor, a gearbox, limits and an encoder; and the ideal torque drive.

A drive turns a command into joint torque. The realistic :class:`ServoDrive` wraps the
:class:`~plant_emulator.motor.ServoMotor` of paper 000: its P current loop, back-EMF and rotor
inertia act at the joint through the gear ratio ``N`` (motor turns per joint turn):

    joint torque      τ = N K_T i
    reflected inertia N² J           (added to the mechanism's M on the driven coordinate)
    rotor speed       ω = N q̇         (the back-EMF ``K_E ω`` acts on the current loop)

How a torque command ``τ*`` becomes the driver's current command ``I`` is the drive's
:class:`CommandMapping` (the drive knows its own rotor speed ``ω`` from its encoder):

- ``back_emf`` (default): ``I = (R' i* + K_E ω) / K_pi`` with ``i* = τ*/(N K_T)`` and
  ``R' = R_s + K_pi K_i``: the steady state of the current loop then gives ``i = i*`` at any speed
  (back-EMF feed-forward, as a drive with a well-tuned current loop behaves).
- ``standstill``: ``I = i* / k0`` with ``k0 = K_pi/R'`` ≈ 1.41: exact at standstill only; the
  back-EMF acts as viscous damping ``N² K_T K_E / R'`` at the joint.
- ``none``: ``I = i*``: the paper's raw loop (``i ≈ 1.41 i*`` at standstill).

The target current is limited to ``±current_limit`` and the loop voltage to ``±voltage_limit``.
:class:`IdealTorqueDrive` is the papers' own simulation assumption: ``τ = τ*``, no inertia, no lag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

from hil.core.errors import ModelError
from plant_emulator.motor import ServoMotor
from plant_emulator.params import check_positive

__all__ = ["CommandMapping", "Drive", "IdealTorqueDrive", "ServoDrive"]


class CommandMapping(str, Enum):
    """How a torque command becomes the current command ``I`` (see the module docstring)."""

    BACK_EMF = "back_emf"
    STANDSTILL = "standstill"
    NONE = "none"


@dataclass(frozen=True)
class ServoDrive:
    """A servo drive: paper 000's motor and P current loop, a gearbox, limits, an encoder.

    Parameters
    ----------
    motor : ServoMotor
        Motor and current-loop parameters (paper 000 defaults).
    gear_ratio : float
        ``N``, motor revolutions per joint revolution (> 0).
    current_limit : float
        Peak current (A); the target current is limited to ± this.
    voltage_limit : float
        Output voltage limit of the current loop (V).
    rated_current : float
        Rated current (A); the rated torque (CiA 402 0x6076, motor side) is ``K_T·rated_current``.
    encoder_cpr : int
        Encoder increments per motor revolution (the position is quantised to these).
    mapping : CommandMapping
        How a torque command becomes the current command ``I``.
    """

    motor: ServoMotor = field(default_factory=ServoMotor)
    gear_ratio: float = 1.0
    current_limit: float = 24.0
    voltage_limit: float = 300.0
    rated_current: float = 8.0
    encoder_cpr: int = 16384
    mapping: CommandMapping = CommandMapping.BACK_EMF

    kind = "servo"

    def __post_init__(self) -> None:
        owner = "ServoDrive"
        check_positive("gear_ratio", self.gear_ratio, owner=owner)
        check_positive("current_limit", self.current_limit, owner=owner)
        check_positive("voltage_limit", self.voltage_limit, owner=owner)
        check_positive("rated_current", self.rated_current, owner=owner)
        if not isinstance(self.encoder_cpr, int) or self.encoder_cpr < 1:
            raise ModelError(
                f"{owner}: encoder_cpr (={self.encoder_cpr!r}) must be an integer >= 1"
            )
        if not isinstance(self.mapping, CommandMapping):
            object.__setattr__(self, "mapping", _mapping(self.mapping, owner))

    @property
    def rated_torque(self) -> float:
        """Rated torque at the motor shaft (N·m), CiA 402 0x6076."""
        return self.motor.K_T * self.rated_current

    @property
    def peak_joint_torque(self) -> float:
        """Largest joint torque the current limit allows (N·m)."""
        return self.gear_ratio * self.motor.K_T * self.current_limit

    @property
    def reflected_inertia(self) -> float:
        """Rotor inertia seen at the joint, ``N² J`` (kg·m²)."""
        return self.gear_ratio**2 * self.motor.J

    @property
    def joint_rad_per_count(self) -> float:
        """Joint angle of one encoder increment (rad)."""
        return 2.0 * math.pi / (self.encoder_cpr * self.gear_ratio)

    def current_command(self, torque_cmd: float, rotor_speed: float) -> float:
        """Current command ``I`` (A) for a joint torque command (N·m) at ``rotor_speed`` (rad/s)."""
        m = self.motor
        i_target = torque_cmd / (self.gear_ratio * m.K_T)
        i_target = min(max(i_target, -self.current_limit), self.current_limit)
        if self.mapping is CommandMapping.BACK_EMF:
            return (m.loop_resistance * i_target + m.K_E * rotor_speed) / m.K_pi
        if self.mapping is CommandMapping.STANDSTILL:
            return i_target / m.standstill_current_gain
        return i_target

    def current_derivative(self, I_cmd: float, i: float, rotor_speed: float) -> float:
        """``di/dt`` (A/s) of the current loop for command ``I`` (A), limits applied."""
        m = self.motor
        v = m.loop_voltage(I_cmd, i)
        v = min(max(v, -self.voltage_limit), self.voltage_limit)
        return m.current_derivative(i, rotor_speed, v)


@dataclass(frozen=True)
class IdealTorqueDrive:
    """The papers' assumption: joint torque equals the command; no inertia, no lag.

    Parameters
    ----------
    torque_limit : float
        Joint torque limit (N·m); ``inf`` for none.
    encoder_cpr : int
        Encoder increments per joint revolution (no gearbox).
    rated_torque : float
        Torque of 1000 per mille (N·m), for the CiA 402 torque objects.
    """

    torque_limit: float = math.inf
    encoder_cpr: int = 1 << 20
    rated_torque: float = 100.0
    gear_ratio: float = 1.0

    kind = "ideal"

    def __post_init__(self) -> None:
        owner = "IdealTorqueDrive"
        check_positive("rated_torque", self.rated_torque, owner=owner)
        if not (self.torque_limit > 0):
            raise ModelError(f"{owner}: torque_limit (={self.torque_limit!r}) must be > 0")
        if not isinstance(self.encoder_cpr, int) or self.encoder_cpr < 1:
            raise ModelError(
                f"{owner}: encoder_cpr (={self.encoder_cpr!r}) must be an integer >= 1"
            )
        if self.gear_ratio != 1.0:
            raise ModelError(f"{owner}: gear_ratio must be 1 (an ideal drive has no gearbox)")

    @property
    def reflected_inertia(self) -> float:
        return 0.0

    @property
    def peak_joint_torque(self) -> float:
        return self.torque_limit

    @property
    def joint_rad_per_count(self) -> float:
        return 2.0 * math.pi / self.encoder_cpr


Drive = ServoDrive | IdealTorqueDrive


def _mapping(value: object, owner: str) -> CommandMapping:
    try:
        return CommandMapping(value)
    except ValueError:
        allowed = ", ".join(m.value for m in CommandMapping)
        raise ModelError(f"{owner}: mapping (={value!r}) must be one of {allowed}") from None
