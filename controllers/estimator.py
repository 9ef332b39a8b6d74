"""Velocity estimation from quantised encoder positions (and the drives' measured torques).

Two models, selected by ``[estimator] model``:

``"torque_input"`` (the default): per joint ``x = [θ, ω, b]ᵀ`` with the acceleration known from the
torque actual value each drive reports (CiA 402 0x6077, in the same TPDO as the position), through
the *design model* (the controller's own plant model, never the emulator's state):

    q̈ = a(q, q̇, τ) + b,   a = (M(q) + Sᵀ diag(N²J) S)⁻¹ (Sᵀ τ − bias(q, q̇) − Sᵀ diag(N²B) S q̇)

(:class:`DesignAcceleration`, rad/s²; for a bare shaft ``a = (τ − N²B ω)/(N²J)``). ``b`` (rad/s²)
is an acceleration-bias state that absorbs what the model gets wrong (inertia off, friction, the
current changing within a period), a random walk of intensity ``σ_b²`` (``bias_std``, in
rad/s²/√s: after one second its standard deviation has grown by ``σ_b`` rad/s²); it is the
disturbance estimate handed to the law. Over one sample interval ``T`` (the measured one) the
measured torque is taken to vary linearly from ``τ_{k−1}`` to ``τ_k`` (both are samples of the
drive's current), so with ``a₀ = a(τ_{k−1})``, ``a₁ = a(τ_k)``:

    θ⁺ = θ + T ω + T² (a₀/3 + a₁/6 + b/2),   ω⁺ = ω + T ((a₀ + a₁)/2 + b),   b⁺ = b
    Q = σ_b² [[T⁵/20, T⁴/8, T³/6], [T⁴/8, T³/3, T²/2], [T³/6, T²/2, T]]   (filterpy
        ``Q_continuous_white_noise``),   z = θ + v,   R = Δ²/12

The design model's ``M(q)``, ``bias`` and damping are evaluated at most once every ``model_every``
updates and reused in between (``a`` is affine in ``τ``): the excavator's full dynamics cost some
100 µs an evaluation, more than a cycle's budget for the estimator.

``"constant_velocity"``: per joint ``x = [θ, ω]ᵀ``, every acceleration white noise of variance
``σ_a²`` (``accel_std``, rad/s²):

    F = [[1, T], [0, 1]],   Q = σ_a² [[T⁴/4, T³/2], [T³/2, T²]]   (``Q_discrete_white_noise``)

Both models come in two implementations (``backend``): filterpy's ``KalmanFilter`` over all joints
stacked block-diagonally (the reference), and a closed form written out per joint with arrays
(``"fast"``, the default): for the constant-velocity model the exact 2×2 recursion, for the
torque-input model a *constant-gain* form whose gains are the Kalman gains of the nominal period
precomputed once from the start covariance until they converge (then held): the same estimates as
filterpy at the nominal period without gaps (the tests check 1e-9), a few µs per update.

Every filter gets the measured sample interval ``dt`` of each update (the nominal period if not
given); a joint whose sample is missing (NaN in ``position``, or ``position`` None for all) is
predicted without correction, the others corrected. The filter starts from its first two samples
(``start``: a diffuse velocity prior): ``θ = z₁``, ``ω = (z₁ − z₀)/Δt``, with the covariance of
that two-point fit, ``P = [[r, r/Δt], [r/Δt, 2r/Δt²]]`` (``r = Δ²/12``), and (torque input)
``b = 0`` with variance ``σ_b²·1 s``. After each update ``nis`` holds each joint's normalised
innovation squared ``y²/S`` (NaN where no sample came): χ² with one degree of freedom when the
filter is consistent (95 % of it inside ``[0.00098, 5.02]``).

:class:`FiniteDifference` is the comparison: ``ω_k = (θ_k − θ_{k−1}) / T``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from controllers.base import all_finite, any_nan
from hil.core.errors import ConfigError
from plant_emulator.drive import ServoDrive
from plant_emulator.mechanisms.base import FloatArray
from plant_emulator.plant import CoupledPlant

__all__ = [
    "NIS_BOUNDS_95",
    "DesignAcceleration",
    "FastKalmanVelocityEstimator",
    "FastTorqueInputEstimator",
    "FiniteDifference",
    "KalmanVelocityEstimator",
    "TorqueInputEstimator",
    "VelocityEstimator",
]

#: the 95 % two-sided bounds of χ² with one degree of freedom (a consistent filter's NIS of one
#: joint lies inside them 95 % of the time): ``scipy.stats.chi2.ppf([0.025, 0.975], 1)``
NIS_BOUNDS_95 = (0.0009820691171752583, 5.023886187314888)


class VelocityEstimator(Protocol):
    """What the control cycle needs of an estimator (every class of this module is one)."""

    n: int
    period: float
    #: each joint's normalised innovation squared of the last update (NaN: no sample)
    nis: FloatArray

    def reset(self, position: FloatArray, velocity: FloatArray | None = None) -> None: ...

    def start(self, first: FloatArray, second: FloatArray, dt: float) -> None: ...

    def update(
        self,
        position: FloatArray | None,
        torque: FloatArray | None = None,
        dt: float | None = None,
    ) -> tuple[FloatArray, FloatArray]: ...

    @property
    def bias(self) -> FloatArray: ...


def _per_joint(value: float | Sequence[float] | FloatArray, n: int, name: str) -> FloatArray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.shape == (1,):
        arr = np.full(n, arr[0])
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ConfigError(
            f"estimator: {name} must be one positive number or {n} of them, got {value!r}"
        )
    return arr


def _checked(
    resolution: Sequence[float] | FloatArray,
    period: float,
    sigma: float | Sequence[float],
    name: str = "accel_std",
) -> tuple[FloatArray, FloatArray]:
    """The filters' arguments, checked: per-joint resolution and σ arrays (``name`` its key)."""
    res = np.asarray(resolution, dtype=float)
    res = _per_joint(res, len(res), "resolution")
    if not (np.isfinite(period) and period > 0):
        raise ConfigError(f"estimator: period (={period!r}) must be > 0")
    return res, _per_joint(sigma, len(res), name)


