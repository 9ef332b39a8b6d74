"""One control cycle on the controller side, from raw drive values to torque commands.

This is the part of the controller process that does not touch the bus, shared by the offline
run and the bus runs so that both compute exactly the same thing: raw encoder increments and
torque actual values (per mille) in, SI states through the velocity estimator, the control law,
joint torque commands out.

Delay compensation: over the bus a command computed from the measurements sampled at SYNC k takes
effect at SYNC k+1 (CiA 402 synchronous semantics), one period later. With ``actuation_delay``
set to that delay, the positions handed to the law are predicted to the moment the command acts,
``θ̂ = θ_kf + ω_kf·delay`` (the Kalman estimate); offline the delay is 0 and nothing changes.

Start: until a cycle brings every node's sample the law is not called and the torque command is 0
(no kick at enable from a state the plant is not in). The first sample sets the estimator's
position (velocity 0, as far as the law is told), the second its velocity by a two-point fit (a
diffuse velocity prior, :meth:`~controllers.estimator.KalmanVelocityEstimator.start`); the law is
reset and first called in the cycle of the first sample. From then on a joint whose sample is
missing (NaN in ``counts``) is predicted by the estimator for that joint alone, the others are
corrected; the estimator is handed the measured joint torques and the measured interval.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from controllers.base import Commands, Controller, JointStates, all_finite, any_nan
from controllers.estimator import FiniteDifference, VelocityEstimator
from plant_emulator.mechanisms.base import FloatArray

__all__ = ["ControlCycle", "CycleOutput"]


@dataclass(frozen=True)
class CycleOutput:
    """What one cycle produced: the commands and the signals worth recording."""

    torque: FloatArray
    position: FloatArray
    velocity: FloatArray
    velocity_fd: FloatArray
    measured_torque: FloatArray
    compute_s: float
    commands: Commands
    #: each joint's normalised innovation squared (NaN: no correction this cycle)
    nis: FloatArray | None = None
    #: the estimator's acceleration bias (rad/s², zeros for the constant-velocity model)
    accel_bias: FloatArray | None = None


class ControlCycle:
    """Raw measurements -> estimator -> law -> joint torque commands.

    Parameters
    ----------
    controller : Controller
    estimator : VelocityEstimator
        Any estimator of :mod:`controllers.estimator`; it gets the measured joint torques and
        the measured sample interval.
    rad_per_count : ndarray, shape (n,)
        Joint angle of one encoder increment of each coordinate (rad).
    torque_per_permille : ndarray, shape (n_act,)
        Joint torque of one per mille of each drive's rated torque (N·m).
    period : float
        Control period (s).
    actuation_delay : float
        Time from sampling to the command taking effect (s): 0 offline, one period on the bus.
    """

    def __init__(
        self,
        controller: Controller,
        estimator: VelocityEstimator,
        rad_per_count: FloatArray,
        torque_per_permille: FloatArray,
        period: float,
        actuation_delay: float = 0.0,
    ) -> None:
        self.controller = controller
        self.estimator = estimator
        self.fd = FiniteDifference(len(rad_per_count), period)
        self.rad_per_count = np.asarray(rad_per_count, dtype=float)
        self.torque_per_permille = np.asarray(torque_per_permille, dtype=float)
        self.period = float(period)
        self.actuation_delay = float(actuation_delay)
        self._started = False
        #: the first sample (rad) and its time (s), until the second sets the velocity
        self._first: tuple[FloatArray, float] | None = None
        self._zero = np.zeros(len(self.torque_per_permille))
        #: the last measured joint torques (N·m): what the law is given for a drive whose
        #: sample did not come (a law may feed back the torque, as the coupled LQR does)
        self._tau_last = np.zeros(len(self.torque_per_permille))

    def step(
        self,
        t: float,
        counts: FloatArray | None,
        torque_permille: FloatArray | None,
        dt: float | None = None,
    ) -> CycleOutput:
        """One cycle at control time ``t`` (s); ``None`` for measurements that did not arrive,
        NaN in ``counts`` (``torque_permille``) for a joint (drive) whose sample did not.

        ``dt`` is the measured period since the previous cycle (default: the nominal period).
        Before the first complete sample the command is zero torque and the estimates are NaN.
        """
        t0 = time.perf_counter()
        q = None if counts is None else np.asarray(counts, dtype=float) * self.rad_per_count
        tau_meas = (
            np.full(len(self.torque_per_permille), np.nan)
            if torque_permille is None
            else np.asarray(torque_permille, dtype=float) * self.torque_per_permille
        )
        if q is not None and self._first_pending() and not np.all(np.isfinite(q)):
            q = None  # the start needs every joint's sample
        if not self._started and q is None:  # no sample yet: nothing to act on
            nan = np.full(len(self.rad_per_count), np.nan)
            zero = self._zero.copy()
            return CycleOutput(
                torque=zero,
                position=nan,
                velocity=nan.copy(),
                velocity_fd=nan.copy(),
                measured_torque=tau_meas,
                compute_s=time.perf_counter() - t0,
                commands=Commands(zero),
            )
        est = self.estimator
        if not self._started:
            assert q is not None
            est.reset(q)
            self.fd.reset(q)
            self._first = (q.copy(), t)  # q itself goes on to the law (as the measured position)
            pos, vel = q.copy(), np.zeros(len(q))
        elif self._first is not None and q is not None:  # the second sample: the velocity
            q0, t_first = self._first
            self._first = None
            est.start(q0, q, t - t_first)
            pos, vel = q.copy(), (q - q0) / (t - t_first)
        else:
            pos, vel = est.update(q, tau_meas, dt)
        vel_fd = self.fd.update(q, dt) if self._started else np.zeros(len(pos))
        measured = pos if q is None else q if all_finite(q) else np.where(np.isfinite(q), q, pos)
        position = pos + vel * self.actuation_delay if self.actuation_delay else measured
        bias = est.bias
        tau_law = (
            np.where(np.isnan(tau_meas), self._tau_last, tau_meas)
            if any_nan(tau_meas)
            else tau_meas
        )
        self._tau_last = tau_law
        states = JointStates(t, position, vel, tau_law, bias)
        if not self._started:
            self.controller.reset(states)
            self._started = True
        cmd = self.controller.step(states, self.period if dt is None else dt)
        return CycleOutput(
            torque=cmd.torque,
            position=measured,
            velocity=vel,
            velocity_fd=vel_fd,
            measured_torque=tau_meas,
            compute_s=time.perf_counter() - t0,
            commands=cmd,
            nis=est.nis,
            accel_bias=bias,
        )

    def _first_pending(self) -> bool:
        """Whether the start still waits for a complete sample (the first or the second)."""
        return not self._started or self._first is not None
