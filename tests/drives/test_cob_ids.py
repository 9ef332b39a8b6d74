"""drives.cob_ids: CiA 301's pre-defined connection set, against the standard's table."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from drives import cob_ids

# CiA 301 table 70 (pre-defined connection set), for the lowest and the highest node id
TABLE = {
    1: {
        "emcy": 0x081,
        "tpdo": (0x181, 0x281, 0x381, 0x481),
        "rpdo": (0x201, 0x301, 0x401, 0x501),
        "sdo_response": 0x581,
        "sdo_request": 0x601,
        "heartbeat": 0x701,
    },
    127: {
        "emcy": 0x0FF,
        "tpdo": (0x1FF, 0x2FF, 0x3FF, 0x4FF),
        "rpdo": (0x27F, 0x37F, 0x47F, 0x57F),
        "sdo_response": 0x5FF,
        "sdo_request": 0x67F,
        "heartbeat": 0x77F,
    },
}


def test_broadcast_services() -> None:
    assert cob_ids.NMT == 0x000
    assert cob_ids.SYNC == 0x080
    assert cob_ids.MAX_NODE_ID == 127


@pytest.mark.parametrize("node", sorted(TABLE))
def test_services_of_a_node(node: int) -> None:
    row = TABLE[node]
    assert cob_ids.emcy(node) == row["emcy"]
    assert cob_ids.heartbeat(node) == row["heartbeat"]
    assert cob_ids.sdo_response(node) == row["sdo_response"]
    assert cob_ids.sdo_request(node) == row["sdo_request"]
    assert tuple(cob_ids.tpdo(node, n) for n in (1, 2, 3, 4)) == row["tpdo"]
    assert tuple(cob_ids.rpdo(node, n) for n in (1, 2, 3, 4)) == row["rpdo"]
    assert cob_ids.tpdo(node) == row["tpdo"][0]  # PDO 1 by default
    assert cob_ids.rpdo(node) == row["rpdo"][0]


@pytest.mark.parametrize("node", [1, 2, 64, 126, 127])
def test_node_of_inverts_each_service(node: int) -> None:
    assert cob_ids.node_of_emcy(cob_ids.emcy(node)) == node
    assert cob_ids.node_of_heartbeat(cob_ids.heartbeat(node)) == node
    assert cob_ids.node_of_sdo_request(cob_ids.sdo_request(node)) == node
    assert cob_ids.node_of_sdo_response(cob_ids.sdo_response(node)) == node
    for n in (1, 2, 3, 4):
        assert cob_ids.node_of_tpdo(cob_ids.tpdo(node, n), n) == node
        assert cob_ids.node_of_rpdo(cob_ids.rpdo(node, n), n) == node


@pytest.mark.parametrize(
    ("node_of", "outside"),
    [
        (cob_ids.node_of_emcy, (cob_ids.SYNC, 0x100, 0x07F)),  # SYNC is 0x080 + 0: no EMCY
        (cob_ids.node_of_heartbeat, (0x700, 0x780, 0x6FF)),
        (cob_ids.node_of_sdo_request, (0x600, 0x680)),
        (cob_ids.node_of_sdo_response, (0x580, 0x600)),
        (cob_ids.node_of_tpdo, (0x180, 0x200, 0x201)),  # 0x201 is RPDO1 of node 1
        (cob_ids.node_of_rpdo, (0x200, 0x280, 0x181)),
    ],
)
def test_node_of_is_none_outside_1_to_127(
    node_of: Callable[[int], int | None], outside: tuple[int, ...]
) -> None:
    for cob in outside:
        assert node_of(cob) is None, hex(cob)


def test_pdo_number_selects_the_range() -> None:
    assert cob_ids.node_of_tpdo(0x281) is None  # TPDO2 of node 1 is no TPDO1
    assert cob_ids.node_of_tpdo(0x281, 2) == 1
    assert cob_ids.node_of_rpdo(0x301) is None
    assert cob_ids.node_of_rpdo(0x301, 2) == 1
