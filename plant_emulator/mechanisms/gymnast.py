"""The 4-link underactuated gymnastic robot on a horizontal bar (paper 001).

Derived from first principles (the paper's appendix has typos). Links 1..4 are arm, trunk, thigh
and shank; q1 is the passive wrist on the bar, measured from the hanging-down vertical, q2..q4 the
relative (actuated) shoulder, hip and knee angles, all counter-clockwise positive. With the
absolute link angles ``φ_j = q1 + … + qj`` (from the downward vertical) and the unit vector
``u(φ) = (sin φ, −cos φ)`` along a link, link ``i``'s centre of mass is

    p_i = Σ_{j<i} l_j u(φ_j) + a_i u(φ_i)          (bar at the origin, y up).

In absolute angles the Lagrangian gives, with ``D_jk = Σ_i m_i r_ij r_ik`` (``r_ij = l_j`` for
``j < i``, ``a_i`` for ``j = i``, else 0):

    M_φ[j, k] = D_jk cos(φ_j − φ_k) + δ_jk I_j
    c_φ[j]    = Σ_k D_jk sin(φ_j − φ_k) φ̇_k²
    g_φ[j]    = g sin(φ_j) (m_j a_j + l_j Σ_{i>j} m_i)

and with ``φ = T q`` (``T`` lower triangular ones) the relative-coordinate model is
``M = Tᵀ M_φ T`` and ``bias = Tᵀ (c_φ + g_φ)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from plant_emulator.mechanisms.base import FloatArray, Mechanism
from plant_emulator.params import check_positive, check_vector

__all__ = ["Gymnast"]

#: Paper 001, Table 1.
TABLE1_M = (6.87, 33.57, 14.07, 7.54)
TABLE1_I = (0.205, 1.61, 0.173, 0.164)
TABLE1_L = (0.548, 0.601, 0.374, 0.362)
TABLE1_A = (0.239, 0.337, 0.151, 0.227)


class Gymnast(Mechanism):
    """Four-link gymnast on a bar, passive wrist (coordinate 0), actuated shoulder, hip, knee.

    Parameters
    ----------
    m : sequence of 4 float
        Link masses (kg). Default paper 001 Table 1.
    I : sequence of 4 float
        Link moments of inertia about their centres of mass (kg·m²).
    l : sequence of 4 float
        Link lengths, joint to joint (m).
    a : sequence of 4 float
        Distances from each link's proximal joint to its centre of mass (m).
    g : float
        Gravitational acceleration (m/s²), default 9.81.

    Raises
    ------
    ModelError
        If any parameter is not finite and positive, or has the wrong length.
    """

    n = 4
    actuated = (1, 2, 3)
    joint_names = ("wrist", "shoulder", "hip", "knee")

    def __init__(
        self,
        *,
        m: Sequence[float] = TABLE1_M,
        I: Sequence[float] = TABLE1_I,
        l: Sequence[float] = TABLE1_L,
        a: Sequence[float] = TABLE1_A,
        g: float = 9.81,
    ) -> None:
        self.m = check_vector("m", m, 4, owner="Gymnast")
        self.I = check_vector("I", I, 4, owner="Gymnast")
        self.l = check_vector("l", l, 4, owner="Gymnast")
        self.a = check_vector("a", a, 4, owner="Gymnast")
        self.g = check_positive("g", g, owner="Gymnast")
        n = self.n
        r = np.zeros((n, n))  # r[i, j]: lever of link j's rotation on body i's centre of mass
        for i in range(n):
            r[i, :i] = self.l[:i]
            r[i, i] = self.a[i]
        self._r = r
        self._D = np.einsum("i,ij,ik->jk", self.m, r, r)
        # gravity moment of each absolute angle: m_j a_j + l_j * (mass beyond link j)
        beyond = np.array([self.m[j + 1 :].sum() for j in range(n)])
        self._gk = self.g * (self.m * self.a + self.l * beyond)
        self._T = np.tril(np.ones((n, n)))
        self._diag = np.diag_indices(n)

    @property
    def coupling(self) -> FloatArray:
        """``D`` (kg·m², shape (4, 4)): the mass matrix in absolute angles is
        ``M_φ[a, b] = D[a, b] cos(φ_a − φ_b) + δ_ab I_a``."""
        return self._D

    @property
    def gravity_moments(self) -> FloatArray:
        """``g_k`` (N·m, shape (4,)): the gravity torque on absolute angle ``φ_k`` is
        ``g_k sin(φ_k)`` (``m_k a_k + l_k`` times the mass beyond link ``k``, times ``g``)."""
        return self._gk

    @property
    def home(self) -> FloatArray:
        """The handstand, ``[π, 0, 0, 0]`` (rad)."""
        return np.array([np.pi, 0.0, 0.0, 0.0])

    # -- dynamics ---------------------------------------------------------------------------
    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """Inertia matrix in relative coordinates, shape (4, 4), kg·m²."""
        phi = np.cumsum(q)
        d = phi[:, None] - phi[None, :]
        Mphi = self._D * np.cos(d)
        Mphi[np.diag_indices(self.n)] += self.I
        return self._T.T @ Mphi @ self._T

    def bias(self, q: FloatArray, qd: FloatArray) -> FloatArray:
        """Centrifugal/Coriolis plus gravity terms, shape (4,), N·m."""
        phi = np.cumsum(q)
        phid = np.cumsum(qd)
        d = phi[:, None] - phi[None, :]
        c = (self._D * np.sin(d)) @ (phid * phid)
        grav = self._gk * np.sin(phi)
        return self._T.T @ (c + grav)

    def dynamics(self, q: FloatArray, qd: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(M(q), bias(q, q̇))`` from one evaluation of the link angles' trigonometry."""
        phi = np.cumsum(q)
        phid = np.cumsum(qd)
        d = phi[:, None] - phi[None, :]
        Mphi = self._D * np.cos(d)
        Mphi[self._diag] += self.I
        T = self._T
        M = T.T @ Mphi @ T
        bias = T.T @ ((self._D * np.sin(d)) @ (phid * phid) + self._gk * np.sin(phi))
        return M, bias

    def gravity(self, q: FloatArray) -> FloatArray:
        """Gravity terms alone, ``∂V/∂q``, shape (4,), N·m."""
        return self._T.T @ (self._gk * np.sin(np.cumsum(q)))

    def gravity_jacobian(self, q: FloatArray) -> FloatArray:
        """``∂²V/∂q²``, shape (4, 4), N·m/rad (analytic; used for linearisation)."""
        w = self._gk * np.cos(np.cumsum(q))
        return self._T.T @ np.diag(w) @ self._T

    def potential_energy(self, q: FloatArray) -> float:
        """Gravitational potential energy relative to the bar's height (J)."""
        return float(-(self._gk @ np.cos(np.cumsum(q))))

    # -- geometry ---------------------------------------------------------------------------
    def joints(self, q: FloatArray) -> FloatArray:
        """Positions of the bar, the three joints and the toe, shape (5, 2), m."""
        phi = np.cumsum(q)
        seg = self.l[:, None] * np.stack([np.sin(phi), -np.cos(phi)], axis=1)
        return np.vstack([np.zeros(2), np.cumsum(seg, axis=0)])

    def bodies(self, q: FloatArray) -> FloatArray:
        """Each link's centre of mass and absolute angle (CCW from +x), shape (4, 3)."""
        phi = np.cumsum(q)
        u = np.stack([np.sin(phi), -np.cos(phi)], axis=1)
        com = self._r @ u
        return np.column_stack([com, phi - np.pi / 2])

    @property
    def body_inertia(self) -> FloatArray:
        """Mass (kg) and inertia about the centre of mass (kg·m²) of each link, shape (4, 2)."""
        return np.column_stack([self.m, self.I])

    def polylines(self, q: FloatArray) -> list[FloatArray]:
        """The body as one line strip from the bar to the toe, and the bar as a short segment."""
        bar = np.array([[-0.15, 0.0], [0.15, 0.0]])
        return [self.joints(q), bar]
