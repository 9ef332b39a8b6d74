"""Closed-loop kinematics of paper 000's planar 3-DOF excavating mechanism.

The linkage (paper 000, Fig. 2; numbering of the paper). All angles are absolute, counter-clockwise
from +x, in rad; the world frame has y up.

* Five-bar loop: link 1 (driven, ``θ1``) turns about the frame pivot ``O1`` and carries the joint
  ``B``; link 4 (driven, ``θ4``) turns about ``O4`` and carries ``P``; coupler 2 (``θ2``) runs from
  ``B`` and coupler 3 (``θ3``) from ``P`` to their common joint ``C``.
* The bent boom: link 5 is welded to link 2 at ``C``, bent clockwise by ``φ``: its angle is
  ``θ2 − φ``; its far end ``D`` carries the bucket pivot.
* Bucket loop: link 6 (driven, ``θ5``) turns about ``O6`` and carries ``E``; coupler 7 (``θ6``)
  joins ``E`` to the bucket lug ``F``; bucket 8 (``θ7``) turns about ``D``. The bucket's own x axis
  runs from the pivot ``D`` to the tip ``T``, so ``θ7`` is the bucket angle of the tip pose; the
  lug ``F`` sits at ``l8`` from ``D`` at the angle ``β`` from that axis.

Loop-closure equations (``e(a) = (cos a, sin a)``)::

    O1 + l1 e(θ1) + l2 e(θ2) = O4 + l4 e(θ4) + l3 e(θ3)                        (five-bar, at C)
    D + l8 e(θ7 + β) = O6 + l6 e(θ5) + l7 e(θ6),
        D = O1 + l1 e(θ1) + l2 e(θ2) + l5 e(θ2 − φ)                           (bucket, at F)

Position: each loop is a two-circle intersection (``C`` at ``l2`` from ``B`` and ``l3`` from ``P``;
``F`` at ``l8`` from ``D`` and ``l7`` from ``E``); the assembly branch picks the sign of
``sin(θ3 − θ2)`` and of ``sin(θ6 − θ7 − β)``.

Velocity: with ``e⊥(a) = (−sin a, cos a)`` the time derivative of the five-bar equation is the
2×2 system ``[l2 e⊥(θ2), −l3 e⊥(θ3)] (θ̇2, θ̇3) = l4 e⊥(θ4) θ̇4 − l1 e⊥(θ1) θ̇1`` and that of the
bucket loop ``[l7 e⊥(θ6), −l8 e⊥(θ7 + β)] (θ̇6, θ̇7) = Ḋ − l6 e⊥(θ5) θ̇5``, solved by Cramer's rule.
The results are the paper's velocity coefficients (the partial derivatives of the dependent angles
with respect to the driven ones, ``q = (θ1, θ4, θ5)``)::

    θ̇2 = A θ̇1 + B θ̇4          θ̇3 = D θ̇1 + C θ̇4
    θ̇6 = E θ̇1 + G θ̇4 + H θ̇5   θ̇7 = I θ̇1 + M θ̇4 + N θ̇5

e.g. ``A = −l1 sin(θ3 − θ1) / (l2 sin(θ3 − θ2))``, ``B = l4 sin(θ3 − θ4) / (l2 sin(θ3 − θ2))``.

Acceleration: the second derivative has the same 2×2 matrices; with ``q̈ = 0`` the right-hand
sides are the centripetal terms (``l e(a) ȧ²``), which gives the convective accelerations
``(d/dt of the velocity coefficients) · q̇`` analytically, never by finite differences.

Singularities (each measured by a sine, zero at the singularity):

* ``s23 = sin(θ3 − θ2)``: couplers 2 and 3 aligned (five-bar cannot be assembled beyond it; the
  forward solution and the inertia matrix degenerate there).
* ``s78 = sin(θ6 − θ7 − β)``: coupler 7 aligned with the bucket lug ``DF`` (same for the bucket
  loop).
* ``s1D = sin(θBD − θ1)``: link 1 aligned with the chord ``B → D`` of the bent boom (inverse
  singularity for the bucket pivot ``D``; for the five-bar's own output ``C`` it would be link 1
  aligned with coupler 2).
* ``s43 = sin(θ3 − θ4)``: link 4 aligned with coupler 3 (inverse singularity).
* ``s67 = sin(θ6 − θ5)``: link 6 aligned with coupler 7 (inverse: the bucket drive at a dead
  centre).

The first two are assembly (forward) singularities: the model raises
:class:`~hil.core.errors.SingularityError` within ``margin`` of them. All five bound the workspace.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.core.errors import ModelError, SingularityError
from plant_emulator.mechanisms.base import FloatArray
from plant_emulator.params import check_finite, check_positive

__all__ = [
    "ANGLE_NAMES",
    "POINT_NAMES",
    "SINGULARITY_NAMES",
    "ExcavatorLinkage",
    "LinkageMotion",
]

#: The seven absolute link angles in the order of :meth:`ExcavatorLinkage.angles`.
ANGLE_NAMES = ("theta1", "theta2", "theta3", "theta4", "theta5", "theta6", "theta7")
#: The joints in the order of :meth:`ExcavatorLinkage.points`.
POINT_NAMES = ("O1", "B", "C", "O4", "P", "D", "O6", "E", "F", "T")
#: The singularity sines in the order of :meth:`ExcavatorLinkage.singularity_sines`.
SINGULARITY_NAMES = ("s23", "s78", "s1D", "s43", "s67")
_SINGULARITY_TEXT = {
    "s23": "couplers 2 and 3 aligned (five-bar loop)",
    "s78": "coupler 7 aligned with the bucket lug D-F (bucket loop)",
    "s1D": "link 1 aligned with the boom chord B-D",
    "s43": "link 4 aligned with coupler 3",
    "s67": "link 6 aligned with coupler 7 (bucket drive dead centre)",
}

# indices of the absolute angles
_T1, _T2, _T3, _T4, _T5, _T6, _T7 = range(7)


def _e(a: float) -> FloatArray:
    return np.array([math.cos(a), math.sin(a)])


def _intersect(
    px: float, py: float, r1: float, qx: float, qy: float, r2: float, sign: int
) -> tuple[float, float, float, float]:
    """Two-circle intersection (scalar arithmetic: it runs in the hot loop).

    Returns ``(x, y, sin_x, d)``: the point ``X`` at ``r1`` from ``p`` and ``r2`` from ``q`` with
    ``sign(sin(angle(X − q) − angle(X − p))) = sign`` (the left of ``p → q`` for ``+1``), the
    absolute sine of the angle at ``X`` between ``X − p`` and ``X − q``, and ``|q − p|``.
    ``sin_x`` is −1 (and ``x, y`` NaN) where the circles do not meet or an input is NaN.
    """
    dx, dy = qx - px, qy - py
    d = math.hypot(dx, dy)
    a = (r1 * r1 - r2 * r2 + d * d) / (2.0 * d) if d > 0.0 else math.nan
    h2 = r1 * r1 - a * a
    if not h2 >= 0.0:  # also catches NaN
        return math.nan, math.nan, -1.0, d
    h = math.sqrt(h2)
    ux, uy = dx / d, dy / d
    sh = sign * h
    return px + a * ux - sh * uy, py + a * uy + sh * ux, h * d / (r1 * r2), d


def _fmt(q: FloatArray) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in np.asarray(q, dtype=float)) + "]"


@dataclass(frozen=True)
class LinkageMotion:
    """The linkage's angles, velocity coefficients and convective accelerations at one state.

    Attributes
    ----------
    angles : ndarray, shape (7,)
        ``θ1 … θ7`` (rad), see :data:`ANGLE_NAMES`.
    jacobian : ndarray, shape (7, 3)
        ``∂θ_k/∂q_j`` (rad/rad): rows ``θ1 … θ7``, columns ``q = (θ1, θ4, θ5)``. Rows θ2, θ3, θ6,
        θ7 hold the paper's coefficients ``(A, B, 0)``, ``(D, C, 0)``, ``(E, G, H)``, ``(I, M, N)``.
    rates : ndarray, shape (7,)
        ``θ̇_k = jacobian @ q̇`` (rad/s).
    convective : ndarray, shape (7,)
        ``θ̈_k − jacobian @ q̈``: the angular accelerations at ``q̈ = 0`` (rad/s²).
    """

    angles: FloatArray
    jacobian: FloatArray
    rates: FloatArray
    convective: FloatArray


class ExcavatorLinkage:
    """Geometry and closed-loop kinematics of the excavator (pure, no state).

    Parameters
    ----------
    o1, o4, o6 : (float, float)
        Frame pivots of the driven links 1, 4 and 6 (m).
    l1, l2, l3, l4, l5, l6, l7 : float
        Link lengths, joint to joint (m): link 5 from ``C`` to the bucket pivot ``D``.
    phi : float
        Bend of the boom: link 5's angle is ``θ2 − φ`` (rad).
    l8 : float
        Bucket lug: distance from the bucket pivot ``D`` to the coupler joint ``F`` (m).
    beta : float
        Angle of the lug ``D → F`` from the bucket axis ``D → T`` (rad).
    tip : float
        Distance from the bucket pivot ``D`` to the tip ``T`` (m).
    branch_five_bar, branch_bucket : int
        Assembly branch: the sign (``+1`` or ``−1``) of ``sin(θ3 − θ2)`` and ``sin(θ6 − θ7 − β)``.
    margin : float
        Stated singularity margin (rad): a configuration whose transmission angle at ``C`` (between
        couplers 2 and 3) or at ``F`` (between coupler 7 and the lug) is within ``margin`` of 0 or
        π raises :class:`~hil.core.errors.SingularityError`.

    Raises
    ------
    ModelError
        If a parameter is not finite, a length is not positive, a branch is not ±1 or ``margin``
        is outside (0, π/4].
    """

    def __init__(
        self,
        *,
        o1: tuple[float, float],
        o4: tuple[float, float],
        o6: tuple[float, float],
        l1: float,
        l2: float,
        l3: float,
        l4: float,
        l5: float,
        phi: float,
        l6: float,
        l7: float,
        l8: float,
        beta: float,
        tip: float,
        branch_five_bar: int,
        branch_bucket: int,
        margin: float,
        owner: str = "ExcavatorLinkage",
    ) -> None:
        def pivot(name: str, p: tuple[float, float]) -> FloatArray:
            arr = np.asarray(p, dtype=float)
            if arr.shape != (2,):
                raise ModelError(f"{owner}: parameter {name} must be an (x, y) pair, got {p!r}")
            return np.array(
                [check_finite(f"{name}[{i}]", v, owner=owner) for i, v in enumerate(arr)]
            )

        self.o1 = pivot("o1", o1)
        self.o4 = pivot("o4", o4)
        self.o6 = pivot("o6", o6)
        self._o1x, self._o1y = float(self.o1[0]), float(self.o1[1])
        self._o4x, self._o4y = float(self.o4[0]), float(self.o4[1])
        self._o6x, self._o6y = float(self.o6[0]), float(self.o6[1])
        self.l1 = check_positive("l1", l1, owner=owner)
        self.l2 = check_positive("l2", l2, owner=owner)
        self.l3 = check_positive("l3", l3, owner=owner)
        self.l4 = check_positive("l4", l4, owner=owner)
        self.l5 = check_positive("l5", l5, owner=owner)
        self.phi = check_finite("phi", phi, owner=owner)
        self.l6 = check_positive("l6", l6, owner=owner)
        self.l7 = check_positive("l7", l7, owner=owner)
        self.l8 = check_positive("l8", l8, owner=owner)
        self.beta = check_finite("beta", beta, owner=owner)
        self.tip = check_positive("tip", tip, owner=owner)
        for name, b in (("branch_five_bar", branch_five_bar), ("branch_bucket", branch_bucket)):
            if b not in (1, -1):
                raise ModelError(f"{owner}: parameter {name} (={b!r}) must be +1 or -1")
        self.branch_five_bar = int(branch_five_bar)
        self.branch_bucket = int(branch_bucket)
        m = check_positive("margin", margin, owner=owner)
        if m > math.pi / 4:
            raise ModelError(f"{owner}: parameter margin (={margin!r}) must be in (0, pi/4] rad")
        self.margin = m
        self._sin_margin = math.sin(m)
        # the bent boom B -> D in link 2's frame: l2 along x, then l5 at -phi
        bd = np.array([self.l2 + self.l5 * math.cos(self.phi), -self.l5 * math.sin(self.phi)])
        self.chord = float(np.hypot(*bd))
        if self.chord <= 1e-9 * (self.l2 + self.l5):
            raise ModelError(f"{owner}: parameters l2, l5, phi fold the boom onto itself (B = D)")
        self.chord_angle = float(math.atan2(bd[1], bd[0]))

    # -- position ---------------------------------------------------------------------------
    def _meet(
        self,
        px: float,
        py: float,
        r1: float,
        qx: float,
        qy: float,
        r2: float,
        sign: int,
        qcfg: tuple[float, float, float],
        loop: str,
        sing: str,
    ) -> tuple[float, float]:
        """:func:`_intersect` for the forward solution; raises :class:`SingularityError` naming
        the configuration and the loop if the circles do not meet, or if the angle at the joint
        is within ``margin`` of 0 or π."""
        x, y, sn, d = _intersect(px, py, r1, qx, qy, r2, sign)
        if not sn >= self._sin_margin:
            cfg = _fmt(np.array(qcfg))
            if not all(math.isfinite(v) for v in qcfg):
                raise SingularityError(f"excavator configuration q={cfg} rad is not finite")
            if sn < 0.0:
                raise SingularityError(
                    f"excavator configuration q={cfg} rad cannot be assembled: {loop} (the two "
                    f"joints are {d:.6g} m apart, the links reach [{abs(r1 - r2):.6g}, "
                    f"{r1 + r2:.6g}] m)"
                )
            raise SingularityError(
                f"excavator configuration q={cfg} rad is within the margin "
                f"{math.degrees(self.margin):.3g} deg of a singularity: {_SINGULARITY_TEXT[sing]} "
                f"(|{sing}| = {sn:.3g} < sin(margin) = {self._sin_margin:.3g})"
            )
        return x, y

    def angles(self, q: FloatArray) -> FloatArray:
        """Solve both loops: the seven absolute link angles for the driven angles ``q``.

        Parameters
        ----------
        q : ndarray, shape (3,)
            Driven angles ``(θ1, θ4, θ5)`` (rad).

        Returns
        -------
        ndarray, shape (7,)
            ``θ1 … θ7`` (rad), see :data:`ANGLE_NAMES`; θ2, θ3, θ6, θ7 in (−π, π].

        Raises
        ------
        SingularityError
            If a loop cannot be assembled, or its transmission angle is within ``margin`` of a
            singularity (``s23`` or ``s78``); also for non-finite ``q``.
        """
        return np.array(self._angles(float(q[0]), float(q[1]), float(q[2])))

    def _angles(self, t1: float, t4: float, t5: float) -> tuple[float, ...]:
        cos, sin, atan2 = math.cos, math.sin, math.atan2
        qcfg = (t1, t4, t5)
        try:
            c1, s1, c4, s4, c5, s5 = cos(t1), sin(t1), cos(t4), sin(t4), cos(t5), sin(t5)
        except ValueError:  # math.cos(inf)
            raise SingularityError(
                f"excavator configuration q={_fmt(np.array(qcfg))} rad is not finite"
            ) from None
        bx, by = self._o1x + self.l1 * c1, self._o1y + self.l1 * s1
        px, py = self._o4x + self.l4 * c4, self._o4y + self.l4 * s4
        cx, cy = self._meet(
            bx, by, self.l2, px, py, self.l3, self.branch_five_bar, qcfg,
            "the five-bar loop (couplers 2 and 3 cannot reach each other at C)", "s23",
        )  # fmt: skip
        t2 = atan2(cy - by, cx - bx)
        t3 = atan2(cy - py, cx - px)
        dx, dy = cx + self.l5 * cos(t2 - self.phi), cy + self.l5 * sin(t2 - self.phi)
        ex, ey = self._o6x + self.l6 * c5, self._o6y + self.l6 * s5
        fx, fy = self._meet(
            dx, dy, self.l8, ex, ey, self.l7, self.branch_bucket, qcfg,
            "the bucket loop (coupler 7 cannot reach the bucket lug at F)", "s78",
        )  # fmt: skip
        t6 = atan2(fy - ey, fx - ex)
        t7 = atan2(fy - dy, fx - dx) - self.beta
        t7 = atan2(sin(t7), cos(t7))
        return t1, t2, t3, t4, t5, t6, t7

    def points(self, th: FloatArray) -> FloatArray:
        """The joints for solved angles ``th``: shape (10, 2), rows :data:`POINT_NAMES` (m)."""
        b = self.o1 + self.l1 * _e(th[_T1])
        c = b + self.l2 * _e(th[_T2])
        p = self.o4 + self.l4 * _e(th[_T4])
        d = c + self.l5 * _e(th[_T2] - self.phi)
        e = self.o6 + self.l6 * _e(th[_T5])
        f = e + self.l7 * _e(th[_T6])
        t = d + self.tip * _e(th[_T7])
        return np.array([self.o1, b, c, self.o4, p, d, self.o6, e, f, t])

    def loop_residuals(self, th: FloatArray) -> FloatArray:
        """Closure errors of the two loops for angles ``th``: shape (4,), m.

        ``(five-bar x, y, bucket x, y)``: each loop walked along both of its sides.
        """
        c_left = self.o1 + self.l1 * _e(th[_T1]) + self.l2 * _e(th[_T2])
        c_right = self.o4 + self.l4 * _e(th[_T4]) + self.l3 * _e(th[_T3])
        d = c_left + self.l5 * _e(th[_T2] - self.phi)
        f_left = d + self.l8 * _e(th[_T7] + self.beta)
        f_right = self.o6 + self.l6 * _e(th[_T5]) + self.l7 * _e(th[_T6])
        return np.concatenate([c_left - c_right, f_left - f_right])

    def singularity_sines(self, th: FloatArray) -> FloatArray:
        """The five singularity sines :data:`SINGULARITY_NAMES` at angles ``th`` (shape (5,)).

        ``s23 = sin(θ3 − θ2)``, ``s78 = sin(θ6 − θ7 − β)``, ``s1D = sin(θ2 + δ − θ1)`` (``δ`` the
        chord angle of the bent boom), ``s43 = sin(θ3 − θ4)``, ``s67 = sin(θ6 − θ5)``. Each is zero
        at its singularity; its sign is the assembly or working mode.
        """
        return np.sin(
            np.array([
                th[_T3] - th[_T2],
                th[_T6] - th[_T7] - self.beta,
                th[_T2] + self.chord_angle - th[_T1],
                th[_T3] - th[_T4],
                th[_T6] - th[_T5],
            ])
        )  # fmt: skip

    def tip_pose(self, th: FloatArray) -> FloatArray:
        """Bucket tip ``(x, y)`` (m) and bucket angle ``θ7`` (rad) for solved angles ``th``."""
        d = (
            self.o1
            + self.l1 * _e(th[_T1])
            + self.l2 * _e(th[_T2])
            + self.l5 * _e(th[_T2] - self.phi)
        )
        t = d + self.tip * _e(th[_T7])
        return np.array([t[0], t[1], th[_T7]])

    # -- velocity and acceleration ------------------------------------------------------------
    def motion(self, q: FloatArray, qd: FloatArray) -> LinkageMotion:
        """Angles, velocity coefficients and convective accelerations at ``(q, q̇)``.

        Parameters
        ----------
        q : ndarray, shape (3,)
            Driven angles (rad).
        qd : ndarray, shape (3,)
            Driven angular velocities (rad/s).

        Raises
        ------
        SingularityError
            As :meth:`angles`.

        Notes
        -----
        Written in scalar arithmetic (the 2×2 systems by Cramer's rule): with small NumPy arrays
        the same computation took about four times as long, and it runs at every integrator
        stage of the emulator.
        """
        cos, sin = math.cos, math.sin
        th = self._angles(float(q[0]), float(q[1]), float(q[2]))
        t1, t2, t3, t4, t5, t6, t7 = th
        l1, l2, l3, l4, l5, l6, l7, l8 = (
            self.l1, self.l2, self.l3, self.l4, self.l5, self.l6, self.l7, self.l8,
        )  # fmt: skip
        c1, s1, c2, s2 = cos(t1), sin(t1), cos(t2), sin(t2)
        c3, s3, c4, s4 = cos(t3), sin(t3), cos(t4), sin(t4)
        c5, s5, c6, s6 = cos(t5), sin(t5), cos(t6), sin(t6)
        c8, s8 = cos(t7 + self.beta), sin(t7 + self.beta)
        c25, s25 = cos(t2 - self.phi), sin(t2 - self.phi)
        # five-bar: [u, w] (θ2', θ3') = r0 θ1' + r1 θ4', u = l2 e⊥2, w = -l3 e⊥3,
        # r0 = -l1 e⊥1, r1 = l4 e⊥4; Cramer: x = (r × w)/(u × w), y = (u × r)/(u × w)
        ux, uy, wx, wy = -l2 * s2, l2 * c2, l3 * s3, -l3 * c3
        det = ux * wy - uy * wx
        r0x, r0y, r1x, r1y = l1 * s1, -l1 * c1, -l4 * s4, l4 * c4
        cA = (r0x * wy - r0y * wx) / det
        cB = (r1x * wy - r1y * wx) / det
        cD = (ux * r0y - uy * r0x) / det
        cC = (ux * r1y - uy * r1x) / det
        # bucket loop: [ub, wb] (θ6', θ7') = D' - l6 e⊥5 θ5', ub = l7 e⊥6, wb = -l8 e⊥(θ7+β)
        bnx, bny = -l2 * s2 - l5 * s25, l2 * c2 + l5 * c25  # d(D)/dθ2 along the boom
        ubx, uby, wbx, wby = -l7 * s6, l7 * c6, l8 * s8, -l8 * c8
        detb = ubx * wby - uby * wbx
        g0x, g0y = -l1 * s1 + bnx * cA, l1 * c1 + bny * cA  # dD/dθ1
        g1x, g1y = bnx * cB, bny * cB  # dD/dθ4
        g2x, g2y = l6 * s5, -l6 * c5  # -l6 e⊥5
        cE = (g0x * wby - g0y * wbx) / detb
        cG = (g1x * wby - g1y * wbx) / detb
        cH = (g2x * wby - g2y * wbx) / detb
        cI = (ubx * g0y - uby * g0x) / detb
        cM = (ubx * g1y - uby * g1x) / detb
        cN = (ubx * g2y - uby * g2x) / detb
        w1, w4, w5 = float(qd[0]), float(qd[1]), float(qd[2])
        if not math.isfinite(w1 + w4 + w5):
            raise ModelError(f"excavator velocity qd={_fmt(np.asarray(qd))} rad/s is not finite")
        w2 = cA * w1 + cB * w4
        w3 = cD * w1 + cC * w4
        w6 = cE * w1 + cG * w4 + cH * w5
        w7 = cI * w1 + cM * w4 + cN * w5
        # convective accelerations: same matrices, centripetal right-hand sides
        k1, k2, k3, k4 = l1 * w1 * w1, l2 * w2 * w2, l3 * w3 * w3, l4 * w4 * w4
        rx = k1 * c1 + k2 * c2 - k3 * c3 - k4 * c4
        ry = k1 * s1 + k2 * s2 - k3 * s3 - k4 * s4
        a2 = (rx * wy - ry * wx) / det
        a3 = (ux * ry - uy * rx) / det
        w22 = w2 * w2
        adx = -k1 * c1 + bnx * a2 - (l2 * c2 + l5 * c25) * w22
        ady = -k1 * s1 + bny * a2 - (l2 * s2 + l5 * s25) * w22
        k5, k6, k8 = l6 * w5 * w5, l7 * w6 * w6, l8 * w7 * w7
        rbx = adx + k5 * c5 + k6 * c6 - k8 * c8
        rby = ady + k5 * s5 + k6 * s6 - k8 * s8
        a6 = (rbx * wby - rby * wbx) / detb
        a7 = (ubx * rby - uby * rbx) / detb
        jac = np.array([
            [1.0, 0.0, 0.0],
            [cA, cB, 0.0],
            [cD, cC, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [cE, cG, cH],
            [cI, cM, cN],
        ])  # fmt: skip
        return LinkageMotion(
            angles=np.array(th),
            jacobian=jac,
            rates=np.array([w1, w2, w3, w4, w5, w6, w7]),
            convective=np.array([0.0, a2, a3, 0.0, 0.0, a6, a7]),
        )

    # -- inverse kinematics ---------------------------------------------------------------------
    def inverse(self, pose: FloatArray, modes: FloatArray) -> FloatArray:
        """Driven angles for a bucket tip pose, in the working mode ``modes`` (closed form).

        Parameters
        ----------
        pose : ndarray, shape (3,)
            Tip ``(x, y)`` (m) and bucket angle ``θ7`` (rad).
        modes : ndarray, shape (5,)
            Signs (±1) of the singularity sines :data:`SINGULARITY_NAMES` that select the branch of
            each loop (the forward branches must equal ``branch_five_bar``, ``branch_bucket``).

        Returns
        -------
        ndarray, shape (3,)
            ``(θ1, θ4, θ5)`` (rad); θ1, θ4 and θ5 in (−π, π].

        Raises
        ------
        SingularityError
            If the pose cannot be reached in this working mode or lies within ``margin`` of an
            inverse (``s1D``, ``s43``, ``s67``) or forward singularity.
        """
        x, y, psi = (float(v) for v in pose)
        pv = np.array([x, y, psi])
        where = f"bucket tip pose (x, y, angle)={_fmt(pv)} (m, m, rad)"
        if not math.isfinite(x + y + psi):
            raise SingularityError(f"{where} is not finite")
        d = np.array([x, y]) - self.tip * _e(psi)
        # B: at l1 from O1 and at the chord length from D. Its mode is sin(θBD - θ1) where
        # θBD = angle(D - B) = angle(B - D) - π, so the circle sign is the opposite of s1D's.
        b = self._ik_point(
            self.o1,
            self.l1,
            d,
            self.chord,
            -int(modes[2]),
            where,
            "s1D",
            "the bucket pivot D is out of the boom's reach from link 1",
        )
        t1 = math.atan2(b[1] - self.o1[1], b[0] - self.o1[0])
        t2 = math.atan2(d[1] - b[1], d[0] - b[0]) - self.chord_angle
        c = b + self.l2 * _e(t2)
        # P: at l4 from O4 and l3 from C; circle sign: sin(angle(P - C) - θ4) = -s43
        p = self._ik_point(
            self.o4,
            self.l4,
            c,
            self.l3,
            -int(modes[3]),
            where,
            "s43",
            "the boom joint C is out of reach of links 4 and 3",
        )
        t4 = math.atan2(p[1] - self.o4[1], p[0] - self.o4[0])
        t3 = math.atan2(c[1] - p[1], c[0] - p[0])
        f = d + self.l8 * _e(psi + self.beta)
        e = self._ik_point(
            self.o6,
            self.l6,
            f,
            self.l7,
            -int(modes[4]),
            where,
            "s67",
            "the bucket lug F is out of reach of links 6 and 7",
        )
        t5 = math.atan2(e[1] - self.o6[1], e[0] - self.o6[0])
        t6 = math.atan2(f[1] - e[1], f[0] - e[0])
        for sing, value, branch in (
            ("s23", math.sin(t3 - t2), self.branch_five_bar),
            ("s78", math.sin(t6 - psi - self.beta), self.branch_bucket),
        ):
            if not value * branch >= self._sin_margin:
                raise SingularityError(
                    f"{where} needs the other assembly branch or lies within the margin "
                    f"{math.degrees(self.margin):.3g} deg of a singularity: "
                    f"{_SINGULARITY_TEXT[sing]} ({sing} = {value:.3g}, branch {branch:+d})"
                )
        return np.array([t1, t4, t5])

    def _ik_point(
        self,
        p: FloatArray,
        r1: float,
        q: FloatArray,
        r2: float,
        sign: int,
        where: str,
        sing: str,
        reason: str,
    ) -> FloatArray:
        """:func:`_intersect` for the inverse solution, with its own error messages."""
        x, y, sn, d = _intersect(p[0], p[1], r1, q[0], q[1], r2, sign)
        if sn < 0.0:
            raise SingularityError(
                f"{where} is unreachable: {reason} ({d:.6g} m apart, the links reach "
                f"[{abs(r1 - r2):.6g}, {r1 + r2:.6g}] m)"
            )
        if not sn >= self._sin_margin:
            raise SingularityError(
                f"{where} lies within the margin {math.degrees(self.margin):.3g} deg of a "
                f"singularity: {_SINGULARITY_TEXT[sing]}"
            )
        return np.array([x, y])
