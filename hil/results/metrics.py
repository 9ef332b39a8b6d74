"""Control performance figures from time series: step response and balance. Pure functions."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from plant_emulator.mechanisms.base import FloatArray

__all__ = ["BalanceFigures", "StepFigures", "balance_figures", "step_figures"]


@dataclass(frozen=True)
class StepFigures:
    """Step-response figures; ``None`` where a figure does not exist.

    ``overshoot_pct``: peak over the final value (textbook σ %); ``rise_time_s``: time of first
    reaching the final value (0–100 %); ``rise_time_10_90_s``; ``settling_time_s``: last entry into
    the band of ``±band`` around the final value (relative to the step size);
    ``steady_state_error_pct``: mean error over the last 10 % of the run, relative to the step.
    """

    overshoot_pct: float | None
    rise_time_s: float | None
    rise_time_10_90_s: float | None
    settling_time_s: float | None
    steady_state_error_pct: float | None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _first_crossing(t: FloatArray, y: FloatArray, level: float) -> float | None:
    """First time ``y`` reaches ``level`` (rising), linearly interpolated between samples."""
    idx = np.nonzero(y >= level)[0]
    if len(idx) == 0:
        return None
    k = int(idx[0])
    if k == 0:
        return float(t[0])
    y0, y1 = y[k - 1], y[k]
    return float(t[k - 1] + (level - y0) / (y1 - y0) * (t[k] - t[k - 1]))


def step_figures(
    t: FloatArray, y: FloatArray, initial: float, reference: float, band: float = 0.02
) -> StepFigures:
    """Figures of a step response ``y(t)`` from ``initial`` to ``reference``.

    The response is normalised, ``s = (y − initial)/(reference − initial)``, so that downward
    steps read like upward ones. The final value is the mean of ``s`` over the last 10 % of the
    samples; a response that never settles into the band has no settling time. NaN samples (the
    cycles before the controller's first sample) are left out.
    """
    step = reference - initial
    if step == 0:
        return StepFigures(None, None, None, None, None)
    s = (np.asarray(y) - initial) / step
    t = np.asarray(t)
    known = np.isfinite(s)
    if not known.all():
        s, t = s[known], t[known]
    if len(s) == 0:
        return StepFigures(None, None, None, None, None)
    tail = s[-max(1, len(s) // 10) :]
    final = float(np.mean(tail))
    sse = abs(1.0 - final) * 100.0
    if final <= 0:
        return StepFigures(None, None, None, None, sse)
    overshoot = max(0.0, (float(np.max(s)) - final) / final * 100.0)
    rise = _first_crossing(t, s, final)
    t10 = _first_crossing(t, s, 0.1 * final)
    t90 = _first_crossing(t, s, 0.9 * final)
    rise_10_90 = t90 - t10 if (t10 is not None and t90 is not None) else None
    outside = np.nonzero(np.abs(s - final) > band)[0]
    if len(outside) == 0:
        settling: float | None = float(t[0])
    elif outside[-1] + 1 < len(s) and np.all(np.abs(tail - final) <= band):
        settling = float(t[outside[-1] + 1])
    else:
        settling = None
    return StepFigures(overshoot, rise, rise_10_90, settling, sse)


@dataclass(frozen=True)
class BalanceFigures:
    """``converged``: every angle error below ``angle_tol`` and every speed below ``speed_tol``
    from ``settling_time_s`` on, to the end of the run; ``max_abs_torque_nm`` over the run."""

    converged: bool
    settling_time_s: float | None
    max_abs_torque_nm: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def balance_figures(
    t: FloatArray,
    angle_err: FloatArray,
    speed: FloatArray,
    torque: FloatArray,
    angle_tol: float = 1e-3,
    speed_tol: float = 1e-2,
) -> BalanceFigures:
    """Balance figures from wrapped angle errors (rad, shape (m, n)), speeds (rad/s), torques."""
    inside = np.all(np.abs(angle_err) < angle_tol, axis=1) & np.all(
        np.abs(speed) < speed_tol, axis=1
    )
    tmax = float(np.max(np.abs(torque))) if np.size(torque) else 0.0
    if not inside[-1]:
        return BalanceFigures(False, None, tmax)
    bad = np.nonzero(~inside)[0]
    k = 0 if len(bad) == 0 else int(bad[-1]) + 1
    return BalanceFigures(True, float(t[k]), tmax)
