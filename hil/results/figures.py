"""The figures of a run: metrics and estimator records from its :class:`~hil.results.rundir.Trace`.

Metrics records by ``[metrics] kind``: ``"step"`` (one per controlled joint), ``"balance"``, and
``"tracking"`` (:func:`tip_tracking`: the tool tip of a mechanism such as the excavator against the
tip path its controller follows). They are measured against what the law followed, as the run
recorded it (:class:`~hil.results.references.LawReference`), on the plant model the run hands
down: nothing is rebuilt from the configuration. Figures are computed from what the controller
measured (quantised positions, estimated velocities), for offline and bus runs alike, so the two
compare like for like; the true states beside them score the estimator.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from controllers.base import wrap_angle
from controllers.estimator import NIS_BOUNDS_95
from hil.core.config import Variant
from hil.core.errors import ConfigError
from hil.results.metrics import balance_figures, step_figures
from hil.results.references import LawReference
from hil.results.rundir import Trace
from plant_emulator.mechanisms.base import FloatArray
from plant_emulator.plant import CoupledPlant

__all__ = ["figures", "rms", "scalings", "tip_tracking"]


def scalings(plant: CoupledPlant, passive_cpr: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Rad per increment per coordinate; per drive N·m per per mille and N·rated torque."""
    mech = plant.mechanism
    res = np.full(mech.n, 2.0 * np.pi / passive_cpr)
    nm_per_pm = np.empty(len(plant.drives))
    for k, (j, d) in enumerate(zip(mech.actuated, plant.drives, strict=True)):
        res[j] = d.joint_rad_per_count
        rated = d.rated_torque
        nm_per_pm[k] = d.gear_ratio * rated / 1000.0
    return res, nm_per_pm, nm_per_pm * 1000.0


def tip_tracking(mechanism: Any, want: FloatArray, q: FloatArray) -> dict[str, float]:
    """Tip tracking figures of joint positions ``q`` (rad, shape (m, n)) against the target tip
    poses ``want`` (shape (m, 3): the path's ``(x_r, y_r, ψ_r)`` at the same samples).

    The tip pose of each sample, ``mechanism.tip_pose(q)`` = ``(x, y, ψ)`` (m, m, rad), is
    compared with the target: the position error is the distance ``‖(x, y) − (x_r, y_r)‖`` (m),
    the angle error ``wrap(ψ − ψ_r)`` (rad); RMS and largest magnitude over all samples.
    """
    got = np.array([mechanism.tip_pose(qk) for qk in q])
    dist = np.hypot(got[:, 0] - want[:, 0], got[:, 1] - want[:, 1])
    ang = np.abs(wrap_angle(got[:, 2] - want[:, 2]))
    return {
        "rms_error_m": float(np.sqrt(np.mean(dist**2))),
        "max_error_m": float(np.max(dist)),
        "rms_angle_error_rad": float(np.sqrt(np.mean(ang**2))),
        "max_angle_error_rad": float(np.max(ang)),
    }


