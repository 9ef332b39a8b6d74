"""The control cycle's quick checks of a joint vector (on its Python floats) agree with numpy's
own on every case: NaN among finite values, infinities of both signs, values whose squares
overflow, zeros, denormals and the empty vector, and random vectors of them."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.base import all_finite, any_nan

CASES = [
    [],
    [0.0],
    [0.0, -0.0, 1.5],
    [np.nan],
    [1.0, np.nan, 2.0],
    [np.inf, -np.inf],
    [np.inf, np.nan],
    [1e200, -1e200, 3.0],
    [1e-200, 5e-324],
    [-np.inf, 0.0],
]


@pytest.mark.parametrize("values", CASES, ids=repr)
def test_the_checks_are_numpys(values: list[float]) -> None:
    a = np.array(values, dtype=float)
    assert any_nan(a) == bool(np.isnan(a).any())
    assert all_finite(a) == bool(np.isfinite(a).all())


def test_random_vectors() -> None:
    rng = np.random.default_rng(7)
    for _ in range(2000):
        a = rng.normal(size=rng.integers(0, 7)) * 10.0 ** rng.integers(-5, 200)
        a[rng.random(a.shape) < 0.1] = rng.choice([np.nan, np.inf, -np.inf])
        assert any_nan(a) == bool(np.isnan(a).any())
        assert all_finite(a) == bool(np.isfinite(a).all())
