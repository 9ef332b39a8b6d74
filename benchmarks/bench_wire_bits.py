"""What timing one frame costs the lockstep wire model: ``hil.transport.bus_load.wire_bits``
(tables and integers) and its compiled twin ``hil.transport.wire_bits_jit.fast_wire_bits`` (what
the wire model uses where the plant runs compiled) against the bus timing model's ``frame_bits``
(lists of bits), which both equal (tests/hil/transport/test_bus_load.py), side by side.

Run: ``.venv/bin/python benchmarks/bench_wire_bits.py`` (a few seconds). Prints, for an 8-byte
TPDO, a SYNC and an 8-byte extended frame, the median µs per call of each (uncached) and the
ratios to ``frame_bits``.
"""

from __future__ import annotations

import statistics
import timeit

from hil.transport.bus_load import wire_bits
from hil.transport.bus_timing import Frame, frame_bits
from hil.transport.wire_bits_jit import fast_wire_bits

FRAMES = {
    "TPDO 0x181, 8 bytes": (0x181, bytes([0x37, 0x12, 0x00, 0x00, 0xFE, 0xFF, 0x10, 0x02]), False),
    "SYNC 0x080": (0x080, b"", False),
    "extended, 8 bytes": (0x18FF0102, bytes(range(8)), True),
}
NUMBER = 2000
REPEAT = 9


def _median_us(func: object) -> float:
    runs = timeit.repeat(func, number=NUMBER, repeat=REPEAT)  # type: ignore[arg-type]
    return statistics.median(runs) / NUMBER * 1e6


def main() -> None:
    fast = wire_bits.__wrapped__  # the computation, not the cache
    print(
        f"{'frame':24} {'frame_bits µs':>14} {'wire_bits µs':>13} {'ratio':>6}"
        f" {'compiled µs':>12} {'ratio':>6}"
    )
    for name, (can_id, data, ext) in FRAMES.items():
        bits = frame_bits(Frame(can_id, data, is_extended_id=ext))
        assert fast(can_id, data, ext) == bits == fast_wire_bits(can_id, data, ext)
        ref = _median_us(lambda: frame_bits(Frame(can_id, data, is_extended_id=ext)))  # noqa: B023
        new = _median_us(lambda: fast(can_id, data, ext))  # noqa: B023
        jit = _median_us(lambda: fast_wire_bits(can_id, data, ext))  # noqa: B023
        print(f"{name:24} {ref:14.2f} {new:13.2f} {ref / new:5.1f}x {jit:12.2f} {ref / jit:5.1f}x")


if __name__ == "__main__":
    main()
