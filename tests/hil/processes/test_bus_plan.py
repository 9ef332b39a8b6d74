"""hil.processes.bus_plan: one plan for the emulator, the controller and ``hil check``."""

from __future__ import annotations

import can
import canopen
import pytest

from drives import cob_ids
from drives.client import DriveClient, EncoderClient, Setpoint
from drives.device import Cia402Drive, Cia406Encoder
from drives.nmt import ALL_NODES, NmtCommand, nmt_message, sync_message
from hil.core.errors import ConfigError
from hil.processes.bus_plan import (
    CONSUMER_HEARTBEAT_MS,
    HEARTBEAT_MS,
    MASTER_NODE_ID,
    NODE_HEARTBEAT_MS,
    BusPlan,
    NodeIds,
    node_heartbeat_ms,
)
from hil.transport.bus_timing import frame_bits, schedule_cycle

GYMNAST = BusPlan(NodeIds.for_plant(3, 1), 1e-3)  # three drives, one encoder, 1 kHz


def test_node_ids_from_the_plant_counts() -> None:
    assert NodeIds.for_plant(3, 1) == NodeIds((1, 2, 3), (4,), MASTER_NODE_ID)
    assert NodeIds.for_plant(1, 0) == NodeIds((1,), ())
    assert NodeIds.for_plant(2, 2).all == (1, 2, 3, 4)
    assert NodeIds.for_plant(2, 2).master == 100
    assert vars(NodeIds.for_plant(1, 1)) == {"drives": (1,), "encoders": (2,), "master": 100}


@pytest.mark.parametrize(
    ("drives", "encoders", "master", "match"),
    [
        ((0,), (), 100, r"outside \[1, 127\]"),
        ((1,), (128,), 100, r"outside \[1, 127\]"),
        ((1, 2), (2,), 100, "twice"),
        ((1,), (), 1, "twice"),
    ],
)
def test_node_ids_refuse_bad_ids(
    drives: tuple[int, ...], encoders: tuple[int, ...], master: int, match: str
) -> None:
    with pytest.raises(ConfigError, match=match):
        NodeIds(drives, encoders, master)


def test_heartbeat_stagger_is_unique() -> None:
    assert len(set(NODE_HEARTBEAT_MS)) == len(NODE_HEARTBEAT_MS)
    assert HEARTBEAT_MS not in NODE_HEARTBEAT_MS  # the master's differs from every node's
    periods = [node_heartbeat_ms(k) for k in range(len(NODE_HEARTBEAT_MS))]
    assert len(set(periods)) == len(periods)
    assert node_heartbeat_ms(len(NODE_HEARTBEAT_MS)) == node_heartbeat_ms(0)  # then it repeats
    assert max(HEARTBEAT_MS, *NODE_HEARTBEAT_MS) < CONSUMER_HEARTBEAT_MS


def test_start_up_configuration_follows_the_plan() -> None:
    drives = [GYMNAST.drive_startup(k) for k in range(3)]
    encoder = GYMNAST.encoder_startup(0)
    beats = [c.producer_heartbeat_ms for c in (*drives, encoder)]
    assert beats == list(NODE_HEARTBEAT_MS[:4])
    assert [c.node_id for c in (*drives, encoder)] == [1, 2, 3, 4]
    for c in (*drives, encoder):
        assert c.master_node_id == MASTER_NODE_ID
        assert c.consumer_heartbeat_ms == CONSUMER_HEARTBEAT_MS
        assert c.sync_period_us == 4000  # 4 periods of 1 ms
    assert GYMNAST.heartbeat_every == 100
    assert BusPlan(NodeIds.for_plant(1, 0), 0.3).heartbeat_every == 1


def test_cycle_frames_are_what_the_controller_maps() -> None:
    """COB-IDs and data lengths of the check's cycle = the master-side clients' frames."""
    network = canopen.Network()
    drives = [DriveClient(network, GYMNAST.drive_startup(k)) for k in range(3)]
    encoder = EncoderClient(network, GYMNAST.encoder_startup(0))
    frames = GYMNAST.cycle_frames()
    by_id = {q.frame.arbitration_id: q for q in frames}
    assert len(by_id) == len(frames) == 1 + 2 * 3 + 1
    assert frames[0].frame.arbitration_id == cob_ids.SYNC
    assert frames[0].frame.data == bytes(sync_message().data)
    for c in drives:
        rpdo = c.encode_rpdo(Setpoint(controlword=0x0F, target_torque=0))
        assert by_id[rpdo.arbitration_id].node == "master"
        assert len(by_id[rpdo.arbitration_id].frame.data) == len(rpdo.data) == 4
        (tpdo,) = c.tpdo_cob_ids
        assert by_id[tpdo].node == f"node {c.config.node_id}"
        assert len(by_id[tpdo].frame.data) == c.tpdo_codec(1).size == 8
    (tpdo,) = encoder.tpdo_cob_ids
    assert len(by_id[tpdo].frame.data) == encoder.tpdo_codec(1).size == 4


def test_cycle_frames_are_what_the_emulated_nodes_send() -> None:
    """The emulated drive's and encoder's power-on TPDOs answer a SYNC with the plan's frames."""
    plan = BusPlan(NodeIds.for_plant(1, 1), 1e-3)
    sent: list[tuple[int, int]] = []

    def send(msg: can.Message) -> None:
        sent.append((msg.arbitration_id, len(msg.data)))

    nodes = [
        Cia402Drive(plan.nodes.drives[0], clock=lambda: 0.0, send=send),
        Cia406Encoder(plan.nodes.encoders[0], clock=lambda: 0.0, send=send),
    ]
    for node in nodes:
        node.tick(0.0)  # boot-up
        node.handle(nmt_message(NmtCommand.START, ALL_NODES))
    sent.clear()
    for node in nodes:
        node.handle(sync_message())
    planned = [(q.frame.arbitration_id, len(q.frame.data)) for q in plan.cycle_frames()]
    node_frames = [
        f for f, q in zip(planned, plan.cycle_frames(), strict=True) if q.node != "master"
    ]
    assert [f for f in sent if cob_ids.node_of_tpdo(f[0]) is not None] == node_frames


def test_the_gymnast_cycle_as_hil_check_models_it() -> None:
    sched = schedule_cycle(GYMNAST.cycle_frames(), bitrate=1e6, period=1e-3, worst_case=True)
    hb = frame_bits(GYMNAST.heartbeat_frame(), worst_case=True)
    # ``hil check`` prints 97.0 % for the gymnast: the cycle plus two heartbeats
    assert round(100 * (sched.bus_time + 2 * hb / 1e6) / 1e-3, 1) == 97.0
    assert GYMNAST.heartbeat_frame().arbitration_id == cob_ids.heartbeat(MASTER_NODE_ID)
