"""The master's watch over its nodes, fed frames and cycles by hand (the bus tests are in
tests/hil/processes/test_controller_watch.py)."""

from __future__ import annotations

import pytest

from drives import cob_ids
from drives.watch import NodeWatch

PERIOD = 1e-3


def _watch(max_missing: int = 3) -> NodeWatch:
    w = NodeWatch((1, 2), (3,), {1: 0.15, 2: 0.15, 3: 0.15}, max_missing)
    w.start(0.0)
    return w


def _alive(w: NodeWatch, k: int, nodes: tuple[int, ...] = (1, 2, 3), sw: int = 0x0627) -> list:
    """Cycle k with heartbeats of every node (every 100 cycles) and TPDOs of ``nodes``."""
    out = []
    if k % 100 == 0:
        for n in (1, 2, 3):
            out += w.frame(cob_ids.heartbeat(n), b"\x05", k, k * PERIOD)
    return out + w.cycle_end(k, k * PERIOD, nodes, {n: sw for n in (1, 2) if n in nodes})


def test_a_healthy_run_has_no_incident() -> None:
    w = _watch()
    for k in range(1000):
        assert _alive(w, k) == []
    assert w.frame(cob_ids.emcy(1), bytes(8), 999, 0.999) == []  # 0x0000: error reset
    assert len(w.emcy) == 1
    assert w.incidents == []


def test_missing_tpdos_past_the_tolerance_once_until_they_return() -> None:
    w = _watch(max_missing=3)
    for k in range(3):
        assert _alive(w, k, (1, 3)) == []  # 3 cycles without node 2: tolerated
    (inc,) = _alive(w, 3, (1, 3))
    assert (inc.cause, inc.node, inc.cycle) == ("missing_tpdo", 2, 3)
    assert w.lost(2)
    assert _alive(w, 4, (1, 3)) == []  # the same condition: no second incident
    assert _alive(w, 5) == []  # back
    assert not w.lost(2)
    for k in range(6, 9):
        assert _alive(w, k, (1, 3)) == []
    assert [i.cause for i in _alive(w, 9, (1, 3))] == ["missing_tpdo"]


def test_heartbeat_lost_after_the_consumer_time() -> None:
    w = _watch()
    found = []
    for k in range(1, 400):
        found += w.cycle_end(k, k * PERIOD, (1, 2, 3), {1: 0x0627, 2: 0x0627})
        if k % 100 == 0:  # nodes 1 and 3 keep beating, node 2 is silent
            w.frame(cob_ids.heartbeat(1), b"\x05", k, k * PERIOD)
            w.frame(cob_ids.heartbeat(3), b"\x05", k, k * PERIOD)
    (inc,) = found
    assert (inc.cause, inc.node, inc.cycle) == ("nmt", 2, 151)
    assert "consumer time" in inc.text


@pytest.mark.parametrize(
    ("cob", "data", "cause", "code"),
    [
        (cob_ids.emcy(2), b"\x10\x23\x03\x00\x00\x00\x00\x00", "emcy", 0x2310),
        (cob_ids.heartbeat(3), b"\x04", "nmt", 0x04),
        (cob_ids.heartbeat(1), b"\x00", "bootup", 0x00),
    ],
)
def test_frames_that_are_incidents(cob: int, data: bytes, cause: str, code: int) -> None:
    w = _watch()
    (inc,) = w.frame(cob, data, 7, 0.007)
    assert (inc.cause, inc.code, inc.cycle) == (cause, code, 7)
    assert w.changed


def test_statusword_not_enabled_and_malformed_frames() -> None:
    w = _watch()
    found = _alive(w, 1, sw=0x0608)  # FAULT on both drives
    assert [(i.cause, i.node, i.code) for i in found] == [
        ("statusword", 1, 0x0608),
        ("statusword", 2, 0x0608),
    ]
    assert "FAULT" in found[0].text
    assert _alive(w, 2, sw=0x0608) == []  # the same condition
    assert [s["cia402"] for s in w.node_states if "cia402" in s] == ["FAULT", "FAULT"]
    for k in range(20):
        w.malformed_frame(cob_ids.tpdo(1), b"\x01", k, k * PERIOD)
    d = w.as_dict()
    assert d["malformed_frames"]["count"] == 20
    assert len(d["malformed_frames"]["first"]) == 10


def test_duplicate_id_after_enough_cycles_in_a_row() -> None:
    w = NodeWatch((1,), (), {1: 0.15}, 3, duplicate_cycles=3)
    w.start(0.0)
    for k in range(10):  # a node catching up: twice in single cycles only
        if k % 2 == 0:
            w.duplicate(1, cob_ids.tpdo(1))
        assert w.cycle_end(k, k * PERIOD, (1,), {1: 0x0627}) == []
    found = []
    for k in range(10, 13):
        w.duplicate(1, cob_ids.tpdo(1))
        found += w.cycle_end(k, k * PERIOD, (1,), {1: 0x0627})
    (dup,) = found
    assert (dup.cause, dup.cycle) == ("duplicate_id", 12)
    assert "0x181" in dup.text


def test_a_recovered_node_gives_each_of_its_incidents_a_recovered_entry() -> None:
    """A drive faults (EMCY, then its statusword), node 2 loses a TPDO meanwhile; node 1 is back
    at 0.05 s: its two incidents from the recovery's first on get their entries, node 2's none,
    and the incidents stay."""
    w = _watch(max_missing=0)
    for k in range(10):
        _alive(w, k)
    first = len(w.incidents)
    assert w.frame(cob_ids.emcy(1), b"\x10\x23\x03\x00\x00\x00\x00\x00", 10, 0.010)
    assert w.cycle_end(10, 0.010, (1, 2, 3), {1: 0x0608, 2: 0x0627})  # node 1: FAULT
    assert w.cycle_end(11, 0.011, (1, 3), {1: 0x0608})  # node 2's TPDO missing
    assert [i.cause for i in w.incidents] == ["emcy", "statusword", "missing_tpdo"]
    entries = w.recovered_node(1, first, 50, 0.050)
    assert [(e["incident"], e["cause"]) for e in entries] == [(0, "emcy"), (1, "statusword")]
    assert [e["after_s"] for e in entries] == pytest.approx([0.040, 0.040])
    assert w.as_dict()["recovered"] == entries
    assert len(w.as_dict()["incidents"]) == 3


def test_an_nmt_state_confirmed_outside_the_loop() -> None:
    """A boot-up, then the master's reconfiguration confirms OPERATIONAL: the watch knows the
    node operational and heard, no heartbeat overdue after the boot-up's silence."""
    w = _watch()
    assert [i.cause for i in w.frame(cob_ids.heartbeat(1), b"\x00", 5, 0.005)] == ["bootup"]
    assert w.nmt_state(1) == 0
    w.confirmed(1, 0x05, 0.006)
    assert w.nmt_state(1) == 0x05
    assert w.node_states[-1] == {"t_s": 0.006, "node": 1, "nmt": "OPERATIONAL"}
