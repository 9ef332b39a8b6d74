"""Velocity estimation from quantised encoder positions.

:class:`KalmanVelocityEstimator` runs a filterpy ``KalmanFilter`` over all joints at once, each
joint a constant-velocity model with white-noise acceleration (variance ``σ_a²``, rad²/s⁴):

    x_k = [θ, ω]ᵀ,   x_{k+1} = F x_k + w_k,   F = [[1, T], [0, 1]]
    Q = σ_a² [[T⁴/4, T³/2], [T³/2, T²]]     (filterpy ``Q_discrete_white_noise``)
    z_k = θ + v_k,   R = Δ²/12               (Δ = one encoder increment, rad: quantisation noise)

A missing measurement (a TPDO that did not arrive) is a prediction without update. The joints are
stacked block-diagonally in one filter, so one predict/update pair serves the whole plant per cycle.

:class:`FiniteDifference` is the comparison: ``ω_k = (θ_k − θ_{k−1}) / T``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from hil.core.errors import ConfigError
from plant_emulator.mechanisms.base import FloatArray

__all__ = ["FastKalmanVelocityEstimator", "FiniteDifference", "KalmanVelocityEstimator"]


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
    resolution: Sequence[float] | FloatArray, period: float, accel_std: float | Sequence[float]
) -> tuple[FloatArray, FloatArray]:
    """The filters' arguments, checked: per-joint resolution and σ_a arrays."""
    res = np.asarray(resolution, dtype=float)
    res = _per_joint(res, len(res), "resolution")
    if not (np.isfinite(period) and period > 0):
        raise ConfigError(f"estimator: period (={period!r}) must be > 0")
    return res, _per_joint(accel_std, len(res), "accel_std")


class KalmanVelocityEstimator:
    """Kalman filter estimating joint positions and velocities (filterpy).

    Parameters
    ----------
    resolution : sequence of float, shape (n,)
        One encoder increment of each joint (rad).
    period : float
        Sample period ``T`` (s).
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
        kf = KalmanFilter(dim_x=2 * n, dim_z=n)
        F1 = np.array([[1.0, period], [0.0, 1.0]])
        kf.F = scipy.linalg.block_diag(*([F1] * n))
        kf.Q = scipy.linalg.block_diag(
            *[Q_discrete_white_noise(dim=2, dt=period, var=s**2) for s in sig]
        )
        H = np.zeros((n, 2 * n))
        H[np.arange(n), 2 * np.arange(n)] = 1.0
        kf.H = H
        kf.R = np.diag(res**2 / 12.0)
        self._kf = kf
        self._p0 = np.diag(np.ravel(np.column_stack([res**2, np.full(n, 1.0)])))
        self.reset(np.zeros(n))

    def reset(self, position: FloatArray, velocity: FloatArray | None = None) -> None:
        """Start from ``position`` (rad) and ``velocity`` (rad/s, default 0)."""
        x = np.zeros(2 * self.n)
        x[0::2] = position
        if velocity is not None:
            x[1::2] = velocity
        self._kf.x = x
        self._kf.P = self._p0.copy()

    def update(self, position: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """Predict one period, then correct with the measured ``position`` (rad) if given.

        Returns the estimated ``(position, velocity)``, each shape (n,).
        """
        kf = self._kf
        kf.predict()
        if position is not None:
            kf.update(position)
        return kf.x[0::2].copy(), kf.x[1::2].copy()


class FastKalmanVelocityEstimator:
    """The same filter as :class:`KalmanVelocityEstimator`, written out per joint with arrays.

    Written here, not taken from filterpy, because filterpy costs the control loop too much:
    its ``predict`` + ``update`` of the stacked 8-state gymnast filter takes about 49 µs per
    cycle on this bench's machine (a matrix inverse, a Joseph-form covariance and copies every
    step), against about 19 µs for these closed-form 2×2 updates vectorised over the joints
    (medians, ``python benchmarks/bench_estimator.py``): 30 µs of a 1 ms lockstep cycle. The
    tests check both give the same estimates to 1e-9 on the same measurements; filterpy stays
    the reference and ``backend = "filterpy"`` selects it.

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
        var = sig**2
        T = float(period)
        self.n, self.period, self.resolution = n, T, res
        self._q00, self._q01, self._q11 = var * T**4 / 4, var * T**3 / 2, var * T**2
        self._r = res**2 / 12.0
        self._p00_0 = res**2
        self.reset(np.zeros(n))

    def reset(self, position: FloatArray, velocity: FloatArray | None = None) -> None:
        self._th = np.array(position, dtype=float)
        self._om = np.zeros(self.n) if velocity is None else np.array(velocity, dtype=float)
        self._p00 = self._p00_0.copy()
        self._p01 = np.zeros(self.n)
        self._p11 = np.ones(self.n)

    def update(self, position: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """Predict one period, then correct with ``position`` (rad) if given."""
        T = self.period
        p00, p01, p11 = self._p00, self._p01, self._p11
        self._th = self._th + T * self._om
        p00 = p00 + 2 * T * p01 + T * T * p11 + self._q00
        p01 = p01 + T * p11 + self._q01
        p11 = p11 + self._q11
        if position is not None:
            s = p00 + self._r
            k0 = p00 / s
            k1 = p01 / s
            y = np.asarray(position, dtype=float) - self._th
            self._th = self._th + k0 * y
            self._om = self._om + k1 * y
            p11 = p11 - k1 * p01
            p01 = p01 * (1 - k0)
            p00 = p00 * (1 - k0)
        self._p00, self._p01, self._p11 = p00, p01, p11
        return self._th.copy(), self._om.copy()


class FiniteDifference:
    """``ω_k = (θ_k − θ_{k−1}) / T`` (rad/s); zero on the first sample and after a gap."""

    def __init__(self, n: int, period: float) -> None:
        self.period = float(period)
        self._prev: FloatArray | None = None
        self.n = n

    def reset(self, position: FloatArray) -> None:
        self._prev = np.array(position, dtype=float)

    def update(self, position: FloatArray | None) -> FloatArray:
        if position is None or self._prev is None:
            self._prev = None if position is None else np.array(position, dtype=float)
            return np.zeros(self.n)
        v = (position - self._prev) / self.period
        self._prev = np.array(position, dtype=float)
        return v
