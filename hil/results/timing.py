"""Timing statistics of per-cycle figures (µs): p50, p99, max; a pure function."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["percentiles"]


def percentiles(values: Any) -> dict[str, float | None]:
    """``{p50, p99, max}`` of the finite entries of ``values``; ``None`` entries when empty."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(v, 50)),
        "p99": float(np.percentile(v, 99)),
        "max": float(np.max(v)),
    }
