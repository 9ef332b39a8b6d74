"""The drives' data sheet, from the scenario: the power-on values of their scaling objects.

One function for the two sides that must agree on them: the emulator powers its nodes on with
them (:mod:`hil.processes.emulator`), and the controller process expects them of the drives it
finds at start-up (:mod:`hil.processes.drive_check`). The controller's expectation comes from its
design model (:func:`hil.processes.drive_check.expected_nodes`), so a plant that differs from the
design is refused before anything is enabled.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

from plant_emulator.drive import IdealTorqueDrive, ServoDrive

__all__ = ["ENCODER_RANGE_REVS", "drive_parameters", "encoder_parameters"]

#: revolutions the emulated CiA 406 encoder counts before it wraps (0x6502)
ENCODER_RANGE_REVS = 2048


def drive_parameters(drive: ServoDrive | IdealTorqueDrive) -> dict[Any, Any]:
    """Power-on values of a drive's scaling objects, as its data sheet would give them.

    0x6075 rated current (mA), 0x6076 rated torque (mN·m, motor side), 0x6072 max torque (per
    mille of 0x6076), 0x608F encoder increments per motor revolution, 0x6091 gear ratio (motor
    revolutions per shaft revolution, as the nearest fraction with a denominator up to 1000).
    """
    if isinstance(drive, ServoDrive):
        rated_mnm = round(drive.rated_torque * 1000)
        rated_ma = round(drive.rated_current * 1000)
        max_pm = round(drive.current_limit / drive.rated_current * 1000)
        num, den = _ratio(drive.gear_ratio)
        cpr = drive.encoder_cpr
    else:
        rated_mnm = round(drive.rated_torque * 1000)
        rated_ma = 1000
        max_pm = (
            32767
            if math.isinf(drive.torque_limit)
            else round(drive.torque_limit / drive.rated_torque * 1000)
        )
        num, den = 1, 1
        cpr = drive.encoder_cpr
    return {
        0x6075: rated_ma,
        0x6076: rated_mnm,
        0x6072: min(max_pm, 32767),
        (0x608F, 1): cpr,
        (0x608F, 2): 1,
        (0x6091, 1): num,
        (0x6091, 2): den,
    }


def encoder_parameters(cpr: int) -> dict[Any, Any]:
    """Power-on values of a CiA 406 encoder of ``cpr`` measuring units per revolution."""
    return {0x6501: cpr, 0x6502: ENCODER_RANGE_REVS, 0x6001: cpr, 0x6002: cpr * ENCODER_RANGE_REVS}


def _ratio(x: float) -> tuple[int, int]:
    f = Fraction(x).limit_denominator(1000)
    return f.numerator, f.denominator
