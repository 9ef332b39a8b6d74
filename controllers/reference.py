"""References (set-points and trajectories) a controller follows: pure functions of time.

A ``tip_path`` (:class:`TipPathReference`) is given in the task space of a mechanism with a tool
tip (the excavator's bucket: ``x, y`` in m and the bucket angle ``ψ`` in rad) and converted to
joint angles once, at design time, through the mechanism's pure inverse kinematics; the controller
then follows the joint table like any other.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hil.core.errors import ConfigError, ModelError
from plant_emulator.mechanisms.base import FloatArray

__all__ = [
    "Reference",
    "StepReference",
    "TableReference",
    "TipKinematics",
    "TipPathReference",
    "make_reference",
    "tip_path",
]


class Reference:
    """A reference ``r(t)`` (rad), shape ``(k,)`` for the ``k`` controlled joints."""

    def __call__(self, t: float) -> FloatArray:  # pragma: no cover - abstract
        raise NotImplementedError

    def series(self, t: FloatArray) -> FloatArray:
        """``r`` at each of the times ``t`` (s): shape (len(t), k), one sample at a time."""
        return np.array([np.asarray(self(float(tk)), dtype=float) for tk in np.asarray(t)])


@dataclass(frozen=True)
class StepReference(Reference):
    """``initial`` before ``t0`` (s), ``value`` from then on (rad)."""

    value: FloatArray
    initial: FloatArray
    t0: float = 0.0

    def __call__(self, t: float) -> FloatArray:
        return self.value if t >= self.t0 else self.initial

    def series(self, t: FloatArray) -> FloatArray:
        """``r`` at each of the times ``t`` (s): shape (len(t), k)."""
        tt = np.asarray(t, dtype=float)[:, None]
        value = np.asarray(self.value, dtype=float)
        initial = np.asarray(self.initial, dtype=float)
        return np.where(tt >= self.t0, value, initial)


@dataclass(frozen=True)
class TableReference(Reference):
    """Piecewise-linear interpolation of ``values`` (shape (m, k), rad) at ``times`` (s)."""

    times: FloatArray
    values: FloatArray

    def __call__(self, t: float) -> FloatArray:
        return np.array(
            [np.interp(t, self.times, self.values[:, j]) for j in range(self.values.shape[1])]
        )

    def series(self, t: FloatArray) -> FloatArray:
        """``r`` at each of the times ``t`` (s): shape (len(t), k)."""
        tt = np.asarray(t, dtype=float)
        out = np.empty((len(tt), self.values.shape[1]))
        for j in range(self.values.shape[1]):
            out[:, j] = np.interp(tt, self.times, self.values[:, j])
        return out


@runtime_checkable
class TipKinematics(Protocol):
    """What a tip path needs of a mechanism (e.g. :class:`~plant_emulator.mechanisms.Excavator`).

    ``tip_pose(q)`` gives the tip pose ``(x, y, ψ)`` (m, m, rad), ``inverse_tip(pose, q_guess)``
    the joint angles for a pose (raising :class:`~hil.core.errors.ModelError` when out of reach),
    ``check_workspace(q)`` raises :class:`~hil.core.errors.ModelError` outside the workspace.
    """

    n: int

    def tip_pose(self, q: FloatArray) -> FloatArray: ...

    def inverse_tip(self, pose: FloatArray, q_guess: FloatArray | None = None) -> FloatArray: ...

    def check_workspace(self, q: FloatArray) -> None: ...


@dataclass(frozen=True)
class TipPathReference(TableReference):
    """A tool-tip path through ``waypoints`` at ``waypoint_times``, as a dense joint table.

    ``times``/``values`` (inherited) are the joint angles (rad) sampled from the inverse
    kinematics every ``sample_period`` and interpolated linearly in between; :meth:`pose` is the
    tip path itself, ``(x, y, ψ)`` (m, m, rad), held at its ends. Build with :func:`tip_path`.
    """

    waypoint_times: FloatArray = field(default_factory=lambda: np.zeros(0))
    path: Callable[[FloatArray], FloatArray] | None = field(default=None, repr=False)

    def pose(self, t: float | FloatArray) -> FloatArray:
        """Tip pose(s) of the path at time(s) ``t`` (s): shape (3,) or (len(t), 3)."""
        assert self.path is not None
        tt = np.clip(np.asarray(t, dtype=float), self.waypoint_times[0], self.waypoint_times[-1])
        return np.asarray(self.path(tt), dtype=float)


def _path_function(
    times: FloatArray, poses: FloatArray, interpolation: str
) -> Callable[[FloatArray], FloatArray]:
    if interpolation == "pchip":
        from scipy.interpolate import PchipInterpolator

        return PchipInterpolator(times, poses, axis=0)

    def linear(t: FloatArray) -> FloatArray:
        return np.stack([np.interp(t, times, poses[:, j]) for j in range(poses.shape[1])], axis=-1)

    return linear


def _fmt(v: FloatArray) -> str:
    return "[" + ", ".join(f"{float(x):.6g}" for x in v) + "]"


def tip_path(
    mechanism: TipKinematics,
    times: Sequence[float] | FloatArray,
    waypoints: Sequence[Sequence[float]] | FloatArray,
    *,
    interpolation: str = "pchip",
    sample_period: float = 1e-3,
    joints: Sequence[int] | None = None,
) -> TipPathReference:
    """Convert a tip path to a joint-angle table through ``mechanism.inverse_tip``.

    Parameters
    ----------
    mechanism : TipKinematics
        The design model's mechanism (pure kinematics only).
    times : sequence of float, shape (m,)
        Waypoint times (s), strictly increasing, at least two.
    waypoints : array_like, shape (m, 3)
        Tip poses ``(x, y, ψ)`` (m, m, rad) at those times.
    interpolation : {"pchip", "linear"}
        Between waypoints: shape-preserving cubic (``scipy.interpolate.PchipInterpolator``:
        continuous velocity, no overshoot beyond neighbouring waypoints) or straight lines.
    sample_period : float
        Spacing of the inverse-kinematics samples (s).
    joints : sequence of int, optional
        Which coordinates the table holds (default all ``mechanism.n``).

    Raises
    ------
    ConfigError
        Naming ``reference.waypoints[i]`` for a waypoint out of reach or outside the workspace,
        or the two waypoints between which the interpolated path leaves the workspace; naming the
        key for malformed times, waypoints, interpolation or sample period.
    """
    t_w = np.asarray(times, dtype=float)
    if t_w.ndim != 1 or len(t_w) < 2 or not np.all(np.isfinite(t_w)):
        raise ConfigError(f"reference.times must be at least two finite times (s), got {times!r}")
    if not np.all(np.diff(t_w) > 0):
        raise ConfigError(f"reference.times must be strictly increasing, got {times!r}")
    try:
        wp = np.asarray(waypoints, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(
            f"reference.waypoints must be a list of [x, y, psi] (m, m, rad), got {waypoints!r}"
        ) from None
    if wp.shape != (len(t_w), 3) or not np.all(np.isfinite(wp)):
        raise ConfigError(
            f"reference.waypoints must be {len(t_w)} finite [x, y, psi] (m, m, rad), one per "
            f"entry of reference.times, got {waypoints!r}"
        )
    if interpolation not in ("pchip", "linear"):
        raise ConfigError(
            f"reference.interpolation (={interpolation!r}) must be 'pchip' or 'linear'"
        )
    if not (math.isfinite(sample_period) and 0 < sample_period <= float(np.min(np.diff(t_w)))):
        raise ConfigError(
            f"reference.sample_period (={sample_period!r}) must be > 0 s and at most the "
            f"shortest waypoint interval {float(np.min(np.diff(t_w))):.6g} s"
        )
    cols = list(range(mechanism.n)) if joints is None else list(joints)
    q_guess: FloatArray | None = None
    for i, pose in enumerate(wp):
        try:
            q = mechanism.inverse_tip(pose, q_guess)
        except ModelError as err:
            raise ConfigError(
                f"reference.waypoints[{i}] (={_fmt(pose)} m, m, rad) is out of reach: {err}"
            ) from err
        try:
            mechanism.check_workspace(q)
        except ModelError as err:
            raise ConfigError(
                f"reference.waypoints[{i}] (={_fmt(pose)} m, m, rad) lies outside the "
                f"workspace: {err}"
            ) from err
        q_guess = q
    path = _path_function(t_w, wp, interpolation)
    n = max(1, math.ceil((t_w[-1] - t_w[0]) / sample_period - 1e-9))
    t_s = np.append(t_w[0] + sample_period * np.arange(n), t_w[-1])
    poses = np.asarray(path(t_s), dtype=float)
    qs = np.empty((len(t_s), mechanism.n))
    q_guess = None
    for k, (t, pose) in enumerate(zip(t_s, poses, strict=True)):
        try:
            qs[k] = mechanism.inverse_tip(pose, q_guess)
            mechanism.check_workspace(qs[k])
        except ModelError as err:
            i = int(np.clip(np.searchsorted(t_w, t, side="right") - 1, 0, len(t_w) - 2))
            raise ConfigError(
                f"reference.waypoints: the path from waypoints[{i}] to waypoints[{i + 1}] leaves "
                f"the workspace at t = {t:.6g} s, tip pose {_fmt(pose)} (m, m, rad): {err}"
            ) from err
        q_guess = qs[k]
    return TipPathReference(
        times=t_s,
        values=qs[:, cols],
        waypoint_times=t_w,
        path=path,
    )


def _vector(value: Any, k: int, key: str) -> FloatArray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.shape == (1,):
        arr = np.full(k, arr[0])
    if arr.shape != (k,) or not np.all(np.isfinite(arr)):
        raise ConfigError(
            f"reference.{key} must be one finite number or {k} of them, got {value!r}"
        )
    return arr


def make_reference(
    spec: dict[str, Any] | None,
    k: int,
    *,
    mechanism: object | None = None,
    joints: Sequence[int] | None = None,
) -> Reference:
    """Build a reference from a scenario table.

    ``{"kind": "step", "value": v, "initial": 0, "t0": 0}`` (rad, s),
    ``{"kind": "table", "times": [...], "values": [[...], ...]}``, or
    ``{"kind": "tip_path", "times": [...], "waypoints": [[x, y, psi], ...], "interpolation":
    "pchip", "sample_period": 1e-3}`` (s, m, m, rad; see :func:`tip_path`), which needs
    ``mechanism`` (a :class:`TipKinematics`); ``joints`` are the ``k`` controlled coordinates.
    """
    spec = dict(spec or {"kind": "step", "value": 0.0})
    kind = spec.pop("kind", "step")
    builders: dict[str, Callable[[], Reference]] = {
        "step": lambda: StepReference(
            value=_vector(spec.pop("value", 0.0), k, "value"),
            initial=_vector(spec.pop("initial", 0.0), k, "initial"),
            t0=float(spec.pop("t0", 0.0)),
        ),
        "table": lambda: TableReference(
            times=np.asarray(spec.pop("times"), dtype=float),
            values=np.asarray(spec.pop("values"), dtype=float).reshape(-1, k),
        ),
        "tip_path": lambda: _tip_path_from_spec(spec, k, mechanism, joints),
    }
    if kind not in builders:
        raise ConfigError(f"reference.kind (={kind!r}) must be one of {', '.join(builders)}")
    try:
        ref = builders[kind]()
    except KeyError as err:
        raise ConfigError(f"reference: missing key {err.args[0]!r} for kind {kind!r}") from None
    if spec:
        raise ConfigError(f"reference: unknown key(s) {', '.join(sorted(spec))} for kind {kind!r}")
    if isinstance(ref, StepReference) and not math.isfinite(ref.t0):
        raise ConfigError("reference.t0 must be finite")
    return ref


def _tip_path_from_spec(
    spec: dict[str, Any], k: int, mechanism: object | None, joints: Sequence[int] | None
) -> TipPathReference:
    if not isinstance(mechanism, TipKinematics):
        raise ConfigError(
            "reference.kind = 'tip_path' needs a mechanism with a tool tip (tip_pose, "
            f"inverse_tip, check_workspace), got {type(mechanism).__name__}"
        )
    cols = list(range(mechanism.n)) if joints is None else list(joints)
    if len(cols) != k:
        raise ConfigError(f"reference: a tip path gives {len(cols)} joint angles, {k} needed")
    sample_period = spec.pop("sample_period", 1e-3)
    interpolation = spec.pop("interpolation", "pchip")
    if isinstance(sample_period, bool) or not isinstance(sample_period, (int, float)):
        raise ConfigError(f"reference.sample_period must be a number (s), got {sample_period!r}")
    return tip_path(
        mechanism,
        spec.pop("times"),
        spec.pop("waypoints"),
        interpolation=interpolation,
        sample_period=float(sample_period),
        joints=cols,
    )
