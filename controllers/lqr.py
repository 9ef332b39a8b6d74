"""Linear-quadratic regulator: linearisation of a model, the gain, and the balance controller.

``linearize`` works on a mechanism (``x = [q, q̇]``, ``u`` the torques of the actuated
coordinates) and on a coupled plant (its own state ``[q, q̇, i]`` and the drives' torque
commands). The Jacobians of the nonlinear model are taken by central differences of its analytic
``bias`` (step 1e-6), accurate to about 1e-9 relative; a mechanism that offers an analytic
``gravity_jacobian`` uses that instead for the position block.

``gain`` solves the continuous algebraic Riccati equation with scipy,

    Aᵀ P + P A − P B R⁻¹ Bᵀ P + Q = 0,      K = R⁻¹ Bᵀ P,      u = −K x

(paper 001 eq. 8–10; its eq. 9 swaps the letters Q and R: here Q weighs the state, R the input).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from controllers.base import Commands, Controller, JointStates, PlantInfo, wrap_angle
from hil.core.errors import ConfigError, ModelError
from plant_emulator.mechanisms.base import FloatArray, Mechanism
from plant_emulator.plant import CoupledPlant

__all__ = ["PAPER_K", "PAPER_Q", "PAPER_R", "LQRController", "equilibrium", "gain", "linearize"]

#: Paper 001: Q = diag(100, 100, 100, 100, 10, 10, 10, 10), R = I.
PAPER_Q = np.diag([100.0] * 4 + [10.0] * 4)
PAPER_R = np.eye(3)

#: Paper 001's printed gain for the gymnast (rows u2..u4, columns q1..q4, q̇1..q̇4).
PAPER_K = np.array(
    [
        [-6660.115, -3162.570, -730.879, -195.622, -2318.924, -1229.864, -309.421, -86.520],
        [-3806.982, -1987.326, -369.859, -98.912, -1329.662, -717.111, -170.787, -47.180],
        [-1415.941, -741.380, -162.873, -15.672, -495.431, -268.334, -66.536, -14.317],
    ]
)

_H = 1e-6


def _jacobian(f: Any, x0: FloatArray, h: float = _H) -> FloatArray:
    cols = []
    for k in range(len(x0)):
        d = np.zeros_like(x0)
        d[k] = h
        cols.append((f(x0 + d) - f(x0 - d)) / (2.0 * h))
    return np.column_stack(cols)


def equilibrium(model: Mechanism | CoupledPlant, q_eq: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Equilibrium state and input at the configuration ``q_eq`` (at rest).

    Returns
    -------
    x_eq : ndarray
        ``[q_eq, 0]`` for a mechanism, ``[q_eq, 0, i_eq]`` for a coupled plant.
    u_eq : ndarray, shape (n_act,)
        Torques that hold ``q_eq`` against gravity (N·m).

    Raises
    ------
    ModelError
        If gravity acts on a passive coordinate there (not an equilibrium).
    """
    mech = model.mechanism if isinstance(model, CoupledPlant) else model
    q_eq = np.asarray(q_eq, dtype=float)
    g = mech.bias(q_eq, np.zeros(mech.n))
    passive = list(mech.passive)
    if passive and np.max(np.abs(g[passive])) > 1e-9 * max(1.0, float(np.max(np.abs(g)))):
        raise ModelError(
            f"linearize: q_eq={q_eq.tolist()} is not an equilibrium of the passive coordinates"
        )
    u_eq = g[list(mech.actuated)]
    if isinstance(model, CoupledPlant):
        x = model.initial_state(q_eq)
        for s, k in enumerate(model.servo):
            d = model.drives[k]
            x[2 * model.n + s] = u_eq[k] / (d.gear_ratio * d.motor.K_T)  # type: ignore[union-attr]
        return x, u_eq
    return np.concatenate([q_eq, np.zeros(mech.n)]), u_eq