def figures(
    v: Variant, tr: Trace, plant: CoupledPlant, law: LawReference | None
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The ``metrics`` and ``estimator`` records of one variant's trace.

    ``plant`` is the variant's plant model (its mechanism, drives and encoders), ``law`` what
    the law followed during the run (:class:`~hil.results.references.LawReference`, recorded
    with it). Without it (None, or a record shorter than the trace) there is nothing to measure
    against: only the estimator records are returned, and the caller says why.
    """
    mech = plant.mechanism
    metrics: list[dict[str, Any]] = []
    base = {"variant": v.name, **v.labels}
    law = law.for_cycles(len(tr.t)) if law is not None else None
    if law is None:
        # nothing to measure against: a run without a record of what its law followed gets its
        # estimator figures only (the caller says why)
        return [], _estimator_figures(v, tr, plant)
    name = law.name
    if v.metrics.kind == "step":
        joints = law.controlled(mech.actuated)
        names = v.metrics.joints or tuple(mech.joint_names[j] for j in joints)
        final = law.final
        r = final if final is not None else np.zeros(len(joints))
        # the first measured row (a bus run's first cycles may have had no sample: NaN)
        rows = np.nonzero(np.all(np.isfinite(tr.q_meas), axis=1))[0]
        q_first = tr.q_meas[rows[0] if len(rows) else 0]
        r0 = law.initial if law.initial is not None else q_first[joints]
        for joint in names:
            j = mech.joint_names.index(joint)
            k = list(joints).index(j)
            sfig = step_figures(
                tr.t,
                tr.q_meas[:, j],
                float(q_first[j] if final is None else r0[k]),
                float(r[k]),
                v.metrics.settle_band,
            )
            metrics.append(
                {
                    "kind": "step",
                    "controller": v.labels.get("controller", name),
                    **base,
                    "joint": joint,
                    "quantity": "position",
                    "reference": float(r[k]),
                    **sfig.as_dict(),
                }
            )
    elif v.metrics.kind == "balance":
        q_eq = law.q_eq if law.q_eq is not None else mech.home
        err = wrap_angle(tr.q_meas - q_eq)
        fig = balance_figures(
            tr.t, err, tr.v_kf, tr.tau_cmd, v.metrics.angle_tol, v.metrics.speed_tol
        )
        drives = "ideal" if not plant.servo else "servo"
        gain = law.gain_name or "design"
        metrics.append(
            {
                "kind": "balance",
                **base,
                "drives": v.labels.get("drives", drives),
                "gain": v.labels.get("gain", gain),
                **fig.as_dict(),
            }
        )
    elif v.metrics.kind == "tracking":
        if law.tip_pose is None or not hasattr(mech, "tip_pose"):
            raise ConfigError(
                f"variant {v.name!r}: metrics.kind = 'tracking' needs a mechanism with a tool tip "
                "and a controller following a tip path (reference.kind = 'tip_path')"
            )
        metrics.append(
            {
                "kind": "tracking",
                "controller": v.labels.get("controller", name),
                **base,
                "quantity": "tip",
                **tip_tracking(mech, law.tip_pose, tr.q_meas),
            }
        )
    return metrics, _estimator_figures(v, tr, plant)


def _estimator_figures(v: Variant, tr: Trace, plant: CoupledPlant) -> list[dict[str, Any]]:
    """Per joint: the encoder's step (rad), the RMS errors (rad/s) of the Kalman and the
    finite-difference velocities against the true velocity and their ``ratio``, the filter's
    normalised innovation squared (``nis_mean``, ``nis_in_bounds_pct``: the share inside the
    95 % χ² bounds of one degree of freedom, 95 % for a consistent filter) and, for a driven
    joint, ``chatter_nm``: the RMS of its torque command's step from one cycle to the next (N·m).
    """
    res, _, _ = scalings(plant, v.plant.passive_encoder_cpr)
    mech = plant.mechanism
    drive_of = {j: k for k, j in enumerate(mech.actuated)}
    out = []
    for j, name in enumerate(mech.joint_names):
        kf = rms(tr.v_kf[:, j] - tr.qd_true[:, j])
        fd = rms(tr.v_fd[:, j] - tr.qd_true[:, j])
        k = drive_of.get(j)
        out.append(
            {
                "variant": v.name,
                "joint": name,
                "resolution_rad": float(res[j]),
                "kalman_rms_rad_s": kf,
                "finite_difference_rms_rad_s": fd,
                "ratio": kf / fd if kf is not None and fd else None,
                **nis_figures(tr.nis[:, j] if tr.nis.shape[1:] == (plant.n,) else None),
                "chatter_nm": None if k is None else rms(np.diff(tr.tau_cmd[:, k])),
            }
        )
    return out


def nis_figures(nis: FloatArray | None) -> dict[str, float | None]:
    """``nis_mean`` and ``nis_in_bounds_pct`` (inside the 95 % χ² bounds of one degree of
    freedom, :data:`controllers.estimator.NIS_BOUNDS_95`) of one joint's NIS series (NaN
    where the filter had no sample); None where nothing was recorded."""
    x = None if nis is None else nis[np.isfinite(nis)]
    if x is None or not x.size:
        return {"nis_mean": None, "nis_in_bounds_pct": None}
    lo, hi = NIS_BOUNDS_95
    return {
        "nis_mean": float(np.mean(x)),
        "nis_in_bounds_pct": float(100.0 * np.mean((x >= lo) & (x <= hi))),
    }


def rms(err: FloatArray) -> float | None:
    """RMS over the samples where the truth is known (a bus run's truth can be shorter)."""
    e = np.abs(err[np.isfinite(err)])
    if not e.size:
        return None
    # scaled by the largest error, as hypot does: the squares of a diverged run's errors (a
    # gymnast that fell, its filter far off) overflow to inf, which no report may hold
    top = float(np.max(e))
    return top * float(np.sqrt(np.mean((e / top) ** 2))) if top > 0 else 0.0
