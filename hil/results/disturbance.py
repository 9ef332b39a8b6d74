"""How a joint rejects a load disturbance (a fault plan's ``load_torque``): pure functions of a
run's arrays."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from plant_emulator.mechanisms.base import FloatArray

__all__ = ["RECOVERY_BAND", "disturbance_metrics"]

#: the band a joint must be back in, as a fraction of the reference step
RECOVERY_BAND = 0.02


def disturbance_metrics(
    t: FloatArray,
    q: FloatArray,
    r: FloatArray,
    *,
    at_s: float,
    step: float,
    band: float = RECOVERY_BAND,
) -> dict[str, Any]:
    """Peak deviation and recovery time of one joint after a disturbance starting at ``at_s``.

    Parameters
    ----------
    t : ndarray, shape (m,)
        Cycle times (s).
    q : ndarray, shape (m,)
        The joint's position (rad).
    r : ndarray, shape (m,)
        Its reference (rad).
    at_s : float
        When the disturbance starts (s).
    step : float
        The reference step (rad): the band is ``band · |step|`` around the reference.
    band : float
        Fraction of the step.

    Returns
    -------
    dict
        ``peak_deviation`` (rad, signed: the largest ``|q - r|`` at or after ``at_s``, with its
        sign), ``peak_t_s``, ``band_rad``, and ``recovery_time_s``: from ``at_s`` to the first
        cycle from which ``|q - r| <= band_rad`` holds to the end of the run (0 when it never
        left the band, None when it is outside at the end or no cycle follows ``at_s``).
    """
    t = np.asarray(t, dtype=float)
    e = np.asarray(q, dtype=float) - np.asarray(r, dtype=float)
    after = np.flatnonzero((t >= at_s - 1e-9) & np.isfinite(e))
    width = band * abs(step)
    out: dict[str, Any] = {
        "peak_deviation": None,
        "peak_t_s": None,
        "band_rad": width,
        "recovery_time_s": None,
    }
    if not len(after):
        return out
    ea = e[after]
    k = int(np.argmax(np.abs(ea)))
    out["peak_deviation"] = float(ea[k])
    out["peak_t_s"] = float(t[after[k]])
    outside = np.flatnonzero(np.abs(ea) > width)
    if not len(outside):
        out["recovery_time_s"] = 0.0
    elif outside[-1] + 1 < len(after):
        back = float(t[after[outside[-1] + 1]])
        out["recovery_time_s"] = max(0.0, back - at_s) if math.isfinite(back) else None
    return out
