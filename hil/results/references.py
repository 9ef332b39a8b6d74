"""What a control law followed during a run, recorded with the run. Pure.

A law exposes what it follows through the protocols of :mod:`controllers.base`:
:class:`~controllers.base.Tracking` (``reference``, a callable ``r(t)`` in rad, one value per
joint of ``joints``, evaluated at all times at once by its ``series(t)`` where it has one, as
:class:`~controllers.reference.Reference` does), :class:`~controllers.base.Regulating`
(``q_eq``, rad, every coordinate; the LQR), and a tip path's :class:`~controllers.base.TipPath`
(``pose(t)``). A law that exposes none of them has no reference, and nothing is drawn for it.

The process that runs the law samples it once, at the run's cycle times, into a
:class:`LawReference` (:meth:`LawReference.of`) and writes it beside its records; the figures,
plots and recordings read that record and never need the law (nor rebuild it from the config).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from controllers.base import Controller, Regulating, TipPath, Tracking, wrap_angle
from controllers.reference import StepReference
from hil.results.background_writes import write_bytes_atomic
from hil.results.rundir import load_npz
from plant_emulator.mechanisms.base import FloatArray

__all__ = ["TIP_PATH_SAMPLES", "LawReference", "StepLevels"]

#: points of a tip path's static drawing
TIP_PATH_SAMPLES = 400


@dataclass(frozen=True)
class StepLevels:
    """Where a step starts and ends for one joint (rad), as the step figures measure it."""

    joint: int
    initial: float
    final: float


@dataclass(frozen=True)
class LawReference:
    """A law's reference sampled at a run's cycle times, and what the figures need of the law.

    Attributes
    ----------
    t : ndarray, shape (m,)
        The cycle times (s).
    name : str
        The law's short name (``Controller.name``).
    gain_name : str or None
        A regulator's gain label (``paper``, ``coupled_lqr``), where the law has one.
    joints : tuple of int, or None
        The coordinates a tracking law controls (its ``joints``, else the actuated ones); None
        for a law without a reference.
    reference : ndarray, shape (m, len(joints)), or None
        ``r(t)`` of a tracking law (rad); its last row is where a step ends (:attr:`final`).
    initial : ndarray, shape (len(joints),), or None
        A step reference's initial value (rad); None for other references (a step figure then
        starts from the first measured position).
    q_eq : ndarray, shape (n,), or None
        A regulator's equilibrium (rad).
    tip_pose : ndarray, shape (m, 3), or None
        A tip path's target pose ``(x, y, ψ)`` (m, m, rad) at each cycle.
    tip_path : ndarray, shape (TIP_PATH_SAMPLES, 2), or None
        The whole tip path ``(x, y)`` (m), from its first to its last waypoint, for drawing.
    """

    t: FloatArray
    name: str
    gain_name: str | None = None
    joints: tuple[int, ...] | None = None
    reference: FloatArray | None = None
    initial: FloatArray | None = None
    q_eq: FloatArray | None = None
    tip_pose: FloatArray | None = None
    tip_path: FloatArray | None = None

    @classmethod
    def of(cls, law: Controller, t: FloatArray, *, tip_path: bool = True) -> LawReference:
        """Sample what ``law`` follows at the times ``t`` (s) (``tip_path``: with the whole
        path of a tip-path reference, for its drawing)."""
        t = np.asarray(t, dtype=float)
        out: dict[str, Any] = {
            "t": t,
            "name": law.name,
            "gain_name": getattr(law, "gain_name", None),  # a label some regulators give
        }
        if isinstance(law, Tracking) and callable(law.reference):
            ref = law.reference
            joints = law.plant.actuated if law.joints is None else law.joints
            out["joints"] = tuple(int(j) for j in joints)
            series = getattr(ref, "series", None)
            if not len(t):
                out["reference"] = np.zeros((0, len(np.atleast_1d(ref(0.0)))))
            elif callable(series):  # a Reference: all samples at once
                out["reference"] = np.asarray(series(t), dtype=float)
            else:  # a plain callable r(t): one sample at a time
                out["reference"] = np.array([np.asarray(ref(float(tk)), dtype=float) for tk in t])
            if isinstance(ref, StepReference):
                k = out["reference"].shape[1]
                out["initial"] = np.array(np.broadcast_to(np.asarray(ref.initial, float), (k,)))
            if isinstance(ref, TipPath):
                out["tip_pose"] = np.asarray(ref.pose(t), dtype=float).reshape(-1, 3)
            if isinstance(ref, TipPath) and tip_path:
                w = np.asarray(ref.waypoint_times, dtype=float)
                tt = np.linspace(float(w[0]), float(w[-1]), TIP_PATH_SAMPLES)
                out["tip_path"] = np.asarray(ref.pose(tt), dtype=float)[:, :2]
        elif isinstance(law, Regulating) and law.q_eq is not None:
            out["q_eq"] = np.asarray(law.q_eq, dtype=float)
        return cls(**out)

    # -- what the figures, plots and recordings ask ------------------------------------------
    @property
    def final(self) -> FloatArray | None:
        """``r`` at the last cycle (rad), where a step ends; None without a reference or cycles
        (``series(t)`` gives exactly what ``r(t)`` gives per sample: the tests hold them equal)."""
        if self.reference is None or not len(self.reference):
            return None
        return np.asarray(self.reference[-1])

    def controlled(self, default: Sequence[int]) -> list[int]:
        """The coordinates the law controls: its ``joints``, else ``default``."""
        return list(self.joints) if self.joints is not None else list(default)

    def series(self, n: int, q: FloatArray | None = None) -> FloatArray | None:
        """The reference of every coordinate at the record's times.

        A regulator's ``q_eq`` is given on the branch nearest to the measured positions ``q``
        (rad, shape (m, n)), ``q + wrap(q_eq − q)``, so that it is drawn where the motion goes.

        Returns
        -------
        ndarray, shape (m, n), rad, or None
            NaN on coordinates the law does not follow; None when it has no reference.
        """
        m = len(self.t)
        if self.reference is not None:
            out = np.full((m, n), np.nan)
            if m:
                out[:, self.controlled(range(n))] = self.reference
            return out
        if self.q_eq is not None:
            r = np.tile(self.q_eq, (m, 1))
            if q is not None:
                qq = np.asarray(q, dtype=float).reshape(m, n)
                r = np.where(np.isfinite(qq), qq + wrap_angle(r - qq), r)
            return r
        return None

    def step_levels(self, q_meas: FloatArray) -> list[StepLevels]:
        """Initial and final value of each stepped joint, the way the step figures
        (:func:`hil.results.figures.figures`) take them: the final value is ``r`` at the last
        cycle; the initial value is the step reference's ``initial``, or the first measured
        position for any other reference."""
        if self.final is None:
            return []
        joints = self.controlled(range(q_meas.shape[1]))
        initial = self.initial if self.initial is not None else q_meas[0, joints]
        return [
            StepLevels(j, float(initial[k]), float(self.final[k])) for k, j in enumerate(joints)
        ]

    def for_cycles(self, m: int) -> LawReference | None:
        """The record of a run's first ``m`` cycles (a trace of ``m`` rows), or None where it
        holds fewer: then it cannot say what the law followed at every row."""
        if len(self.t) < m:
            return None
        return self if len(self.t) == m else self.rows(slice(0, m))

    def rows(self, index: Any) -> LawReference:
        """The record at some of its cycles (``index`` into ``t``: a slice or an index array)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        for key in ("t", "reference", "tip_pose"):
            if out[key] is not None:
                out[key] = out[key][index]
        return LawReference(**out)

    # -- the file ----------------------------------------------------------------------------
    def save(self, path: Path) -> None:
        """Write the record as ``.npz`` (absent fields are left out), atomically: a process
        killed while it writes leaves the file it had, or none, never a part of one."""
        arrays: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None:
                arrays[f.name] = np.asarray(v)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        write_bytes_atomic(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> LawReference | None:
        """A record written by :meth:`save`, or None if the file is missing or unreadable (one
        cut short, as a run stopped by a second Ctrl-C can leave an older bench's)."""
        data = load_npz(path)
        if data is None:
            return None
        out: dict[str, Any] = {k: data.get(k) for k in (f.name for f in fields(cls))}
        out["name"] = str(out["name"])
        if out["gain_name"] is not None:
            out["gain_name"] = str(out["gain_name"])
        if out["joints"] is not None:
            out["joints"] = tuple(int(j) for j in out["joints"])
        return cls(**out)
