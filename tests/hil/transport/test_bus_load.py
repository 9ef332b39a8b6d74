"""``wire_bits``, the lockstep wire model's frame length, is the bus timing model's
``frame_bits`` of a classical data frame, computed another way (tables, integers), and so is its
compiled twin ``fast_wire_bits`` (bit by bit, by numba): the three must agree on frames of every
shape."""

from __future__ import annotations

import random

import pytest

from hil.transport.bus_load import wire_bits
from hil.transport.bus_timing import Frame, frame_bits
from hil.transport.wire_bits_jit import HAVE_NUMBA, fast_wire_bits


def _frames(seed: int, n: int) -> list[tuple[int, bytes, bool]]:
    """Random classical data frames: both identifier formats, 0..8 bytes, a third of them of
    all-0 or all-1 bytes (the longest runs, the most stuff bits), identifiers at their ends."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        ext = rng.random() < 0.4
        top = (1 << 29) - 1 if ext else 0x7FF
        can_id = rng.choice([0, top, rng.randrange(top + 1), rng.randrange(top + 1)])
        size = rng.randrange(9)
        if rng.random() < 0.33:
            data = bytes(rng.choice([0x00, 0xFF]) for _ in range(size))
        else:
            data = bytes(rng.randrange(256) for _ in range(size))
        out.append((can_id, data, ext))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_wire_bits_is_the_timing_models_frame_bits(seed: int) -> None:
    frames = _frames(seed, 2500)
    fast = [wire_bits.__wrapped__(i, d, e) for i, d, e in frames]
    model = [frame_bits(Frame(i, d, is_extended_id=e)) for i, d, e in frames]
    assert fast == model
    assert len(set(model)) > 20  # the frames cover many lengths (stuffing from none to many)


@pytest.mark.parametrize("seed", range(4, 8))
def test_the_compiled_count_is_the_timing_models_frame_bits(seed: int) -> None:
    assert HAVE_NUMBA  # a dependency: without it the name is wire_bits, and this proves nothing
    frames = _frames(seed, 2500)
    compiled = [fast_wire_bits(i, d, e) for i, d, e in frames]
    model = [frame_bits(Frame(i, d, is_extended_id=e)) for i, d, e in frames]
    assert compiled == model
    assert len(set(model)) > 20
