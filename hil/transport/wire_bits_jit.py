""":func:`~hil.transport.bus_load.wire_bits` compiled: the lockstep wire model's per-frame cost.

Why: the lockstep emulator times every frame of every cycle on the wire (its TPDOs after the
SYNC, the master's RPDOs: :mod:`hil.processes.lockstep_wire`), on the cycle's critical path, and
the TPDOs' data change each cycle, so a cache by content misses. In Python (integers and two
tables) one 8-byte frame costs about 3.5 µs, some 25 µs of a gymnast cycle's 7 frames; compiled
by numba the call costs about 0.5 µs, most of it the call itself. ``benchmarks/bench_wire_bits.py``
prints the three side by side; the tests compare this one with the bus timing model's
``frame_bits`` on frames of every shape (as they compare ``wire_bits``).

It walks the frame bit by bit as the bus timing model does (SOF to the CRC's last bit through the
CRC-15 register and the stuffing rule; CRC delimiter, ACK, EOF and the interframe space after it,
never stuffed), on 64-bit integers: numba has no integers of arbitrary length, so the identifier
fields, the DLC and the data are taken field by field, not as one number. Without numba (it is a
dependency; should it be missing) the name is ``wire_bits`` itself.
"""

from __future__ import annotations

from collections.abc import Callable

from hil.transport.bus_load import CLASSIC_TAIL_BITS, wire_bits
from hil.transport.bus_timing import CRC15_POLYNOMIAL

__all__ = ["HAVE_NUMBA", "fast_wire_bits"]

#: numba freezes ``CLASSIC_TAIL_BITS`` (never stuffed: CRC delimiter, ACK, EOF, interframe
#: space) and ``CRC15_POLYNOMIAL`` into its cached code, which it compiles again only when this
#: file changes (both are the CAN standard's)

try:  # numba is a dependency; should it be missing, the Python function serves
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False


def _bits(arbitration_id: int, data: bytes, extended: bool) -> int:  # pragma: no cover (jit)
    crc = 0
    last = -1  # the last bit sent, and how many equal bits end with it
    run = 0
    stuffed = 0
    n_data = len(data)
    # the fields from SOF to the DLC as (value, width), most significant bit first
    if extended:
        fields = (
            (0, 1),  # SOF
            (arbitration_id >> 18, 11),  # base identifier
            (3, 2),  # SRR, IDE (recessive)
            (arbitration_id & 0x3FFFF, 18),  # identifier extension
            (0, 3),  # RTR, r1, r0
            (n_data, 4),  # DLC
        )
    else:
        fields = (
            (0, 1),  # SOF
            (arbitration_id, 11),
            (0, 3),  # RTR, IDE, r0
            (n_data, 4),  # DLC
            (0, 0),
            (0, 0),
        )
    n = 0
    for f in range(6 + n_data):
        if f < 6:
            value, width = fields[f]
        else:
            value, width = data[f - 6], 8
        for i in range(width - 1, -1, -1):
            bit = (value >> i) & 1
            feedback = bit ^ ((crc >> 14) & 1)
            crc = (crc << 1) & 0x7FFF
            if feedback:
                crc ^= CRC15_POLYNOMIAL
            run = run + 1 if bit == last else 1
            last = bit
            if run == 5:  # a stuff bit of the other value, which starts a run of its own
                stuffed += 1
                last, run = 1 - bit, 1
            n += 1
    for i in range(14, -1, -1):  # the CRC's 15 bits, stuffed too
        bit = (crc >> i) & 1
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:
            stuffed += 1
            last, run = 1 - bit, 1
    return n + 15 + stuffed + CLASSIC_TAIL_BITS


fast_wire_bits: Callable[[int, bytes, bool], int] = (
    njit(cache=True)(_bits) if HAVE_NUMBA else wire_bits
)
