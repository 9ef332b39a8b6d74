"""PID law and Ziegler–Nichols tuning from a plant model.

Sign convention as in the fuzzy-PID: the error is ``e = y − r`` and the command is
``u = −(kp e + ki ∫e dt + kd de/dt)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hil.core.errors import ConfigError, ModelError
from plant_emulator.plant import CoupledPlant

__all__ = ["PID", "UltimateGain", "joint_tf", "ultimate_gain", "ziegler_nichols"]


class PID:
    """Discrete PID with the error ``e = y − r``: ``u = −(kp e + ki ∫e + kd ė)``.

    Parameters
    ----------
    kp, ki, kd : float
        Gains (command per rad, per rad·s, per rad/s); non-negative.
    """

    def __init__(self, kp: float, ki: float = 0.0, kd: float = 0.0) -> None:
        for name, v in (("kp", kp), ("ki", ki), ("kd", kd)):
            number = isinstance(v, (int, float)) and not isinstance(v, bool)
            if not (number and math.isfinite(v) and v >= 0):  # the key under controller.params
                raise ConfigError(f"pid.{name} (={v!r}) must be a finite number >= 0")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.integral = 0.0

    def reset(self) -> None:
        self.integral = 0.0

    def preload(self, u: float, e: float, edot: float) -> None:
        """Set the integrator so that the next output for ``(e, ė)`` would be ``u`` (bumpless)."""
        if self.ki > 0:
            self.integral = (-u - self.kp * e - self.kd * edot) / self.ki

    def output(self, e: float, edot: float) -> float:
        """The command for ``(e, ė)`` with the integrator as it is (no integration)."""
        return -(self.kp * e + self.ki * self.integral + self.kd * edot)

    def update(self, e: float, edot: float, dt: float) -> float:
        """One step: integrate ``e`` over ``dt`` (s) and return the command."""
        self.integral += e * dt
        return -(self.kp * e + self.ki * self.integral + self.kd * edot)


@dataclass(frozen=True)
class UltimateGain:
    """The proportional gain ``Ku`` at which the loop oscillates, and the period ``Tu`` (s)."""

    Ku: float
    Tu: float


def ultimate_gain(num: Sequence[float], den: Sequence[float]) -> UltimateGain:
    """Ultimate gain and period of ``G(s) = num/den`` under proportional feedback.

    Finds the phase crossover ``ω180`` (arg G(jω) = −180°) and returns ``Ku = 1/|G(jω180)|``,
    ``Tu = 2π/ω180``.

    Raises
    ------
    ModelError
        If the phase never reaches −180° (a P loop on such a plant never oscillates).
    """
    from scipy.optimize import brentq

    n = np.poly1d(num)
    d = np.poly1d(den)

    ws = np.geomspace(1e-3, 1e6, 4000)
    g = n(1j * ws) / d(1j * ws)
    ph = np.unwrap(np.angle(g))
    idx = np.nonzero(ph <= -np.pi)[0]
    if len(idx) == 0 or idx[0] == 0:
        raise ModelError("ultimate_gain: the plant's phase never crosses -180 degrees")
    k = idx[0]
    w180 = brentq(lambda w: np.interp(np.log(w), np.log(ws), ph) + np.pi, ws[k - 1], ws[k])
    mag = abs(n(1j * w180) / d(1j * w180))
    return UltimateGain(Ku=float(1.0 / mag), Tu=float(2.0 * np.pi / w180))


def ziegler_nichols(ug: UltimateGain) -> dict[str, float]:
    """Classic Ziegler–Nichols PID rules: ``kp = 0.6 Ku``, ``Ti = Tu/2``, ``Td = Tu/8``.

    Returns ``{"kp", "ki", "kd"}`` with ``ki = kp/Ti`` and ``kd = kp·Td``.
    """
    kp = 0.6 * ug.Ku
    return {"kp": kp, "ki": kp / (ug.Tu / 2.0), "kd": kp * ug.Tu / 8.0}


def joint_tf(
    model: CoupledPlant, joint: int, slot: int, scale: float = 1.0
) -> tuple[list[float], list[float]]:
    """Transfer function from drive ``slot``'s command to coordinate ``joint``'s position.

    The coupled plant is linearised at rest at its mechanism's ``home``; ``scale`` converts the
    controller's command unit to the drive's torque command (``N·K_T`` for a current command).
    Returns ``(num, den)``, highest power first.
    """
    from scipy.signal import ss2tf

    from controllers.lqr import linearize

    A, B = linearize(model, model.mechanism.home)
    C = np.zeros((1, A.shape[0]))
    C[0, joint] = 1.0
    num, den = ss2tf(A, B[:, [slot]] * scale, C, np.zeros((1, 1)))
    num = np.trim_zeros(np.where(np.abs(num[0]) < 1e-9 * np.max(np.abs(num[0])), 0.0, num[0]), "f")
    return num.tolist(), list(den)
