"""The reference a control law follows, as time series (for plots and recordings). Pure.

A law exposes what it follows by convention (see :mod:`controllers.base`): ``reference`` (a
callable ``r(t)``, rad, one value per joint of ``joints``; evaluated at all times at once by its
``series(t)`` where it has one, as :class:`~controllers.reference.Reference` does) for tracking
laws, ``q_eq`` (rad, all coordinates) for a regulator such as the LQR; a tip-path reference also
has ``pose(t)``. A law that exposes neither has no reference, and nothing is drawn for it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.base import wrap_angle
from controllers.reference import StepReference
from plant_emulator.mechanisms.base import FloatArray

__all__ = ["StepLevels", "reference_series", "step_levels", "tip_reference"]


def reference_series(
    law: Any, t: FloatArray, n: int, q: FloatArray | None = None
) -> FloatArray | None:
    """The reference of every coordinate at the times ``t`` (s).

    A regulator's ``q_eq`` is an angle the law reaches by wrapped errors (``q_eq`` and
    ``q_eq ± 2π`` are the same target): given the measured positions ``q`` (rad, shape
    (len(t), n)), it is returned on the branch nearest to them, ``q + wrap(q_eq − q)``, so that
    it is drawn where the motion goes.

    Returns
    -------
    ndarray, shape (len(t), n), rad, or None
        NaN on coordinates the law does not follow; ``None`` when the law has no reference.
    """
    t = np.asarray(t, dtype=float)
    ref = getattr(law, "reference", None)
    if callable(ref):
        joints = list(getattr(law, "joints", range(n)))
        out = np.full((len(t), n), np.nan)
        if len(t):
            series = getattr(ref, "series", None)
            if callable(series):  # a Reference: all samples at once
                out[:, joints] = np.asarray(series(t), dtype=float)
            else:  # a plain callable r(t): one sample at a time
                out[:, joints] = np.array([np.asarray(ref(float(tk)), dtype=float) for tk in t])
        return out
    q_eq = getattr(law, "q_eq", None)
    if q_eq is not None:
        r = np.tile(np.asarray(q_eq, dtype=float), (len(t), 1))
        if q is not None:
            qq = np.asarray(q, dtype=float).reshape(len(t), n)
            r = np.where(np.isfinite(qq), qq + wrap_angle(r - qq), r)
        return r
    return None


def tip_reference(law: Any, t: FloatArray) -> FloatArray | None:
    """The tip pose ``(x, y, ψ)`` (m, m, rad) of a tip-path reference at ``t``, shape (m, 3)."""
    ref = getattr(law, "reference", None)
    pose = getattr(ref, "pose", None)
    if pose is None:
        return None
    return np.asarray(pose(np.asarray(t, dtype=float)), dtype=float).reshape(-1, 3)


@dataclass(frozen=True)
class StepLevels:
    """Where a step starts and ends for one joint (rad), as the step figures measure it."""

    joint: int
    initial: float
    final: float


def step_levels(law: Any, q_meas: FloatArray, t_end: float, n: int) -> list[StepLevels]:
    """Initial and final value of each stepped joint, the way
    :func:`hil.results.figures.figures` takes them: the final value is ``r(t_end)``; the initial
    value is the step reference's ``initial``, or the first measured position for any other
    reference."""
    ref = getattr(law, "reference", None)
    if not callable(ref):
        return []
    joints = list(getattr(law, "joints", range(n)))
    final = np.asarray(ref(t_end), dtype=float)
    initial = (
        np.asarray(ref.initial, dtype=float)
        if isinstance(ref, StepReference)
        else q_meas[0, joints]
    )
    return [
        StepLevels(j, float(np.broadcast_to(initial, final.shape)[k]), float(final[k]))
        for k, j in enumerate(joints)
    ]
