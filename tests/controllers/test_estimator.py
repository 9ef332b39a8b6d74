"""Kalman velocity estimator (filterpy) against finite differences on quantised positions."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.estimator import FiniteDifference, KalmanVelocityEstimator
from hil.core.errors import ConfigError


def test_kalman_beats_finite_differences_on_a_quantised_sine() -> None:
    dt, res = 1e-3, 2 * np.pi / 4096
    t = np.arange(3000) * dt
    q = 0.5 * np.sin(2 * np.pi * 1.0 * t)
    v = 0.5 * 2 * np.pi * np.cos(2 * np.pi * 1.0 * t)
    z = np.floor(q / res) * res
    kf = KalmanVelocityEstimator([res], dt, accel_std=25.0)
    fd = FiniteDifference(1, dt)
    kf.reset(z[:1])
    fd.reset(z[:1])
    ekf, efd = [], []
    for k in range(1, len(t)):
        _, vk = kf.update(z[k : k + 1])
        ekf.append(vk[0] - v[k])
        efd.append(fd.update(z[k : k + 1])[0] - v[k])
    rms_kf = np.sqrt(np.mean(np.square(ekf[500:])))
    rms_fd = np.sqrt(np.mean(np.square(efd[500:])))
    assert rms_kf < 0.5 * rms_fd


def test_missing_measurement_is_predicted_through() -> None:
    kf = KalmanVelocityEstimator([1e-4, 1e-4], 1e-3, accel_std=10.0)
    kf.reset(np.zeros(2), np.array([1.0, -2.0]))
    pos, vel = kf.update(None)
    np.testing.assert_allclose(pos, [1e-3, -2e-3])
    np.testing.assert_allclose(vel, [1.0, -2.0])


def test_bad_parameters() -> None:
    with pytest.raises(ConfigError, match="accel_std"):
        KalmanVelocityEstimator([1e-3], 1e-3, accel_std=-1.0)
    with pytest.raises(ConfigError, match="period"):
        KalmanVelocityEstimator([1e-3], 0.0, accel_std=1.0)


def test_closed_form_filter_equals_filterpy() -> None:
    """The loop's own filter gives filterpy's estimates, gaps included."""
    from controllers.estimator import FastKalmanVelocityEstimator

    res = [1e-4, 2e-4, 1e-5]
    ref = KalmanVelocityEstimator(res, 1e-3, [5.0, 50.0, 5000.0])
    fast = FastKalmanVelocityEstimator(res, 1e-3, [5.0, 50.0, 5000.0])
    rng = np.random.default_rng(3)
    z0 = rng.normal(size=3)
    ref.reset(z0)
    fast.reset(z0)
    for k in range(2000):
        z = (
            None
            if k % 97 == 5
            else z0 + np.sin(k * 1e-3 * np.arange(1, 4)) + rng.normal(0, 1e-4, 3)
        )
        pa, va = ref.update(z)
        pb, vb = fast.update(z)
        np.testing.assert_allclose(pb, pa, rtol=0, atol=1e-9)
        np.testing.assert_allclose(vb, va, rtol=1e-9, atol=1e-9)