def _interval(dt: float | None, period: float) -> float:
    """The sample interval of an update (s): the measured ``dt``, else the nominal period (also
    for a ``dt`` that is no positive number: a clock's glitch must not stop the loop)."""
    if dt is None or not (dt > 0 and math.isfinite(dt)):
        return period
    return float(dt)


def _present(position: FloatArray | None, n: int) -> tuple[FloatArray, FloatArray | None]:
    """The measured positions (rad) with NaN where missing, and the mask of those present (None:
    none present)."""
    if position is None:
        return np.full(n, np.nan), None
    z = np.asarray(position, dtype=float)
    mask = np.isfinite(z)
    return z, (mask if mask.any() else None)


def _two_point(
    first: FloatArray, second: FloatArray, dt: float, resolution: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The covariance ``(p00, p01, p11)`` and velocity (rad/s) of a two-point fit, ``dt`` apart
    (s): each sample with the quantisation variance ``r = Δ²/12``."""
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"start: dt (={dt!r}) must be > 0")
    r = resolution**2 / 12.0
    vel = (np.asarray(second, dtype=float) - np.asarray(first, dtype=float)) / dt
    return r.copy(), r / dt, 2.0 * r / dt**2, vel


# -- the design model's acceleration ----------------------------------------------------------
class DesignAcceleration:
    """Joint accelerations (rad/s²) of the design model for measured joint torques (N·m).

    ``a = (M(q) + Sᵀ diag(N²J) S)⁻¹ (Sᵀ τ − bias(q, q̇) − Sᵀ diag(N²B) S q̇)``, with ``S`` selecting
    the actuated coordinates, ``N²J`` and ``N²B`` each servo drive's reflected rotor inertia and
    damping. The state-dependent part (the inverse and ``bias``) is evaluated at most once every
    ``every`` calls and reused in between: ``a`` is affine in ``τ``, so each call costs one small
    matrix product.

    Parameters
    ----------
    plant : CoupledPlant
        The design model (never stepped).
    every : int
        Evaluate ``M(q)`` and ``bias`` every this many calls (>= 1).
    """

    def __init__(self, plant: CoupledPlant, every: int = 1) -> None:
        if not (isinstance(every, int) and every >= 1):
            raise ConfigError(f"estimator: model_every (={every!r}) must be an integer >= 1")
        mech = plant.mechanism
        n = plant.n
        self.n, self.every, self.mechanism = n, every, mech
        act = list(mech.actuated)
        self.n_act = len(act)
        extra, damp = np.zeros(n), np.zeros(n)
        for d, j in zip(plant.drives, act, strict=True):
            extra[j] += d.reflected_inertia
            if isinstance(d, ServoDrive):
                damp[j] += d.gear_ratio**2 * d.motor.B
        self._extra = np.diag(extra)
        self._damp = damp
        self._S = np.zeros((n, len(act)))
        self._S[act, np.arange(len(act))] = 1.0
        self._calls = 0
        self._gain = np.zeros((n, len(act)))
        self._free = np.zeros(n)
        try:  # a model without inertia somewhere (a bare shaft on an ideal drive) cannot say
            self.refresh(np.asarray(mech.home, dtype=float), np.zeros(n))
        except np.linalg.LinAlgError:
            raise ConfigError(
                'estimator.model = "torque_input": the design model\'s inertia matrix '
                "M(q) + N²J is singular (a joint without inertia?); use "
                'model = "constant_velocity" or give the joint an inertia'
            ) from None

    def refresh(self, q: FloatArray, qd: FloatArray) -> None:
        """Evaluate the design model at ``q`` (rad), ``q̇`` (rad/s) now."""
        M, h = self.mechanism.dynamics(q, qd)
        Minv = np.linalg.inv(M + self._extra)
        self._gain = Minv @ self._S
        self._free = -Minv @ (h + self._damp * qd)

    def __call__(self, q: FloatArray, qd: FloatArray, tau: FloatArray) -> FloatArray:
        """``a`` (rad/s², shape (n,)) at ``q``, ``q̇`` for the joint torques ``τ`` (N·m, shape
        (n_act,)); the model re-evaluated where ``every`` calls have passed."""
        if self._calls % self.every == 0:
            self.refresh(q, qd)
        self._calls += 1
        return self._free + self._gain @ tau

    def gain(self) -> FloatArray:
        """``∂a/∂τ`` at the last evaluation (rad/s² per N·m), shape (n, n_act)."""
        return self._gain.copy()


# -- constant velocity --------------------------------------------------------------------------
class KalmanVelocityEstimator:
    """Constant-velocity Kalman filter of all joints (filterpy).

    Parameters
    ----------
    resolution : sequence of float, shape (n,)
        One encoder increment of each joint (rad).
    period : float
        Nominal sample period ``T`` (s).
    accel_std : float or sequence of float
        ``σ_a``, standard deviation of the white-noise acceleration (rad/s²), per joint or for all.
    """

    def __init__(
        self,
        resolution: Sequence[float] | FloatArray,
        period: float,
        accel_std: float | Sequence[float],
    ) -> None:
        res, sig = _checked(resolution, period, accel_std)
        n = len(res)
        self.n = n
        self.period = float(period)
        self.resolution = res
        self._var = sig**2
        from filterpy.kalman import KalmanFilter  # the reference backend only (see _q_bias)

        kf = KalmanFilter(dim_x=2 * n, dim_z=n)
        H = np.zeros((n, 2 * n))
        H[np.arange(n), 2 * np.arange(n)] = 1.0
        kf.H = H
        kf.R = np.diag(res**2 / 12.0)
        self._kf = kf
        self._T = 0.0
        self._set_interval(self.period)
        self._p0 = np.diag(np.ravel(np.column_stack([res**2, np.full(n, 1.0)])))
        self.nis = np.full(n, np.nan)
        self.reset(np.zeros(n))

    def _set_interval(self, T: float) -> None:
        if T == self._T:
            return
        import scipy.linalg  # the filterpy backend only, like filterpy: not the fast one's import
        from filterpy.common import Q_discrete_white_noise

        self._T = T
        self._kf.F = scipy.linalg.block_diag(*([np.array([[1.0, T], [0.0, 1.0]])] * self.n))
        self._kf.Q = scipy.linalg.block_diag(
            *[Q_discrete_white_noise(dim=2, dt=T, var=v) for v in self._var]
        )

    @property
    def bias(self) -> FloatArray:
        """No acceleration bias in this model: zeros (rad/s²)."""
        return np.zeros(self.n)

    def reset(self, position: FloatArray, velocity: FloatArray | None = None) -> None:
        """Start from ``position`` (rad) and ``velocity`` (rad/s, default 0)."""
        x = np.zeros(2 * self.n)
        x[0::2] = position
        if velocity is not None:
            x[1::2] = velocity
        self._kf.x = x
        self._kf.P = self._p0.copy()

    def start(self, first: FloatArray, second: FloatArray, dt: float) -> None:
        """Start from two samples ``dt`` apart (rad, s): the state of the second, the velocity of
        the two-point fit and its covariance (a diffuse velocity prior)."""
        p00, p01, p11, vel = _two_point(first, second, dt, self.resolution)
        x = np.zeros(2 * self.n)
        x[0::2], x[1::2] = second, vel
        P = np.zeros((2 * self.n, 2 * self.n))
        i = 2 * np.arange(self.n)
        P[i, i], P[i, i + 1], P[i + 1, i], P[i + 1, i + 1] = p00, p01, p01, p11
        self._kf.x, self._kf.P = x, P

    def update(
        self,
        position: FloatArray | None,
        torque: FloatArray | None = None,
        dt: float | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Predict over ``dt`` (s, default the period), then correct with the measured
        ``position`` (rad; NaN or None where missing). ``torque`` is not used by this model.

        Returns the estimated ``(position, velocity)``, each shape (n,).
        """
        kf = self._kf
        self._set_interval(_interval(dt, self.period))
        kf.predict()
        z, mask = _present(position, self.n)
        self.nis = np.full(self.n, np.nan)
        if mask is not None:
            idx = np.flatnonzero(mask)
            kf.update(z[idx], R=kf.R[np.ix_(idx, idx)], H=kf.H[idx])
            self.nis[idx] = kf.y**2 / np.diag(kf.S)
        return kf.x[0::2].copy(), kf.x[1::2].copy()


class FastKalmanVelocityEstimator:
    """The same filter as :class:`KalmanVelocityEstimator`, written out per joint with arrays.

    Written here, not taken from filterpy, because filterpy costs the control loop too much:
    its ``predict`` + ``update`` of the stacked 8-state gymnast filter takes about 49 µs per
    cycle on this bench's machine (a matrix inverse, a Joseph-form covariance and copies every
    step), against about 19 µs for these closed-form 2×2 updates vectorised over the joints
    (medians, ``python benchmarks/bench_estimator.py``). The tests check both give the same
    estimates to 1e-9 on the same measurements; filterpy stays the reference and
    ``backend = "filterpy"`` selects it.

    Per joint, with ``P = [[p00, p01], [p01, p11]]``:

        predict:  θ += T ω;  p00 += 2T p01 + T² p11 + q00;  p01 += T p11 + q01;  p11 += q11
        update:   S = p00 + r;  k0 = p00/S;  k1 = p01/S;  y = z − θ;  θ += k0 y;  ω += k1 y
                  p11 −= k1 p01;  p01 *= 1 − k0;  p00 *= 1 − k0
    """

    def __init__(
        self,
        resolution: Sequence[float] | FloatArray,
        period: float,
        accel_std: float | Sequence[float],
    ) -> None:
        res, sig = _checked(resolution, period, accel_std)
        n = len(res)
        self._var = sig**2
        self.n, self.period, self.resolution = n, float(period), res
        self._T = 0.0
        self._set_interval(self.period)
        self._r = res**2 / 12.0
        self._p00_0 = res**2
        self.nis = np.full(n, np.nan)
        self.reset(np.zeros(n))

    def _set_interval(self, T: float) -> None:
        if T != self._T:
            var = self._var
            self._T = T
            self._q00, self._q01, self._q11 = var * T**4 / 4, var * T**3 / 2, var * T**2

    @property
    def bias(self) -> FloatArray:
        """No acceleration bias in this model: zeros (rad/s²)."""
        return np.zeros(self.n)

    def reset(self, position: FloatArray, velocity: FloatArray | None = None) -> None:
        self._th = np.array(position, dtype=float)
        self._om = np.zeros(self.n) if velocity is None else np.array(velocity, dtype=float)
        self._p00 = self._p00_0.copy()
        self._p01 = np.zeros(self.n)
        self._p11 = np.ones(self.n)

    def start(self, first: FloatArray, second: FloatArray, dt: float) -> None:
        """Start from two samples ``dt`` apart (rad, s), as
        :meth:`KalmanVelocityEstimator.start`."""
        self._p00, self._p01, self._p11, self._om = _two_point(first, second, dt, self.resolution)
        self._th = np.array(second, dtype=float)

    def update(
        self,
        position: FloatArray | None,
        torque: FloatArray | None = None,
        dt: float | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Predict over ``dt`` (s, default the period), then correct with ``position`` (rad;
        NaN or None where missing)."""
        T = _interval(dt, self.period)
        self._set_interval(T)
        p00, p01, p11 = self._p00, self._p01, self._p11
        self._th = self._th + T * self._om
        p00 = p00 + 2 * T * p01 + T * T * p11 + self._q00
        p01 = p01 + T * p11 + self._q01
        p11 = p11 + self._q11
        z, mask = _present(position, self.n)
        if mask is not None:
            s = p00 + self._r
            k0 = p00 / s
            k1 = p01 / s
            y = z - self._th
            if not mask.all():
                k0, k1, y = np.where(mask, k0, 0.0), np.where(mask, k1, 0.0), np.where(mask, y, 0.0)
            self.nis = np.where(mask, y * y / s, np.nan)
            self._th = self._th + k0 * y
            self._om = self._om + k1 * y
            p11 = p11 - k1 * p01
            p01 = p01 * (1 - k0)
            p00 = p00 * (1 - k0)
        else:
            self.nis = np.full(self.n, np.nan)
        self._p00, self._p01, self._p11 = p00, p01, p11
        return self._th.copy(), self._om.copy()


# -- torque input -------------------------------------------------------------------------------
def _cv3(T: float) -> FloatArray:
    """``F`` of ``[θ, ω, b]`` over ``T`` (s): the bias acts as a constant acceleration."""
    return np.array([[1.0, T, T * T / 2], [0.0, 1.0, T], [0.0, 0.0, 1.0]])


def _q_bias(T: float) -> FloatArray:
    """``Q / σ_b²`` of ``[θ, ω, b]`` over ``T`` (s): filterpy's ``Q_continuous_white_noise(dim=3,
    dt=T, spectral_density=1)``, written out so that the fast backend does not import filterpy
    (whose package imports scipy.stats: 0.6-1.1 s of every controller's start-up here)."""
    T2, T3 = T * T, T * T * T
    return np.array(
        [
            [T3 * T2 / 20, T2 * T2 / 8, T3 / 6],
            [T2 * T2 / 8, T3 / 3, T2 / 2],
            [T3 / 6, T2 / 2, T],
        ]
    )


class _TorqueInputBase:
    """What both implementations of the torque-input model share: arguments, the known input."""

    def __init__(
        self,
        resolution: Sequence[float] | FloatArray,
        period: float,
        bias_std: float | Sequence[float],
        model: DesignAcceleration,
    ) -> None:
        res, sig = _checked(resolution, period, bias_std, "bias_std")
        if model.n != len(res):
            raise ConfigError(
                f"estimator: the design model has {model.n} joints, resolution gives {len(res)}"
            )
        self.n, self.period, self.resolution = len(res), float(period), res
        self.model = model
        self._var = sig**2
        self._r = res**2 / 12.0
        self._tau = np.zeros(model.n_act)
        self._a0 = np.zeros(self.n)
        self._fresh = True  # no acceleration of the previous sample yet
        self.nis = np.full(self.n, np.nan)

    def _torque(self, torque: FloatArray | None) -> FloatArray:
        """The measured joint torques (N·m), the last known where one is missing (NaN)."""
        if torque is not None:
            tau = np.asarray(torque, dtype=float)
            self._tau = np.where(np.isnan(tau), self._tau, tau) if any_nan(tau) else tau
        return self._tau

    def _accelerations(
        self, th: FloatArray, om: FloatArray, torque: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        """``(a₀, a₁)``: the model's accelerations at the start and end of the interval (rad/s²)."""
        a1 = self.model(th, om, self._torque(torque))
        a0 = a1 if self._fresh else self._a0
        self._a0, self._fresh = a1, False
        return a0, a1

    def _p0(self, first: FloatArray, second: FloatArray, dt: float) -> tuple[FloatArray, ...]:
        p00, p01, p11, vel = _two_point(first, second, dt, self.resolution)
        return p00, p01, p11, self._var * 1.0, vel  # b: variance σ_b² · 1 s


class TorqueInputEstimator(_TorqueInputBase):
    """Kalman filter of ``[θ, ω, b]`` per joint with the measured torque as known input
    (filterpy, all joints stacked): the reference of :class:`FastTorqueInputEstimator`.

    Parameters
    ----------
    resolution : sequence of float, shape (n,)
        One encoder increment of each joint (rad).
    period : float
        Nominal sample period ``T`` (s).
    bias_std : float or sequence of float
        ``σ_b``, intensity of the acceleration bias's random walk (rad/s²/√s).
    model : DesignAcceleration
        The design model's accelerations.
    """

    def __init__(
        self,
        resolution: Sequence[float] | FloatArray,
        period: float,
        bias_std: float | Sequence[float],
        model: DesignAcceleration,
    ) -> None:
        super().__init__(resolution, period, bias_std, model)
        n = self.n
        from filterpy.kalman import KalmanFilter  # the reference backend only (see _q_bias)

        kf = KalmanFilter(dim_x=3 * n, dim_z=n)
        H = np.zeros((n, 3 * n))
        H[np.arange(n), 3 * np.arange(n)] = 1.0
        kf.H, kf.R, kf.B = H, np.diag(self._r), np.eye(3 * n)
        self._kf = kf
        self._T = 0.0
        self._set_interval(self.period)
        self.reset(np.zeros(n))

    def _set_interval(self, T: float) -> None:
        if T == self._T:
            return
        self._T = T
        import scipy.linalg  # the filterpy backend only, like filterpy
        from filterpy.common import Q_continuous_white_noise

        self._kf.F = np.kron(np.eye(self.n), _cv3(T))
        self._kf.Q = scipy.linalg.block_diag(
            *[Q_continuous_white_noise(dim=3, dt=T, spectral_density=v) for v in self._var]
        )

    @property
    def bias(self) -> FloatArray:
        """The acceleration-bias estimate (rad/s²), shape (n,)."""
        return np.array(self._kf.x[2::3])

    def reset(self, position: FloatArray, velocity: FloatArray | None = None) -> None:
        """Start from ``position`` (rad) and ``velocity`` (rad/s, default 0), no bias."""
        n = self.n
        x = np.zeros(3 * n)
        x[0::3] = position
        if velocity is not None:
            x[1::3] = velocity
        self._kf.x = x
        self._kf.P = np.diag(np.ravel(np.column_stack([self.resolution**2, np.ones(n), self._var])))
        self._fresh = True

    def start(self, first: FloatArray, second: FloatArray, dt: float) -> None:
        """Start from two samples ``dt`` apart (rad, s): see the module."""
        p00, p01, p11, pbb, vel = self._p0(first, second, dt)
        n = self.n
        x = np.zeros(3 * n)
        x[0::3], x[1::3] = second, vel
        P = np.zeros((3 * n, 3 * n))
        i = 3 * np.arange(n)
        P[i, i], P[i, i + 1], P[i + 1, i], P[i + 1, i + 1] = p00, p01, p01, p11
        P[i + 2, i + 2] = pbb
        self._kf.x, self._kf.P = x, P
        self._fresh = True

    def update(
        self,
        position: FloatArray | None,
        torque: FloatArray | None = None,
        dt: float | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Predict over ``dt`` (s) with the measured joint ``torque`` (N·m, NaN where missing:
        the last known), then correct with ``position`` (rad, NaN or None where missing)."""
        kf = self._kf
        T = _interval(dt, self.period)
        self._set_interval(T)
        a0, a1 = self._accelerations(kf.x[0::3], kf.x[1::3], torque)
        u = np.zeros(3 * self.n)
        u[0::3] = T * T * (a0 / 3 + a1 / 6)
        u[1::3] = T * (a0 + a1) / 2
        kf.predict(u=u)
        z, mask = _present(position, self.n)
        self.nis = np.full(self.n, np.nan)
        if mask is not None:
            idx = np.flatnonzero(mask)
            kf.update(z[idx], R=kf.R[np.ix_(idx, idx)], H=kf.H[idx])
            self.nis[idx] = kf.y**2 / np.diag(kf.S)
        return kf.x[0::3].copy(), kf.x[1::3].copy()


class FastTorqueInputEstimator(_TorqueInputBase):
    """The torque-input filter in constant-gain form, per joint with arrays.

    The Kalman gains ``K_k`` (and innovation variances ``S_k``) of the nominal period are
    computed once, at construction, by the covariance recursion from the start covariance
    (:meth:`start`) until they change by less than 1e-12 relative (at most ``max_steps``
    updates), then held at the last: the ``k``-th correcting update after :meth:`start` uses
    ``K_k``. At the nominal period and with every sample this is exactly the Kalman filter
    (:class:`TorqueInputEstimator`; the tests check 1e-9); with measured intervals the state is
    predicted over the measured interval with the nominal gains, and a missing sample is a
    prediction (the gain index does not advance). Per update: a dozen array operations and the
    design model's affine acceleration, a few µs.
    """

    def __init__(
        self,
        resolution: Sequence[float] | FloatArray,
        period: float,
        bias_std: float | Sequence[float],
        model: DesignAcceleration,
        *,
        max_steps: int = 20000,
    ) -> None:
        super().__init__(resolution, period, bias_std, model)
        self._K, self._S = self._gains(max_steps)
        self.reset(np.zeros(self.n))

    def _gains(self, max_steps: int) -> tuple[FloatArray, FloatArray]:
        """``K`` shape (steps, 3, n) and ``S`` shape (steps, n) from the two-point start of the
        nominal period."""
        n, T = self.n, self.period
        p00, p01, p11, pbb, _ = self._p0(np.zeros(n), np.zeros(n), T)
        P = np.zeros((n, 3, 3))
        P[:, 0, 0], P[:, 0, 1], P[:, 1, 0], P[:, 1, 1], P[:, 2, 2] = p00, p01, p01, p11, pbb
        F = _cv3(T)
        Q = _q_bias(T)[None] * self._var[:, None, None]
        Ks, Ss = [], []
        prev = None
        for _ in range(max_steps):
            P = F @ P @ F.T + Q
            S = P[:, 0, 0] + self._r
            K = P[:, :, 0] / S[:, None]  # (n, 3)
            P = P - K[:, :, None] * P[:, None, 0, :]
            P = 0.5 * (P + P.transpose(0, 2, 1))
            Ks.append(K.T.copy())
            Ss.append(S)
            if prev is not None and np.all(np.abs(K - prev) <= 1e-12 * np.abs(K) + 1e-300):
                break
            prev = K
        return np.array(Ks), np.array(Ss)

    @property
    def steady_gain(self) -> FloatArray:
        """The held gain ``[k_θ, k_ω, k_b]`` of each joint, shape (3, n)."""
        return np.array(self._K[-1])

    @property
    def bias(self) -> FloatArray:
        """The acceleration-bias estimate (rad/s²), shape (n,)."""
        return self._X[2].copy()

    def reset(self, position: FloatArray, velocity: FloatArray | None = None) -> None:
        """Start from ``position`` (rad) and ``velocity`` (rad/s, default 0), no bias."""
        X = np.zeros((3, self.n))  # rows θ, ω, b
        X[0] = position
        if velocity is not None:
            X[1] = velocity
        self._X = X
        self._A = np.zeros((2, self.n))  # a₀, a₁ of the interval
        self._k = 0
        self._fresh = True

    def start(self, first: FloatArray, second: FloatArray, dt: float) -> None:
        """Start from two samples ``dt`` apart (rad, s): see the module."""
        *_, vel = self._p0(first, second, dt)
        self.reset(second, vel)

    def _transition(self, T: float) -> tuple[FloatArray, FloatArray]:
        """``F`` (3×3) and the input matrix ``G`` (3×2, of ``[a₀, a₁]``) over ``T`` (s)."""
        if T != self._T:
            self._T = T
            self._F = _cv3(T)
            self._G = np.array([[T * T / 3, T * T / 6], [T / 2, T / 2], [0.0, 0.0]])
        return self._F, self._G

    _T = 0.0

    def update(
        self,
        position: FloatArray | None,
        torque: FloatArray | None = None,
        dt: float | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Predict over ``dt`` (s) with the measured joint ``torque`` (N·m, NaN where missing:
        the last known), then correct with ``position`` (rad, NaN or None where missing).

        In matrix form per joint (``X`` rows θ, ω, b): ``X = F X + G [a₀; a₁]``, then
        ``X += K_k y`` with ``y = z − θ``: a handful of array operations for all joints.
        """
        F, G = self._transition(_interval(dt, self.period))
        X, A = self._X, self._A
        A[1] = self.model(X[0], X[1], self._torque(torque))
        if self._fresh:
            A[0], self._fresh = A[1], False
        X = F @ X + G @ A
        A[0] = A[1]
        if position is None:
            self.nis = np.full(self.n, np.nan)
        else:
            z = np.asarray(position, dtype=float)
            y = z - X[0]
            k = self._k if self._k < len(self._S) else -1
            s = self._S[k]
            if any_nan(y):  # a joint's sample missing: that joint predicted alone
                if np.isnan(y).all():
                    self.nis = np.full(self.n, np.nan)
                    self._X = X
                    return X[0].copy(), X[1].copy()
                self.nis = y * y / s  # NaN where missing
                y = np.where(np.isnan(y), 0.0, y)
            else:
                self.nis = y * y / s
            X = X + self._K[k] * y
            self._k += 1
        self._X = X
        return X[0].copy(), X[1].copy()


class FiniteDifference:
    """``ω_k = (θ_k − θ_{k−1}) / T`` (rad/s) per joint, ``T`` the measured interval where given;
    zero on the first sample and after a gap (of that joint)."""

    def __init__(self, n: int, period: float) -> None:
        self.period = float(period)
        self._prev: FloatArray | None = None
        self.n = n

    def reset(self, position: FloatArray) -> None:
        self._prev = np.array(position, dtype=float)

    def update(self, position: FloatArray | None, dt: float | None = None) -> FloatArray:
        if position is None or self._prev is None:
            self._prev = None if position is None else np.array(position, dtype=float)
            return np.zeros(self.n)
        z = np.array(position, dtype=float)
        v = (z - self._prev) / (self.period if dt is None else dt)
        self._prev = z
        return v if all_finite(v) else np.where(np.isfinite(v), v, 0.0)
