"""The lockstep end-of-cycle frame: how a lockstep master learns that a SYNC's burst is complete.

In lockstep the emulator answers each SYNC with one burst (the nodes' TPDOs, heartbeats, EMCYs in
the order the wire model gives them) and ends it with this frame, so that the master never waits
on a wall-clock timeout to learn that a frame was lost (dropped by a fault plan, or sent by a
node that is down). Its data: the number of frames that follow it in the same burst, as a
little-endian ``uint16``: those frames arrived after the master's TPDO deadline of the cycle and
before its next SYNC (in realtime the master would find them queued before that SYNC: late,
missing from the cycle, but a sign that the node is alive).

It is a 29-bit identifier (:data:`END_OF_CYCLE_ID`), outside the whole CANopen 11-bit set, sent
in lockstep only; the bus-load figures, the frames log's drive traffic and the recordings leave
it out (:func:`is_end_of_cycle`). A physical drive never sends it: a master that meets physical
drives runs realtime.
"""

from __future__ import annotations

import struct

import can

__all__ = [
    "END_OF_CYCLE_ID",
    "end_of_cycle",
    "is_end_of_cycle",
    "late_count",
]

#: identifier of the end-of-cycle frame (29-bit, extended)
END_OF_CYCLE_ID = 0x1FFFFEC0
_COUNT = struct.Struct("<H")


def end_of_cycle(late: int) -> can.Message:
    """The end-of-cycle frame, ``late`` frames after it in the burst (0..65535)."""
    return can.Message(arbitration_id=END_OF_CYCLE_ID, data=_COUNT.pack(late), is_extended_id=True)


def is_end_of_cycle(msg: can.Message) -> bool:
    """Whether ``msg`` is an end-of-cycle frame."""
    return msg.arbitration_id == END_OF_CYCLE_ID and msg.is_extended_id


def late_count(msg: can.Message) -> int:
    """The frames that follow an end-of-cycle frame (0 for a frame too short to say)."""
    return _COUNT.unpack_from(msg.data)[0] if len(msg.data) >= 2 else 0
