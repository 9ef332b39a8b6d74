"""CiA 301's pre-defined connection set: the default COB-ID of every service of a node.

=========================== =========================== ===========
service                     COB-ID                      direction
=========================== =========================== ===========
NMT module control          0x000                       master -> all
SYNC                        0x080                       producer -> all
EMCY                        0x080 + node id             node -> all
TPDO n (1..4)               0x080 + 0x100 n + node id   node -> all
RPDO n (1..4)               0x100 + 0x100 n + node id   master -> node
SDO server -> client        0x580 + node id             node -> master
SDO client -> server        0x600 + node id             master -> node
heartbeat, boot-up          0x700 + node id             node -> all
=========================== =========================== ===========

Node ids are 1..127. A PDO's COB-ID can be configured to anything (0x1400/0x1800 sub 1); these
are the defaults a node boots with, and the ones the bench's drives and master use. Both sides of
the bus ask this module; nothing else computes a COB-ID.
"""

from __future__ import annotations

__all__ = [
    "MAX_NODE_ID",
    "NMT",
    "SYNC",
    "emcy",
    "heartbeat",
    "node_of_emcy",
    "node_of_heartbeat",
    "node_of_rpdo",
    "node_of_sdo_request",
    "node_of_sdo_response",
    "node_of_tpdo",
    "rpdo",
    "sdo_request",
    "sdo_response",
    "tpdo",
]

#: NMT module control (data: command, node id)
NMT = 0x000
#: SYNC
SYNC = 0x080
_EMCY, _HEARTBEAT, _SDO_TX, _SDO_RX = 0x080, 0x700, 0x580, 0x600
#: node ids are 1..MAX_NODE_ID
MAX_NODE_ID = 127


def emcy(node_id: int) -> int:
    """EMCY of ``node_id``: 0x080 + id."""
    return _EMCY + node_id


def tpdo(node_id: int, number: int = 1) -> int:
    """TPDO ``number`` (1..4) of ``node_id``: 0x080 + 0x100·number + id (0x181 for TPDO1 of 1)."""
    return 0x080 + 0x100 * number + node_id


def rpdo(node_id: int, number: int = 1) -> int:
    """RPDO ``number`` (1..4) of ``node_id``: 0x100 + 0x100·number + id (0x201 for RPDO1 of 1)."""
    return 0x100 + 0x100 * number + node_id


def sdo_response(node_id: int) -> int:
    """SDO server -> client (the node's answers): 0x580 + id."""
    return _SDO_TX + node_id


def sdo_request(node_id: int) -> int:
    """SDO client -> server (the master's requests): 0x600 + id."""
    return _SDO_RX + node_id


def heartbeat(node_id: int) -> int:
    """Heartbeat and boot-up of ``node_id``: 0x700 + id."""
    return _HEARTBEAT + node_id


def _node(cob_id: int, base: int) -> int | None:
    nid = cob_id - base
    return nid if 1 <= nid <= MAX_NODE_ID else None


def node_of_emcy(cob_id: int) -> int | None:
    """The node whose EMCY has ``cob_id`` (0x081..0x0FF), else None."""
    return _node(cob_id, _EMCY)


def node_of_heartbeat(cob_id: int) -> int | None:
    """The node whose heartbeat has ``cob_id`` (0x701..0x77F), else None."""
    return _node(cob_id, _HEARTBEAT)


def node_of_tpdo(cob_id: int, number: int = 1) -> int | None:
    """The node whose TPDO ``number`` has the default ``cob_id``, else None."""
    return _node(cob_id, tpdo(0, number))


def node_of_rpdo(cob_id: int, number: int = 1) -> int | None:
    """The node whose RPDO ``number`` has the default ``cob_id``, else None."""
    return _node(cob_id, rpdo(0, number))


def node_of_sdo_request(cob_id: int) -> int | None:
    """The node an SDO request with ``cob_id`` (0x601..0x67F) goes to, else None."""
    return _node(cob_id, _SDO_RX)


def node_of_sdo_response(cob_id: int) -> int | None:
    """The node an SDO response with ``cob_id`` (0x581..0x5FF) comes from, else None."""
    return _node(cob_id, _SDO_TX)
