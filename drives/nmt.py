"""CiA 301 network management: states, commands and the frames of the network services.

Shared by both sides. The frames a master produces are built here: NMT module control
(:func:`nmt_message`), its heartbeat (:func:`heartbeat_message`) and SYNC (:func:`sync_message`);
their COB-IDs come from :mod:`drives.cob_ids`.
"""

from __future__ import annotations

from enum import IntEnum

import can

from drives import cob_ids

__all__ = [
    "ALL_NODES",
    "BOOTUP_STATE",
    "NMT_COB_ID",
    "NmtCommand",
    "NmtState",
    "heartbeat_cob_id",
    "heartbeat_message",
    "nmt_message",
    "sync_accepted",
    "sync_message",
]

#: COB-ID of NMT module control (master -> slaves): data ``[command, node_id]``, node 0 = all.
NMT_COB_ID = cob_ids.NMT
#: Heartbeat state byte of the boot-up message.
BOOTUP_STATE = 0x00
#: The node id of NMT module control that addresses every node.
ALL_NODES = 0


class NmtState(IntEnum):
    """NMT states as the heartbeat reports them (CiA 301 table 51)."""

    INITIALISING = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class NmtCommand(IntEnum):
    """NMT module control command specifiers (CiA 301 7.2.8.3.1)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


def heartbeat_cob_id(node_id: int) -> int:
    """COB-ID of the heartbeat (and boot-up) of ``node_id``: 0x700 + id."""
    return cob_ids.heartbeat(node_id)


def nmt_message(command: NmtCommand, node_id: int) -> can.Message:
    """The NMT frame ``000#<command><node_id>`` (:data:`ALL_NODES`, 0, addresses every node)."""
    return can.Message(
        arbitration_id=NMT_COB_ID, data=bytes((command, node_id)), is_extended_id=False
    )


def heartbeat_message(node_id: int, state: NmtState, timestamp: float = 0.0) -> can.Message:
    """A heartbeat frame ``7xx#<state>`` (a master producing its own heartbeat uses this)."""
    return can.Message(
        arbitration_id=heartbeat_cob_id(node_id),
        data=bytes((state,)),
        is_extended_id=False,
        timestamp=timestamp,
    )


def sync_message() -> can.Message:
    """The SYNC frame ``080#`` (no data: the bench's SYNC has no counter, 0x1019 = 0)."""
    return can.Message(arbitration_id=cob_ids.SYNC, data=b"", is_extended_id=False)


def sync_accepted(data: bytes | bytearray) -> bool:
    """Whether a node consumes a SYNC with this data: none (0x1019 = 0, no counter); any other
    length is EMCY 0x8240 and the SYNC is ignored (nothing samples, nothing moves)."""
    return len(data) == 0
