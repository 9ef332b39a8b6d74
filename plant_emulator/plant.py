"""The coupled plant: a mechanism driven by its drives, and its fixed-step integrator.

State layout (all SI, rad):

    x = [q (n), q̇ (n), i (n_servo)]

``i`` holds the motor currents of the :class:`~plant_emulator.drive.ServoDrive` joints (in the
order of ``mechanism.actuated``; ideal drives have none). The input ``u`` has one entry per
actuated coordinate: the joint torque command (N·m) sent to its drive. (A controller that thinks
in current commands, as paper 000's does, converts with ``τ* = N K_T I``; with the drive's
``mapping = "none"`` its current loop then receives exactly ``I``.)

Equations of motion, with ``S`` selecting the actuated coordinates:

    (M(q) + Sᵀ diag(N² J) S) q̈ = Sᵀ τ − bias(q, q̇) − Sᵀ diag(N² B) S q̇
    τ_k = N_k K_T,k i_k                  (servo drive)    τ_k = clip(u_k)  (ideal drive)
    L di_k/dt = clip(K_pi (I_k − K_i i_k)) − R_s i_k − K_E N_k q̇_k

A drive whose power stage is off (``powered[k]`` False in :meth:`CoupledPlant.step`) passes no
current at all: its ``i`` is 0 and stays 0, so its motor is free (no torque, and no back-EMF
braking either, which an open power stage cannot give).

Integration: classic 4th-order Runge–Kutta with the command held over the step (zero-order hold,
as a drive holds its target between SYNCs), in equal sub-steps no longer than ``max_step``
(default 0.5 ms: two sub-steps per 1 ms control period). At that step the gymnast's free-motion
energy drift over 2 s stays near 1e-8 of its peak kinetic energy (the test asserts < 1e-6), and it
is far inside the stability limit of the current loop (its fastest pole is about 85 rad/s).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from hil.core.errors import ModelError
from plant_emulator.drive import CommandMapping, Drive, ServoDrive
from plant_emulator.mechanisms.base import FloatArray, Mechanism
from plant_emulator.params import check_positive

__all__ = ["CoupledPlant"]


class CoupledPlant:
    """A mechanism with one drive per actuated coordinate.

    Parameters
    ----------
    mechanism : Mechanism
        The mechanism model.
    drives : sequence of Drive
        One per entry of ``mechanism.actuated``, same order.
    max_step : float
        Longest integration sub-step (s).
    compiled : bool
        Use the compiled step of :mod:`plant_emulator.fast` where it exists (same results),
        loaded at the first step or by :meth:`warm_up`.

    Raises
    ------
    ModelError
        If the number of drives does not match the actuated coordinates, or ``max_step <= 0``.
    """

    def __init__(
        self,
        mechanism: Mechanism,
        drives: Sequence[Drive],
        *,
        max_step: float = 5e-4,
        compiled: bool = True,
    ) -> None:
        if len(drives) != len(mechanism.actuated):
            raise ModelError(
                f"CoupledPlant: {len(drives)} drives given, the mechanism has "
                f"{len(mechanism.actuated)} actuated coordinates {mechanism.actuated}"
            )
        self.max_step = check_positive("max_step", max_step, owner="CoupledPlant")
        self.mechanism = mechanism
        self.drives = tuple(drives)
        n = mechanism.n
        self.n = n
        self.actuated = np.array(mechanism.actuated, dtype=int)
        self.servo = [k for k, d in enumerate(self.drives) if isinstance(d, ServoDrive)]
        self.n_state = 2 * n + len(self.servo)
        self._servo_joint = self.actuated[self.servo]
        extra = np.zeros(n)
        damp = np.zeros(n)
        for d, j in zip(self.drives, self.actuated, strict=True):
            if isinstance(d, ServoDrive):
                extra[j] += d.reflected_inertia
                damp[j] += d.gear_ratio**2 * d.motor.B
        self._extra_inertia = np.diag(extra)
        self._damping = damp
        self._limits = np.array([d.peak_joint_torque for d in self.drives])
        self._ideal = [k for k in range(len(self.drives)) if k not in self.servo]
        self._sv = _ServoArrays([self.drives[k] for k in self.servo])  # type: ignore[misc]
        self._compiled: Callable[..., FloatArray] | None = None
        self._compile = compiled  # at the first step, or by warm_up (a design model never steps)

    def warm_up(self) -> bool:
        """Load (or compile) the compiled step now rather than in the first step, which a loop
        on a clock cannot afford; returns whether this plant has one."""
        if self._compile:
            self._compiled = self._compiled_stepper()
            self._compile = False
        return self._compiled is not None

    def _compiled_stepper(self) -> Callable[..., FloatArray] | None:
        """The compiled step of :mod:`plant_emulator.fast`, handed this plant's numbers."""
        from plant_emulator import fast

        mech = fast.mechanism_kernel(self.mechanism)
        if mech is None:
            return None
        sv = self._sv
        model = fast.KernelModel(
            *mech,
            act=np.asarray(self.actuated, dtype=np.int64),
            servo_idx=np.asarray(self.servo, dtype=np.int64),
            gear=sv.gear,
            KT=sv.K_T,
            KE=sv.K_E,
            Kpi=sv.K_pi,
            Ki=sv.K_i,
            Rs=sv.R_s,
            L=sv.L,
            Rloop=sv.R_loop,
            imax=sv.i_max,
            vmax=sv.v_max,
            backemf=np.asarray(sv.back_emf, dtype=np.bool_),
            k0=sv.k0,
            extra=np.ascontiguousarray(np.diag(self._extra_inertia)),
            damp=np.asarray(self._damping, dtype=float),
            ideal_idx=np.asarray(self._ideal, dtype=np.int64),
            limits=np.asarray(self._limits, dtype=float),
        )
        return fast.compiled_stepper(model, self.n_state, len(self.drives))

    # -- state helpers ----------------------------------------------------------------------
    def initial_state(self, q: FloatArray, qd: FloatArray | None = None) -> FloatArray:
        """State with the given ``q``, ``q̇`` (zeros if omitted) and zero motor currents."""
        x = np.zeros(self.n_state)
        x[: self.n] = q
        if qd is not None:
            x[self.n : 2 * self.n] = qd
        return x

    def split(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Views ``(q, q̇, i)`` of a state vector."""
        n = self.n
        return x[:n], x[n : 2 * n], x[2 * n :]

    def joint_torque(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """Torque each drive applies to its joint (N·m), one entry per actuated coordinate."""
        tau = np.minimum(np.maximum(np.asarray(u, dtype=float), -self._limits), self._limits)
        if self.servo:
            tau[self.servo] = self._sv.gear * self._sv.K_T * x[2 * self.n :]
        return tau

    # -- dynamics ---------------------------------------------------------------------------
    def derivatives(
        self,
        x: FloatArray,
        u: FloatArray,
        powered: Sequence[bool] | None = None,
        tau_ext: FloatArray | None = None,
    ) -> FloatArray:
        """``ẋ`` for state ``x`` and input ``u`` (held constant), shape ``(n_state,)``.

        ``powered`` (one bool per drive, default all True): a drive whose power stage is off
        has ``di/dt = 0`` (its current is held at the 0 :meth:`step` sets). The servo drives'
        current loops are evaluated as arrays (one numpy expression for all drives): this is the
        integrator's hot path. ``tau_ext`` (shape ``(n,)``, N·m, optional): an external torque on
        each joint coordinate (a load, a disturbance), added to the drives'.
        """
        n = self.n
        q = x[:n]
        qd = x[n : 2 * n]
        tau = np.zeros(n)
        M, bias = self.mechanism.dynamics(q, qd)
        xd = np.empty_like(x)
        xd[:n] = qd
        if self.servo:
            sv = self._sv
            i = x[2 * n :]
            omega = sv.gear * qd[self._servo_joint]
            u_s = np.asarray(u, dtype=float)[self.servo]
            # np.minimum/np.maximum: np.clip costs 4 µs a call here, 4x more than the pair
            i_target = np.minimum(np.maximum(u_s / (sv.gear * sv.K_T), -sv.i_max), sv.i_max)
            I_cmd = np.where(
                sv.back_emf,
                (sv.R_loop * i_target + sv.K_E * omega) / sv.K_pi,
                i_target / sv.k0,
            )
            v = np.minimum(np.maximum(sv.K_pi * (I_cmd - sv.K_i * i), -sv.v_max), sv.v_max)
            di = (v - sv.R_s * i - sv.K_E * omega) / sv.L
            if powered is not None:
                di = np.where(np.asarray(powered, dtype=bool)[self.servo], di, 0.0)
            xd[2 * n :] = di
            tau[self._servo_joint] = sv.gear * sv.K_T * i
        if self._ideal:
            k = self._ideal
            lim = self._limits[k]
            tau[self.actuated[k]] = np.minimum(np.maximum(np.asarray(u, dtype=float)[k], -lim), lim)
        if tau_ext is not None:
            tau = tau + tau_ext
        xd[n : 2 * n] = np.linalg.solve(M + self._extra_inertia, tau - bias - self._damping * qd)
        return xd

    def step(
        self,
        x: FloatArray,
        u: FloatArray,
        dt: float,
        powered: Sequence[bool] | None = None,
        tau_ext: FloatArray | None = None,
    ) -> FloatArray:
        """Advance the state by ``dt`` seconds with ``u`` held (RK4, sub-steps <= ``max_step``).

        Parameters
        ----------
        x : ndarray, shape (n_state,)
        u : ndarray, shape (n_drives,)
            Joint torque commands (N·m).
        dt : float
            s.
        powered : sequence of bool, optional
            Per drive, whether its power stage is on (default: all). The current of a drive
            that is off is set to 0 and held there: it applies no torque at all.
        tau_ext : ndarray, shape (n,), optional
            External torque on each joint coordinate (N·m), held over ``dt`` (see
            :meth:`derivatives`). Integrated by the numpy RK4 (the compiled step has no such
            input): the same scheme, results equal to rounding.
        """
        substeps = max(1, math.ceil(dt / self.max_step - 1e-9))
        h = dt / substeps
        if powered is not None and self.servo:
            off = [2 * self.n + s for s, k in enumerate(self.servo) if not powered[k]]
            if off:
                x = x.copy()
                x[off] = 0.0
        if self._compile:
            self.warm_up()
        if self._compiled is not None and tau_ext is None:  # the same arithmetic, compiled
            return self._compiled(x, u, h, substeps, powered)  # (plant_emulator.fast)

        def f(x: FloatArray, u: FloatArray) -> FloatArray:
            return self.derivatives(x, u, powered, tau_ext)

        for _ in range(substeps):
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def energy(self, x: FloatArray) -> float:
        """Mechanical energy of mechanism plus rotors (J); magnetic energy not included."""
        q, qd, _ = self.split(x)
        rotor = 0.5 * float(qd @ self._extra_inertia @ qd)
        return self.mechanism.total_energy(q, qd) + rotor


class _ServoArrays:
    """The servo drives' parameters as arrays, for the vectorised current loops."""

    def __init__(self, drives: list[ServoDrive]) -> None:
        def arr(f: Any) -> FloatArray:
            return np.array([f(d) for d in drives], dtype=float)

        self.gear = arr(lambda d: d.gear_ratio)
        self.K_T = arr(lambda d: d.motor.K_T)
        self.K_E = arr(lambda d: d.motor.K_E)
        self.K_pi = arr(lambda d: d.motor.K_pi)
        self.K_i = arr(lambda d: d.motor.K_i)
        self.R_s = arr(lambda d: d.motor.R_s)
        self.L = arr(lambda d: d.motor.L)
        self.R_loop = arr(lambda d: d.motor.loop_resistance)
        self.i_max = arr(lambda d: d.current_limit)
        self.v_max = arr(lambda d: d.voltage_limit)
        self.back_emf = np.array([d.mapping is CommandMapping.BACK_EMF for d in drives])
        # the gain itself, divided by (as ServoDrive.current_command does), not its inverse
        # multiplied by: the two differ in the last bit
        self.k0 = arr(
            lambda d: (
                d.motor.standstill_current_gain if d.mapping is CommandMapping.STANDSTILL else 1.0
            )
        )
