"""Paper 000's planar 3-DOF controllable excavating mechanism, as a laboratory prototype.

The linkage, its closed-loop kinematics and its singularities are in
:mod:`plant_emulator.mechanisms.excavator_kinematics`; the design numbers and their reasons in
``docs/excavator.md``. Generalised coordinates are the three driven angles
``q = (θ1, θ4, θ5)`` (absolute, counter-clockwise from +x, rad): link 1 and link 4 of the five-bar,
and link 6, the bucket crank. All three drives sit on the frame.

Dynamics (paper 000, eq. 1-5; derived here from the bodies, the appendix's T1..T8 have typos). With
the eight moving bodies (links 1..7 and the bucket 8; links 2 and 5 are welded and turn together),
each with mass ``m_i``, inertia ``I_i`` about its centre of mass ``p_i(q)`` and absolute angle
``ϑ_i(q)``, the Jacobians ``J_i = ∂p_i/∂q`` (2×3) and ``j_i = ∂ϑ_i/∂q`` (1×3) follow from the
velocity coefficients, and Lagrange's equations give

    M(q)      = Σ m_i J_iᵀ J_i + I_i j_iᵀ j_i
    bias(q,q̇) = Σ m_i J_iᵀ (J̇_i q̇) + I_i j_iᵀ (j̇_i q̇)  +  g Σ m_i J_iᵀ ŷ
    V(q)      = g Σ m_i y_i                     (zero at the height of the pivot O1)

since ``∂T/∂q`` cancels the ``J̇ᵀ`` part of ``d/dt ∂T/∂q̇`` for scleronomic constraints. The
convective accelerations ``J̇_i q̇`` and ``j̇_i q̇`` come from the analytic derivatives of the
velocity coefficients along the motion (:meth:`ExcavatorLinkage.motion`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.core.errors import ModelError, SingularityError
from plant_emulator.mechanisms.base import FloatArray, Mechanism
from plant_emulator.mechanisms.excavator_kinematics import (
    SINGULARITY_NAMES,
    ExcavatorLinkage,
    LinkageMotion,
)
from plant_emulator.params import check_finite, check_positive, check_vector

__all__ = [
    "BODY_NAMES",
    "MOTOR_J",
    "MOTOR_K_T",
    "SIZING_PEAK_CURRENT",
    "SIZING_RATED_CURRENT",
    "Excavator",
    "ExcavatorDesign",
]

_OWNER = "Excavator"

#: The moving bodies in the order of :meth:`Excavator.bodies`.
BODY_NAMES = (
    "link1", "link2", "link3", "link4", "link5", "link6", "link7", "bucket",
)  # fmt: skip

#: Paper 000's servo motor (Sec. 2.1): torque constant (N·m/A) and rotor inertia (kg·m²).
MOTOR_K_T = 1.17
MOTOR_J = 19e-4
#: Currents the gear ratios are sized against (A): a servo amplifier of this motor class gives
#: ~8 A continuously and ~15 A peak (the paper gives no figure).
SIZING_RATED_CURRENT = 8.0
SIZING_PEAK_CURRENT = 15.0

_DEG = math.pi / 180.0


def _deg3(a: float, b: float, c: float) -> tuple[float, float, float]:
    return (a * _DEG, b * _DEG, c * _DEG)


@dataclass(frozen=True)
class ExcavatorDesign:
    """Every design number of the excavator prototype (SI units, rad). See docs/excavator.md.

    Geometry (points and angles as in :mod:`~plant_emulator.mechanisms.excavator_kinematics`):
    frame pivots ``o1``, ``o4``, ``o6``; link lengths ``l1`` … ``l7``; the boom bend ``phi``; the
    bucket lug ``l8`` at ``beta`` from the bucket axis; the pivot-to-tip length ``tip``; the
    assembly branches ``branch_five_bar`` (sign of ``sin(θ3 − θ2)``) and ``branch_bucket`` (sign of
    ``sin(θ6 − θ7 − β)``).

    Inertia: ``m`` masses of links 1..7 and the bucket (kg); ``s`` distances of the rods' centres of
    mass from their proximal joint (``O1``, ``B``, ``P``, ``O4``, ``C``, ``O6``, ``E``; ``None``:
    mid-length); ``I`` moments of inertia about the centres of mass (kg·m²; ``None``: slender rods
    ``m l²/12`` as paper 000 assumes, and ``bucket_inertia`` for the bucket); the bucket's centre
    of mass at ``bucket_com`` from its pivot, ``bucket_com_angle`` from its axis; ``g`` (m/s²).

    Operation: ``margin`` the stated singularity margin of the model (rad); ``workspace_margin``
    the one the workspace keeps from all five singularities; ``home`` (rad); ``tip_box`` the
    digging box ``((x_lo, x_hi), (y_lo, y_hi), (angle_lo, angle_hi))`` (m, m, rad); ``gear_ratios``
    (motor turns per joint turn) of the drives of ``θ1``, ``θ4``, ``θ5``.

    Raises
    ------
    ModelError
        Naming the parameter, if a value is not finite, a mass, inertia or ratio not positive, a
        vector of the wrong length or a range empty. The geometry is checked by :meth:`linkage`,
        ``home`` by :class:`Excavator`.
    """

    o1: tuple[float, float] = (0.0, 0.0)
    o4: tuple[float, float] = (0.0, 0.33)
    o6: tuple[float, float] = (0.0, 0.11)
    l1: float = 0.34
    l2: float = 0.89
    l3: float = 0.44
    l4: float = 0.32
    l5: float = 0.92
    phi: float = 130.0 * _DEG
    l6: float = 0.35
    l7: float = 0.86
    l8: float = 0.11
    beta: float = 122.0 * _DEG
    tip: float = 0.20
    branch_five_bar: int = -1
    branch_bucket: int = -1
    m: tuple[float, ...] = (0.6, 1.4, 0.4, 0.6, 1.4, 0.6, 0.6, 1.5)
    s: tuple[float, ...] | None = None
    I: tuple[float, ...] | None = None
    bucket_com: float = 0.09
    bucket_com_angle: float = 25.0 * _DEG
    bucket_inertia: float = 0.0078
    g: float = 9.81
    margin: float = 5.0 * _DEG
    workspace_margin: float = 15.0 * _DEG
    home: tuple[float, float, float] = _deg3(-90.0, 150.0, 62.0)
    tip_box: tuple[tuple[float, float], ...] = (
        (0.60, 0.90),
        (-0.50, -0.25),
        (-120.0 * _DEG, -60.0 * _DEG),
    )
    gear_ratios: tuple[float, float, float] = (16.0, 12.0, 12.0)

    def __post_init__(self) -> None:
        o = _OWNER
        check_finite("bucket_com_angle", self.bucket_com_angle, owner=o)
        check_positive("bucket_com", self.bucket_com, owner=o, allow_zero=True)
        check_positive("bucket_inertia", self.bucket_inertia, owner=o)
        check_positive("g", self.g, owner=o, allow_zero=True)
        check_vector("m", self.m, 8, owner=o)
        if self.s is not None:
            check_vector("s", self.s, 7, owner=o, allow_zero=True)
        if self.I is not None:
            check_vector("I", self.I, 8, owner=o)
        check_vector("gear_ratios", self.gear_ratios, 3, owner=o)
        wm = check_positive("workspace_margin", self.workspace_margin, owner=o)
        if wm > math.pi / 4:
            raise ModelError(f"{o}: parameter workspace_margin (={wm!r}) must be in (0, pi/4] rad")
        box = self.tip_box
        if len(box) != 3 or any(len(r) != 2 for r in box):
            raise ModelError(f"{o}: parameter tip_box must be three (lo, hi) pairs, got {box!r}")
        for i, (lo, hi) in enumerate(box):
            lo = check_finite(f"tip_box[{i}][0]", lo, owner=o)
            hi = check_finite(f"tip_box[{i}][1]", hi, owner=o)
            if not lo < hi:
                raise ModelError(f"{o}: parameter tip_box[{i}] (={box[i]!r}) must have lo < hi")
        if len(self.home) != 3:
            raise ModelError(f"{o}: parameter home must have 3 values, got {self.home!r}")
        for i, v in enumerate(self.home):
            check_finite(f"home[{i}]", v, owner=o)

    def linkage(self) -> ExcavatorLinkage:
        """The validated linkage of this design (raises :class:`ModelError` naming a parameter)."""
        return ExcavatorLinkage(
            o1=self.o1, o4=self.o4, o6=self.o6,
            l1=self.l1, l2=self.l2, l3=self.l3, l4=self.l4, l5=self.l5, phi=self.phi,
            l6=self.l6, l7=self.l7, l8=self.l8, beta=self.beta, tip=self.tip,
            branch_five_bar=self.branch_five_bar, branch_bucket=self.branch_bucket,
            margin=self.margin, owner=_OWNER,
        )  # fmt: skip


class Excavator(Mechanism):
    """The excavator of paper 000: a five-bar with a bent boom and a frame-driven bucket linkage.

    Parameters
    ----------
    design : ExcavatorDesign, optional
        All design numbers; default the laboratory prototype of docs/excavator.md.
    **overrides
        Any field of :class:`ExcavatorDesign` (e.g. ``l2=0.9``, ``m=(...)``, ``g=0``) replacing
        the one of ``design``.

    Attributes
    ----------
    n : int
        3.
    actuated : tuple of int
        ``(0, 1, 2)``: all three coordinates are driven.
    joint_names : tuple of str
        ``("theta1", "theta4", "theta5")``: the paper's names of the driven angles of link 1,
        link 4 (the five-bar cranks) and link 6 (the bucket crank).
    design : ExcavatorDesign
    linkage : ExcavatorLinkage
    gear_ratios : tuple of float
        Recommended drive gear ratios (motor turns per joint turn) for ``θ1, θ4, θ5``.

    Raises
    ------
    ModelError
        If an override names no design field, or a design number is invalid (the message names
        it); also if ``home`` cannot be assembled or lies outside the workspace.
    """

    n = 3
    actuated = (0, 1, 2)
    joint_names = ("theta1", "theta4", "theta5")

    def __init__(self, design: ExcavatorDesign | None = None, **overrides: Any) -> None:
        design = design if design is not None else ExcavatorDesign()
        names = {f.name for f in dataclasses.fields(ExcavatorDesign) if f.init}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ModelError(
                f"{_OWNER}: unknown design parameter(s) {', '.join(unknown)}; "
                f"allowed: {', '.join(sorted(names))}"
            )
        if overrides:
            design = dataclasses.replace(design, **overrides)
        self.design = design
        self.linkage = design.linkage()
        lk = self.linkage
        self.g = float(design.g)
        n1, n4, n5 = (float(v) for v in design.gear_ratios)
        self.gear_ratios: tuple[float, float, float] = (n1, n4, n5)
        rod_len = np.array([lk.l1, lk.l2, lk.l3, lk.l4, lk.l5, lk.l6, lk.l7])
        m = np.asarray(design.m, dtype=float)
        s = rod_len / 2.0 if design.s is None else np.asarray(design.s, dtype=float)
        for i, (si, li) in enumerate(zip(s, rod_len, strict=True)):
            if si > li:
                raise ModelError(
                    f"{_OWNER}: parameter s[{i}] (={si!r}) must lie on link {i + 1} "
                    f"(0 <= s <= {li!r} m)"
                )
        if design.I is None:
            inertia = np.append(m[:7] * rod_len**2 / 12.0, design.bucket_inertia)
        else:
            inertia = np.asarray(design.I, dtype=float)
        self._m = m
        self._I = inertia
        # Centres of mass as sums of lengths along eight directions (see module docstring):
        # directions θ1, θ2, θ3, θ4, θ2-φ, θ5, θ6, θ7+γ8 (index into the angles, offset).
        self._dir_idx = np.array([0, 1, 2, 3, 1, 4, 5, 6])
        self._dir_off = np.array([0, 0, 0, 0, -lk.phi, 0, 0, design.bucket_com_angle], float)
        Lc = np.zeros((8, 8))
        Lc[0, 0] = s[0]
        Lc[1, 0], Lc[1, 1] = lk.l1, s[1]
        Lc[2, 3], Lc[2, 2] = lk.l4, s[2]
        Lc[3, 3] = s[3]
        Lc[4, 0], Lc[4, 1], Lc[4, 4] = lk.l1, lk.l2, s[4]
        Lc[5, 5] = s[5]
        Lc[6, 5], Lc[6, 6] = lk.l6, s[6]
        Lc[7, 0], Lc[7, 1], Lc[7, 4], Lc[7, 7] = lk.l1, lk.l2, lk.l5, design.bucket_com
        self._Lc = Lc
        self._origins = np.array([lk.o1, lk.o1, lk.o4, lk.o4, lk.o1, lk.o6, lk.o6, lk.o1])
        # body angles: θ1, θ2, θ3, θ4, θ2-φ, θ5, θ6, θ7
        self._body_idx = np.array([0, 1, 2, 3, 1, 4, 5, 6])
        self._body_off = np.array([0, 0, 0, 0, -lk.phi, 0, 0, 0], float)
        self._home = np.asarray(design.home, dtype=float)
        try:
            th_home = lk.angles(self._home)
        except SingularityError as err:
            raise ModelError(
                f"{_OWNER}: parameter home is not a valid configuration: {err}"
            ) from err
        #: working mode: signs of the five singularity sines at home
        self.modes = np.sign(lk.singularity_sines(th_home))
        self._sin_ws = math.sin(design.workspace_margin)
        if not self.in_workspace(self._home):
            raise ModelError(
                f"{_OWNER}: parameter home (={_fmt(self._home)} rad) lies within the workspace "
                f"margin of a singularity: transmission angles "
                f"{_fmt(np.degrees(self.transmission_angles(self._home)))} deg"
            )
        self.tip_box: FloatArray = np.array(design.tip_box, dtype=float)
        for pose in _box_grid(self.tip_box, 5):
            try:
                self.check_workspace(self.inverse_tip(pose))
            except SingularityError as err:
                raise ModelError(
                    f"{_OWNER}: parameter tip_box is not inside the workspace (checked on a 5x5x5 "
                    f"grid) at the tip pose {_fmt(pose)} (m, m, rad): {err}"
                ) from err

    # -- contract ---------------------------------------------------------------------------
    @property
    def home(self) -> FloatArray:
        """The home configuration ``(θ1, θ4, θ5)`` (rad): tip near the centre of the digging
        box, bucket pointing down."""
        return self._home.copy()

    def _kinematics(self, mo: LinkageMotion) -> tuple[FloatArray, ...]:
        """CoM Jacobians ``Jx, Jy`` (8×3), convective accelerations ``ax, ay`` (8,), angular
        Jacobians ``jw`` (8×3) and convective angular accelerations ``aw`` (8,)."""
        ang = mo.angles[self._dir_idx] + self._dir_off
        c, s = np.cos(ang), np.sin(ang)
        Jd = mo.jacobian[self._dir_idx]
        wd = mo.rates[self._dir_idx]
        ad = mo.convective[self._dir_idx]
        Jx = self._Lc @ (-s[:, None] * Jd)
        Jy = self._Lc @ (c[:, None] * Jd)
        ax = self._Lc @ (-s * ad - c * wd * wd)
        ay = self._Lc @ (c * ad - s * wd * wd)
        jw = mo.jacobian[self._body_idx]
        aw = mo.convective[self._body_idx]
        return Jx, Jy, ax, ay, jw, aw

    def dynamics(self, q: FloatArray, qd: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(M(q), bias(q, q̇))`` from one loop solution: shapes (3, 3) kg·m² and (3,) N·m.

        Raises
        ------
        SingularityError
            If ``q`` cannot be assembled or lies within ``margin`` of a singularity.
        """
        mo = self.linkage.motion(q, qd)
        Jx, Jy, ax, ay, jw, aw = self._kinematics(mo)
        m, I = self._m, self._I
        M = (Jx.T * m) @ Jx + (Jy.T * m) @ Jy + (jw.T * I) @ jw
        bias = Jx.T @ (m * ax) + Jy.T @ (m * (ay + self.g)) + jw.T @ (I * aw)
        return M, bias

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """Inertia matrix ``M(q)`` in the driven angles, shape (3, 3), kg·m².

        Raises
        ------
        SingularityError
            If ``q`` cannot be assembled or lies within ``margin`` of a singularity.
        """
        return self.dynamics(q, np.zeros(3))[0]

    def bias(self, q: FloatArray, qd: FloatArray) -> FloatArray:
        """Coriolis, centrifugal and gravity terms, shape (3,), N·m (analytic).

        Raises
        ------
        SingularityError
            If ``q`` cannot be assembled or lies within ``margin`` of a singularity.
        """
        return self.dynamics(q, qd)[1]

    def forward_dynamics(self, q: FloatArray, qd: FloatArray, tau: FloatArray) -> FloatArray:
        """``q̈ = M⁻¹ (τ − bias)``, shape (3,), rad/s² (one loop solution for both)."""
        M, b = self.dynamics(q, qd)
        return np.asarray(np.linalg.solve(M, np.asarray(tau, dtype=float) - b), dtype=np.float64)

    def gravity(self, q: FloatArray) -> FloatArray:
        """Gravity torques ``∂V/∂q`` at the three drives, shape (3,), N·m."""
        return self.dynamics(q, np.zeros(3))[1]

    def potential_energy(self, q: FloatArray) -> float:
        """Gravitational potential energy ``g Σ m_i y_i`` (J), zero at the height of ``O1``."""
        y = self.bodies(q)[:, 1]
        return float(self.g * (self._m @ (y - self.linkage.o1[1])))

    def bodies(self, q: FloatArray) -> FloatArray:
        """Centre of mass ``(x, y)`` (m) and absolute angle (rad) of links 1..7 and the bucket.

        Shape (8, 3), rows :data:`BODY_NAMES`. Link 5's angle is ``θ2 − φ``, the bucket's is
        ``θ7`` (its axis from the pivot D to the tip T).
        """
        th = self.linkage.angles(q)
        ang = th[self._dir_idx] + self._dir_off
        com = self._origins + self._Lc @ np.column_stack([np.cos(ang), np.sin(ang)])
        return np.column_stack([com, th[self._body_idx] + self._body_off])

    @property
    def body_inertia(self) -> FloatArray:
        """Mass (kg) and moment of inertia about the centre of mass (kg·m²) of each body, (8, 2)."""
        return np.column_stack([self._m, self._I])

    def polylines(self, q: FloatArray) -> list[FloatArray]:
        """The frame, the links and the bucket outline, each an ``(m, 2)`` array (m).

        Order: frame column (through the pivots O1, O4, O6); link 1; boom (links 2 and 5,
        ``B → C → D``); link 4; link 3; link 6; link 7; bucket (closed outline through ``D``,
        ``F`` and the tip ``T``).
        """
        lk = self.linkage
        th = lk.angles(q)
        o1, b, c, o4, p, d, o6, e, f, _ = lk.points(th)
        # the frame: a column through the three pivots (sorted by height), 5 cm beyond the ends
        piv = sorted((o1, o4, o6), key=lambda v: float(v[1]))
        frame = np.array([piv[0] - [0.0, 0.05], *piv, piv[-1] + [0.0, 0.05]])
        # bucket outline in its own frame (x from the pivot D to the tip T, y towards the lug
        # side): D, the lug F, the back of the shell as a quadratic Bézier curve from F to T
        a7 = th[6]
        rot = np.array([[math.cos(a7), -math.sin(a7)], [math.sin(a7), math.cos(a7)]])
        lug = lk.l8 * np.array([math.cos(lk.beta), math.sin(lk.beta)])
        tip = np.array([lk.tip, 0.0])
        ctrl = np.array([1.05 * lk.tip, 0.95 * lk.tip])
        u = np.linspace(0.0, 1.0, 9)[:, None]
        back = (1 - u) ** 2 * lug + 2 * u * (1 - u) * ctrl + u**2 * tip
        shell = np.vstack([np.zeros((1, 2)), back, np.zeros((1, 2))])
        bucket = d + shell @ rot.T
        return [
            frame,
            np.array([o1, b]),
            np.array([b, c, d]),
            np.array([o4, p]),
            np.array([p, c]),
            np.array([o6, e]),
            np.array([e, f]),
            bucket,
        ]

    # -- kinematics for users ---------------------------------------------------------------
    def link_angles(self, q: FloatArray) -> FloatArray:
        """The seven absolute link angles ``θ1 … θ7`` (rad), see :data:`ANGLE_NAMES`."""
        return self.linkage.angles(q)

    def joints(self, q: FloatArray) -> FloatArray:
        """The joint positions ``O1, B, C, O4, P, D, O6, E, F, T``: shape (10, 2), m."""
        return self.linkage.points(self.linkage.angles(q))

    def loop_residuals(self, q: FloatArray) -> FloatArray:
        """Closure errors of both loops at ``q`` (m), shape (4,): see
        :meth:`ExcavatorLinkage.loop_residuals`."""
        return self.linkage.loop_residuals(self.linkage.angles(q))

    def velocity_coefficients(self, q: FloatArray) -> dict[str, float]:
        """The paper's velocity coefficients at ``q`` (rad/rad).

        ``A, B = ∂θ2/∂(θ1, θ4)``; ``D, C = ∂θ3/∂(θ1, θ4)``; ``E, G, H = ∂θ6/∂(θ1, θ4, θ5)``;
        ``I, M, N = ∂θ7/∂(θ1, θ4, θ5)``.
        """
        J = self.linkage.motion(q, np.zeros(3)).jacobian
        return {
            "A": J[1, 0], "B": J[1, 1], "D": J[2, 0], "C": J[2, 1],
            "E": J[5, 0], "G": J[5, 1], "H": J[5, 2],
            "I": J[6, 0], "M": J[6, 1], "N": J[6, 2],
        }  # fmt: skip

    def tip_pose(self, q: FloatArray) -> FloatArray:
        """Forward kinematics of the bucket tip: ``(x, y, ψ)`` (m, m, rad), shape (3,).

        ``ψ = θ7`` is the absolute angle of the bucket's axis from its pivot ``D`` to the tip
        ``T`` (``−π/2``: tip straight below the pivot).

        Raises
        ------
        SingularityError
            If ``q`` cannot be assembled or lies within ``margin`` of a singularity.
        """
        return self.linkage.tip_pose(self.linkage.angles(q))

    def tip_jacobian(self, q: FloatArray) -> FloatArray:
        """``∂(x, y, ψ)/∂q`` of the bucket tip, shape (3, 3) (m/rad and rad/rad).

        From ``T = O1 + l1 e(θ1) + l2 e(θ2) + l5 e(θ2 − φ) + tip·e(θ7)`` and the velocity
        coefficients.
        """
        lk = self.linkage
        mo = lk.motion(q, np.zeros(3))
        th, J = mo.angles, mo.jacobian
        jp = (
            np.outer(lk.l1 * _perp(th[0]), J[0])
            + np.outer(lk.l2 * _perp(th[1]) + lk.l5 * _perp(th[1] - lk.phi), J[1])
            + np.outer(lk.tip * _perp(th[6]), J[6])
        )
        return np.vstack([jp, J[6]])

    def inverse_tip(self, pose: FloatArray, q_guess: FloatArray | None = None) -> FloatArray:
        """Driven angles that put the bucket tip at ``pose`` (closed form, no iteration).

        Parameters
        ----------
        pose : ndarray, shape (3,)
            Tip ``(x, y)`` (m) and bucket angle ``ψ`` (rad), as :meth:`tip_pose` returns.
        q_guess : ndarray, shape (3,), optional
            A configuration in the wanted working mode (default :attr:`home`): the solution keeps
            its working mode (the signs of the inverse singularity sines) and is unwrapped to the
            2π-turn nearest to it.

        Returns
        -------
        ndarray, shape (3,)
            ``(θ1, θ4, θ5)`` (rad).

        Raises
        ------
        SingularityError
            If the pose is out of reach, needs the other assembly branch, or lies within
            ``margin`` of a singularity (the message names the pose and the singularity).
        """
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (3,):
            raise ModelError(f"{_OWNER}.inverse_tip: pose must have shape (3,), got {pose.shape}")
        if q_guess is None:
            ref, modes = self._home, self.modes
        else:
            ref = np.asarray(q_guess, dtype=float)
            modes = np.sign(self.linkage.singularity_sines(self.linkage.angles(ref)))
        q = self.linkage.inverse(pose, modes)
        return ref + np.angle(np.exp(1j * (q - ref)))

    # -- workspace --------------------------------------------------------------------------
    def transmission_angles(self, q: FloatArray) -> FloatArray:
        """Angle from each of the five singularities (rad), shape (5,), :data:`SINGULARITY_NAMES`.

        ``asin`` of each singularity sine taken in the home working mode: in ``(0, π/2]`` in the
        home mode, negative in the other one.

        Raises
        ------
        SingularityError
            If ``q`` cannot be assembled or lies within ``margin`` of an assembly singularity.
        """
        s = self.linkage.singularity_sines(self.linkage.angles(q)) * self.modes
        return np.arcsin(np.clip(s, -1.0, 1.0))

    def in_workspace(self, q: FloatArray) -> bool:
        """Whether ``q`` is in the workspace: assemblable, in the home working mode, and at least
        ``workspace_margin`` from all five singularities (see :meth:`check_workspace`)."""
        try:
            self.check_workspace(q)
        except SingularityError:
            return False
        return True

    def check_workspace(self, q: FloatArray) -> None:
        """Raise :class:`SingularityError` naming the singularity if ``q`` is not in the workspace.

        The workspace is the set of configurations, in the home working mode, whose five
        transmission angles (:meth:`transmission_angles`) are all ``>= workspace_margin``.
        """
        s = self.linkage.singularity_sines(self.linkage.angles(q)) * self.modes
        bad = [i for i in range(5) if not s[i] >= self._sin_ws]
        if bad:
            i = bad[0]
            raise SingularityError(
                f"excavator configuration q={_fmt(np.asarray(q, dtype=float))} rad is outside the "
                f"workspace: {SINGULARITY_NAMES[i]} transmission angle "
                f"{math.degrees(math.asin(max(-1.0, min(1.0, s[i])))):.3g} deg < workspace_margin "
                f"{math.degrees(self.design.workspace_margin):.3g} deg"
            )

    def tip_in_box(self, pose: FloatArray) -> bool:
        """Whether a tip pose ``(x, y, ψ)`` lies inside :attr:`tip_box` (bounds included)."""
        p = np.asarray(pose, dtype=float)
        return bool(np.all(p >= self.tip_box[:, 0]) and np.all(p <= self.tip_box[:, 1]))

    # -- drives -----------------------------------------------------------------------------
    def peak_gravity_torque(self, samples: int = 7) -> FloatArray:
        """Largest ``|∂V/∂q|`` per drive over a ``samples³`` grid of the tip box (N·m), (3,)."""
        peak = np.zeros(3)
        for pose in _box_grid(self.tip_box, samples):
            peak = np.maximum(peak, np.abs(self.gravity(self.inverse_tip(pose))))
        return peak


def _box_grid(box: FloatArray, n: int) -> list[FloatArray]:
    """The ``n³`` poses of a regular grid over a ``(3, 2)`` box, corners included."""
    axes = [np.linspace(lo, hi, n) for lo, hi in box]
    return [np.array([x, y, a]) for x in axes[0] for y in axes[1] for a in axes[2]]


def _perp(a: float) -> FloatArray:
    """``d e(a)/da = (−sin a, cos a)``."""
    return np.array([-math.sin(a), math.cos(a)])


def _fmt(v: FloatArray | Sequence[float]) -> str:
    return "[" + ", ".join(f"{float(x):.6g}" for x in v) + "]"
