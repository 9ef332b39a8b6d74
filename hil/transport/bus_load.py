"""Bus load per SYNC cycle from the frames actually exchanged, by the bus timing model.

The emulator counts each cycle's frames (identifier, data, 29-bit flag) as the cycle closes, and
its lockstep wire model times every frame by :func:`wire_bits` (or its compiled twin,
:mod:`hil.transport.wire_bits_jit`); the report does the same from the frames log, where every
node's frames are. Frame lengths are cached by content: a bench's frames repeat.

The transport knows no protocol: where a stream is split into SYNC cycles, the caller names the
SYNC's COB-ID (``drives.cob_ids.SYNC`` on this bench).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import lru_cache

import can

from hil.transport.bus_timing import CRC15_POLYNOMIAL, INTERFRAME_SPACE_BITS

__all__ = ["CycleLoad", "cycle_bits", "cycle_load", "frames_by_cycle", "wire_bits"]


@dataclass(frozen=True)
class CycleLoad:
    """One SYNC cycle: frame count, bits on the wire, load of the period (%), whether it fits."""

    frames: int
    bits: int
    load_pct: float
    fits: bool


def _crc15_bits(v: int, k: int) -> int:
    """The CRC-15 register after the ``k`` input bits of ``v`` (most significant first) from 0."""
    crc = 0
    for i in range(k - 1, -1, -1):
        feedback = ((v >> i) & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= CRC15_POLYNOMIAL
    return crc


def _crc15_table() -> tuple[int, ...]:
    """The CRC-15 register after the 8 input bits of ``x`` from 0, for every byte ``x``: the
    register after a byte ``b`` from ``c`` is then ``(c << 8) & 0x7FFF ^ table[(c >> 7) & 0xFF ^
    b]`` (the CRC is linear)."""
    return tuple(_crc15_bits(x, 8) for x in range(256))


#: bit stuffing as a state machine: the state is the last bit sent and how many equal bits end
#: with it (1..4; 5 sends a stuff bit, which starts a run of 1 of the other value), numbered
#: ``4 * bit + run - 1``, and ``_STUFF_START`` before the first bit
_STUFF_START = 8


def _stuff_bit(state: int, bit: int) -> tuple[int, int]:
    """(next state, stuff bits sent) after ``bit`` (as :func:`~hil.transport.bus_timing.stuff`)."""
    last, run = (-1, 0) if state == _STUFF_START else (state >> 2, (state & 3) + 1)
    run = run + 1 if bit == last else 1
    if run == 5:
        return 4 * (1 - bit), 1
    return 4 * bit + run - 1, 0


def _stuff_bits(state: int, v: int, k: int) -> tuple[int, int]:
    """(state, stuff bits sent) after the ``k`` bits of ``v`` (most significant first)."""
    count = 0
    for i in range(k - 1, -1, -1):
        state, c = _stuff_bit(state, (v >> i) & 1)
        count += c
    return state, count


def _stuff_table() -> tuple[int, ...]:
    """Per state and byte: the state after the byte's 8 bits | the stuff bits they cost << 4."""
    out = []
    for state in range(_STUFF_START + 1):
        for x in range(256):
            st, count = _stuff_bits(state, x, 8)
            out.append(st | count << 4)
    return tuple(out)


#: the bits before the last whole bytes (``k`` < 8 of them, value ``v``), which the byte-wise
#: update cannot take: ``_CRC15_LEAD[k][v]``, the register after them from 0, and
#: ``_STUFF_LEAD[k][v]``, (state, stuff bits) after them from the start
_CRC15_LEAD = tuple(tuple(_crc15_bits(v, k) for v in range(1 << k)) for k in range(8))
_STUFF_LEAD = tuple(tuple(_stuff_bits(_STUFF_START, v, k) for v in range(1 << k)) for k in range(8))
_CRC15_TABLE = _crc15_table()
_STUFF_TABLE = _stuff_table()
#: CRC delimiter, ACK slot and delimiter, EOF, and the interframe space: never stuffed
CLASSIC_TAIL_BITS = 1 + 1 + 1 + 7 + INTERFRAME_SPACE_BITS


