"""Bus load per SYNC cycle from the frames actually exchanged, by the bus timing model.

Used off the hot path: the emulator keeps each cycle's frames (identifier, data, 29-bit flag) and
measures them at the end of a run; the report does the same from the frames log, where every
node's frames are. Frame lengths are cached by content: a bench's frames repeat.

The transport knows no protocol: where a stream is split into SYNC cycles, the caller names the
SYNC's COB-ID (``drives.cob_ids.SYNC`` on this bench).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import can

from hil.transport.bus_timing import Frame, frame_bits

__all__ = ["CycleLoad", "cycle_load", "cycle_loads", "frames_by_cycle", "wire_bits"]


@dataclass(frozen=True)
class CycleLoad:
    """One SYNC cycle: frame count, bits on the wire, load of the period (%), whether it fits."""

    frames: int
    bits: int
    load_pct: float
    fits: bool


@lru_cache(maxsize=65536)
def wire_bits(arbitration_id: int, data: bytes, extended: bool) -> int:
    """Exact bits of a classic CAN data frame on the wire (stuffing from its bits, IFS included)."""
    return frame_bits(Frame(arbitration_id, data, is_extended_id=extended))


def cycle_load(frames: int, bits: int, *, bitrate: float, period: float) -> CycleLoad:
    """The load of one cycle of ``frames`` frames and ``bits`` bits on the wire."""
    t = bits / bitrate
    return CycleLoad(frames, bits, 100.0 * t / period, t <= period)


def cycle_loads(
    cycles: Iterable[Sequence[tuple[int, bytes, bool]]], *, bitrate: float, period: float
) -> list[CycleLoad]:
    """Load of each cycle, given its frames as ``(id, data, extended)``."""
    return [
        cycle_load(
            len(frames),
            sum(wire_bits(i, d, e) for i, d, e in frames),
            bitrate=bitrate,
            period=period,
        )
        for frames in cycles
    ]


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
