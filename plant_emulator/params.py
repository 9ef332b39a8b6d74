"""Validation of model parameters, done once at construction (never in the hot loop)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from hil.core.errors import ModelError

if TYPE_CHECKING:  # at run time the import would cycle: mechanisms/__init__ -> ... -> params
    from plant_emulator.mechanisms.base import FloatArray

__all__ = ["check_finite", "check_positive", "check_vector"]


def check_finite(name: str, value: float, *, owner: str) -> float:
    """Return ``value`` as float; raise :class:`ModelError` naming ``owner.name`` if not finite."""
    v = float(value)
    if not np.isfinite(v):
        raise ModelError(f"{owner}: parameter {name} (={value!r}) must be a finite number")
    return v


def check_positive(name: str, value: float, *, owner: str, allow_zero: bool = False) -> float:
    """Return ``value`` as float; raise :class:`ModelError` if not finite and > 0 (or >= 0)."""
    v = check_finite(name, value, owner=owner)
    if v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ModelError(f"{owner}: parameter {name} (={value!r}) must be {bound}")
    return v


def check_vector(
    name: str, values: Sequence[float] | FloatArray, n: int, *, owner: str, allow_zero: bool = False
) -> FloatArray:
    """Return ``values`` as a float array of shape ``(n,)``, every entry finite and positive."""
    arr = np.asarray(values, dtype=float)
    if arr.shape != (n,):
        raise ModelError(f"{owner}: parameter {name} must have {n} values, got shape {arr.shape}")
    for i, v in enumerate(arr):
        check_positive(f"{name}[{i}]", v, owner=owner, allow_zero=allow_zero)
    return arr