@lru_cache(maxsize=65536)
def wire_bits(arbitration_id: int, data: bytes, extended: bool) -> int:
    """Exact bits of a classic CAN data frame on the wire (stuffing from its bits, IFS included).

    What :func:`hil.transport.bus_timing.frame_bits` gives for it (tests compare the two on
    frames of every shape), computed byte by byte on integers through two tables (the CRC's and
    the stuffing's state machine) rather than on lists of bits: the lockstep emulator times
    every frame of every cycle by it (its TPDOs' data change each cycle, so the cache misses),
    and the list-based model was 12 % of the emulator's time in a 10 s gymnast run (py-spy);
    ``benchmarks/bench_wire_bits.py`` prints the two costs side by side."""
    n_data = len(data)
    # SOF, identifier (base 11, then SRR IDE and the 18 extension bits), RTR, IDE/r1, r0, DLC
    if extended:
        header = (arbitration_id >> 18) << 27 | 0b11 << 25 | (arbitration_id & 0x3FFFF) << 7
        n = 39 + 8 * n_data
    else:
        header = arbitration_id << 7
        n = 19 + 8 * n_data
    message = (header | n_data) << (8 * n_data) | int.from_bytes(data, "big")
    # CRC-15: the bits before the last whole bytes through a table of their own, then byte by
    # byte (the lead bits one by one in Python were a third of the time: 5.0 us a frame)
    lead = n % 8
    crc = _CRC15_LEAD[lead][message >> (n - lead)]
    crc_table = _CRC15_TABLE
    for byte in (message & ((1 << (n - lead)) - 1)).to_bytes((n - lead) // 8, "big"):
        crc = ((crc << 8) & 0x7FFF) ^ crc_table[((crc >> 7) & 0xFF) ^ byte]
    # bit stuffing from SOF to the CRC's last bit, likewise
    region, m = message << 15 | crc, n + 15
    lead = m % 8
    state, stuffed = _STUFF_LEAD[lead][region >> (m - lead)]
    stuff_table = _STUFF_TABLE
    for byte in (region & ((1 << (m - lead)) - 1)).to_bytes((m - lead) // 8, "big"):
        entry = stuff_table[state << 8 | byte]
        state = entry & 15
        stuffed += entry >> 4
    return n + 15 + stuffed + CLASSIC_TAIL_BITS


def cycle_load(frames: int, bits: int, *, bitrate: float, period: float) -> CycleLoad:
    """The load of one cycle of ``frames`` frames and ``bits`` bits on the wire."""
    t = bits / bitrate
    return CycleLoad(frames, bits, 100.0 * t / period, t <= period)


def cycle_bits(
    frames: Iterable[tuple[int, bytes, bool]],
    bits_of: Callable[[int, bytes, bool], int] = wire_bits,
) -> int:
    """The wire bits of one cycle's frames, given as ``(id, data, extended)`` (counted as each
    cycle closes: the emulator's wire account and a frames log's, no frame kept past its
    cycle), by ``bits_of`` (:func:`wire_bits`, or its compiled twin)."""
    return sum(bits_of(i, d, e) for i, d, e in frames)


def frames_by_cycle(
    messages: Iterable[can.Message], *, sync_id: int
) -> list[list[tuple[int, bytes, bool]]]:
    """Split a frame stream into SYNC cycles.

    Parameters
    ----------
    messages : iterable of can.Message
        The frames in bus order.
    sync_id : int
        The 11-bit COB-ID of SYNC (``drives.cob_ids.SYNC``).

    Returns
    -------
    list of list of (int, bytes, bool)
        Each cycle's frames as ``(id, data, extended)``, starting with its SYNC and ending before
        the next; frames before the first SYNC (start-up) and after the last SYNC cycle
        (shutdown, no period to fit in) are dropped, and so are error and remote frames.
    """
    cycles: list[list[tuple[int, bytes, bool]]] = []
    for m in messages:
        if m.is_error_frame or m.is_remote_frame:
            continue
        key = (m.arbitration_id, bytes(m.data), m.is_extended_id)
        if m.arbitration_id == sync_id and not m.is_extended_id:
            cycles.append([key])
        elif cycles:
            cycles[-1].append(key)
    return cycles[:-1]