def linearize(model: Mechanism | CoupledPlant, q_eq: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Linearise ``ẋ = f(x, u)`` at rest at ``q_eq``.

    Parameters
    ----------
    model : Mechanism or CoupledPlant
    q_eq : ndarray, shape (n,)
        Equilibrium configuration (rad).

    Returns
    -------
    A : ndarray, shape (n_x, n_x)
    B : ndarray, shape (n_x, n_act)
        For a mechanism ``x = [q − q_eq, q̇]`` and ``u`` the actuated torques (N·m); for a coupled
        plant its state ``[q, q̇, i]`` and the drives' torque commands (N·m).
    """
    x_eq, u_eq = equilibrium(model, q_eq)
    if isinstance(model, CoupledPlant):
        A = _jacobian(lambda x: model.derivatives(x, u_eq), x_eq)
        B = _jacobian(lambda u: model.derivatives(x_eq, u), u_eq)
        return A, B
    mech = model
    n = mech.n
    q0 = x_eq[:n]
    zeros = np.zeros(n)
    Minv = np.linalg.inv(mech.mass_matrix(q0))
    grav_jac = getattr(mech, "gravity_jacobian", None)
    dq = grav_jac(q0) if grav_jac is not None else _jacobian(lambda q: mech.bias(q, zeros), q0)
    dqd = _jacobian(lambda qd: mech.bias(q0, qd), zeros)
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -Minv @ dq
    A[n:, n:] = -Minv @ dqd
    S = np.zeros((n, len(mech.actuated)))
    S[list(mech.actuated), range(len(mech.actuated))] = 1.0
    B = np.zeros((2 * n, len(mech.actuated)))
    B[n:] = Minv @ S
    return A, B


def gain(A: FloatArray, B: FloatArray, Q: FloatArray, R: FloatArray) -> FloatArray:
    """LQR gain ``K = R⁻¹ Bᵀ P`` (``u = −K x``) from the continuous Riccati equation.

    Raises
    ------
    ConfigError
        If the shapes disagree, Q is not symmetric positive semi-definite or R not positive
        definite, or the Riccati equation has no stabilising solution.
    """
    A, B, Q, R = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (A, B, Q, R))
    nx, nu = B.shape
    for name, m, shape in (("A", A, (nx, nx)), ("Q", Q, (nx, nx)), ("R", R, (nu, nu))):
        if m.shape != shape:
            raise ConfigError(f"lqr.gain: {name} has shape {m.shape}, expected {shape}")
    if not np.allclose(Q, Q.T) or np.min(np.linalg.eigvalsh(Q)) < -1e-12:
        raise ConfigError("lqr.gain: Q must be symmetric positive semi-definite")
    if not np.allclose(R, R.T) or np.min(np.linalg.eigvalsh(R)) <= 0:
        raise ConfigError("lqr.gain: R must be symmetric positive definite")
    import scipy.linalg  # here, not at the top: a controller without LQR need not load scipy

    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise ConfigError(f"lqr.gain: no stabilising Riccati solution ({err})") from err
    return np.linalg.solve(R, B.T @ P)


_riccati_gain = gain


def _diag(values: Sequence[float] | FloatArray, n: int, key: str) -> FloatArray:
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{key} (={values!r}) must be numbers") from None
    if arr.ndim == 1:
        if arr.shape != (n,):
            raise ConfigError(f"{key} needs {n} diagonal entries, got {arr.shape[0]}")
        arr = np.diag(arr)
    if arr.shape != (n, n) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{key} must be {n} finite diagonal entries or an {n}x{n} matrix")
    return arr


class LQRController(Controller):
    """State feedback ``u = u_eq − K (x − x_eq)`` around an equilibrium, angle errors wrapped.

    Parameters
    ----------
    plant : PlantInfo
    model : Mechanism or CoupledPlant
        The design model (for the linearisation); a coupled plant makes the design use its
        drive currents, measured through the drives' torque actual values.
    q_eq : sequence of float
        The equilibrium (rad); default the mechanism's ``home``.
    gain : "paper" or "design"
        ``"paper"``: paper 001's printed K (gymnast only); ``"design"``: computed from ``model``
        with ``Q`` and ``R``.
    Q, R : sequence or matrix
        Weights (diagonal entries or full matrices) for ``"design"``; default Q weighs angles
        100, velocities 10 and currents 0 (paper 001's choice, extended), R = I.
    """

    name = "lqr"

    def __init__(
        self,
        plant: PlantInfo,
        *,
        model: Mechanism | CoupledPlant,
        q_eq: Sequence[float] | None = None,
        gain: str = "design",
        Q: Sequence[float] | FloatArray | None = None,
        R: Sequence[float] | FloatArray | None = None,
        **params: Any,
    ) -> None:
        super().__init__(plant, **params)
        mech = model.mechanism if isinstance(model, CoupledPlant) else model
        if gain == "paper":
            model = mech  # the paper's K is a state feedback of the mechanism alone
        try:
            self.q_eq = np.asarray(mech.home if q_eq is None else q_eq, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(f"q_eq (={q_eq!r}) must be {mech.n} angles (rad)") from None
        if self.q_eq.shape != (mech.n,) or not np.all(np.isfinite(self.q_eq)):
            raise ConfigError(f"q_eq needs {mech.n} finite values, got {q_eq!r}")
        x_eq, self.u_eq = equilibrium(model, self.q_eq)
        self.coupled = isinstance(model, CoupledPlant)
        self.i_eq = x_eq[2 * mech.n :] if self.coupled else np.zeros(0)
        if gain == "paper":
            if PAPER_K.shape != (plant.n_act, 2 * plant.n):
                raise ConfigError("gain = 'paper' is paper 001's K, for the gymnast mechanism only")
            self.K = PAPER_K.copy()
        elif gain == "design":
            A, B = linearize(model, self.q_eq)
            nx, nu = B.shape
            n = mech.n
            default_q = np.concatenate([np.full(n, 100.0), np.full(n, 10.0), np.zeros(nx - 2 * n)])
            Qm = _diag(default_q if Q is None else Q, nx, "Q")
            Rm = _diag(np.ones(nu) if R is None else R, nu, "R")
            self.K = _riccati_gain(A, B, Qm, Rm)
        else:
            raise ConfigError(f"gain (={gain!r}) must be 'paper' or 'design'")
        self.gain_name = gain

    def _compute(self, states: JointStates, dt: float) -> Commands:
        dq = wrap_angle(states.position - self.q_eq)
        parts = [dq, states.velocity]
        if self.coupled:
            parts.append(states.torque / self.plant.torque_per_amp - self.i_eq)
        x = np.concatenate(parts)
        return Commands(self.u_eq - self.K @ x)
