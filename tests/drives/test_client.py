"""The master-side client: configuration checks, cyclic codecs, and bring-up of the emulated nodes
end to end (client on canopen's Network at one end of the bus, the nodes at the other)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import can
import canopen
import pytest

from drives import cob_ids
from drives.cia402 import Cia402State, OperationMode, controlword_toward
from drives.client import (
    DriveClient,
    DriveStartup,
    EncoderClient,
    EncoderStartup,
    Feedback,
    Identity,
    PdoConfig,
    Setpoint,
    reenable_controlword,
)
from drives.device import Cia402Drive, Cia406Encoder
from drives.nmt import NmtState
from drives.process_image import Actuals, EncoderActuals
from hil.core.errors import BusTimeoutError, ConfigError, ProtocolError
from hil.testing import eds_without

DRIVE = 5
ENCODER = 9
MASTER = 1


# ------------------------------------------------------------- configuration
def test_pdo_config_checks() -> None:
    with pytest.raises(ConfigError, match="unknown PDO signal 'torque'"):
        PdoConfig(("controlword", "torque"))
    with pytest.raises(ConfigError, match="take 80 bits"):
        PdoConfig(("statusword", "position_actual", "velocity_actual"))
    with pytest.raises(ConfigError, match=r"transmission_type \(=241\)"):
        PdoConfig(("statusword",), transmission_type=241)
    with pytest.raises(ConfigError, match=r"event_timer_ms \(=70000\)"):
        PdoConfig(("statusword",), event_timer_ms=70000)


def test_node_config_checks() -> None:
    with pytest.raises(ConfigError, match=r"node_id \(=128\)"):
        DriveStartup(128)
    with pytest.raises(ConfigError, match=r"rpdos\[0\] \(PDO 1\) maps statusword"):
        DriveStartup(DRIVE, rpdos=(PdoConfig(("statusword",)),))
    with pytest.raises(ConfigError, match=r"tpdos\[1\] \(PDO 2\) maps controlword"):
        DriveStartup(DRIVE, tpdos=(None, PdoConfig(("controlword",))))
    with pytest.raises(ConfigError, match="master_node_id"):
        DriveStartup(DRIVE, consumer_heartbeat_ms=100)
    with pytest.raises(ConfigError, match=r"PDO 5\) needs an explicit cob_id"):
        DriveStartup(DRIVE, tpdos=(None, None, None, None, PdoConfig(("statusword",))))
    with pytest.raises(ConfigError, match=r"quick_stop_option \(=9\)"):
        DriveStartup(DRIVE, quick_stop_option=9)
    with pytest.raises(ConfigError, match="reset"):
        DriveStartup(DRIVE, reset="warm")


def test_cyclic_codecs_without_a_bus() -> None:
    client = DriveClient(canopen.Network(), DriveStartup(DRIVE))
    msg = client.encode_rpdo(Setpoint(controlword=0x0F, target_torque=-1000))
    assert (msg.arbitration_id, bytes(msg.data)) == (0x205, b"\x0f\x00\x18\xfc")
    assert not msg.is_extended_id
    with pytest.raises(ProtocolError, match=r"RPDO1 of node 5: target_torque .* = 40000"):
        client.encode_rpdo(Setpoint(controlword=0x0F, target_torque=40000))
    feedback = client.decode_tpdo(
        can.Message(
            arbitration_id=0x185,
            data=bytes.fromhex("3712D2040000E803"),
            is_extended_id=False,
            timestamp=1.5,
        )
    )
    assert (feedback.pdo, feedback.statusword, feedback.position_actual) == (1, 0x1237, 1234)
    assert feedback.torque_actual == 1000
    assert feedback.velocity_actual is None
    assert feedback.timestamp == 1.5
    assert feedback.state is Cia402State.OPERATION_ENABLED
    with pytest.raises(ProtocolError, match="0x186 is no configured TPDO of node 5"):
        client.decode_tpdo(can.Message(arbitration_id=0x186, data=b"", is_extended_id=False))
    with pytest.raises(ProtocolError, match="TPDO1 of node 5: 4 data bytes, the mapping needs 8"):
        client.decode_tpdo(can.Message(arbitration_id=0x185, data=b"1234", is_extended_id=False))
    with pytest.raises(ProtocolError, match="is no configured TPDO"):  # 29-bit lookalike
        client.decode_tpdo(can.Message(arbitration_id=0x185, data=bytes(8), is_extended_id=True))
    assert "bits 16..31  bytes 2..3  target_torque" in client.rpdo_codec(1).layout()


def test_a_mapped_setpoint_field_must_be_given() -> None:
    config = DriveStartup(DRIVE, rpdos=(PdoConfig(("controlword", "modes_of_operation")),))
    client = DriveClient(canopen.Network(), config)
    with pytest.raises(ProtocolError, match="setpoint has no modes_of_operation"):
        client.encode_rpdo(Setpoint(controlword=0x0F))
    assert bytes(client.encode_rpdo(Setpoint(0x0F, modes_of_operation=8)).data) == b"\x0f\x00\x08"


# ------------------------------------------------------------------ end to end
def _wait_for(condition: Callable[[], bool], timeout: float = 1.0) -> None:
    """Poll ``condition`` (a state the device thread reaches asynchronously)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.005)


class MovingPlant:
    def __init__(self) -> None:
        self.actuals = Actuals(position_inc=123_456, velocity_inc_s=0, torque_permille=0)

    def __call__(self) -> Actuals:
        return self.actuals


@pytest.fixture
def nodes(pump) -> Iterator[tuple[Cia402Drive, Cia406Encoder, MovingPlant]]:
    plant = MovingPlant()
    drive = Cia402Drive(
        DRIVE,
        clock=pump.clock,
        send=pump.bus.send,
        sample=plant,
        # a drive with other defaults than the shipped EDS, as a physical one would have
        parameters={
            (0x1801, 1): 0x40000285,  # TPDO2 enabled
            (0x1A00, 0): 1,  # TPDO1 = statusword only
            0x1017: 500,
            0x6060: 9,
        },
    )
    encoder = Cia406Encoder(
        ENCODER,
        clock=pump.clock,
        send=pump.bus.send,
        sample=lambda: EncoderActuals(position_inc=65536 * 2 + 16384),
    )
    pump.start(drive, encoder)
    yield drive, encoder, plant
    pump.stop()


@pytest.fixture
def master_heartbeat(network) -> Iterator[None]:
    task = network.send_periodic(cob_ids.heartbeat(MASTER), [NmtState.OPERATIONAL], 0.02)
    yield
    task.stop()


def test_drive_client_brings_the_drive_up_and_runs_it(network, nodes, master_heartbeat) -> None:
    drive, _, _ = nodes
    config = DriveStartup(
        DRIVE,
        mode=OperationMode.CYCLIC_SYNCHRONOUS_POSITION,
        rpdos=(PdoConfig(("controlword", "target_position")),),
        tpdos=(
            PdoConfig(("statusword", "position_actual")),
            PdoConfig(("velocity_actual", "torque_actual"), transmission_type=2),
        ),
        producer_heartbeat_ms=0,
        master_node_id=MASTER,
        consumer_heartbeat_ms=200,
        sync_period_us=100_000,
        identity=Identity(vendor_id=0x48494C00, product_code=0x402),
        abort_connection_option=1,
        quick_stop_option=2,
    )
    client = DriveClient(network, config)
    client.start_up()
    _wait_for(lambda: drive.nmt_state is NmtState.OPERATIONAL)
    assert drive.value(0x6061) == 8
    assert drive.value(0x1A00, 0) == 2
    assert drive.value(0x1801, 1) == 0x40000285  # configured, valid
    assert drive.value(0x1802, 1) & 0x80000000  # not in the configuration: disabled
    assert drive.value(0x1803, 1) & 0x80000000
    assert drive.value(0x1401, 1) & 0x80000000
    assert drive.value(0x1016, 1) == (MASTER << 16) | 200

    hold = client.enable()
    assert client.read_state() is Cia402State.OPERATION_ENABLED
    assert hold.target_position == 123_456  # CSP: no jump on enabling
    assert drive.command.position_inc == 123_456

    reader = can.BufferedReader()
    network.notifier.add_listener(reader)
    feedback = []
    for cycle in range(4):
        network.bus.send(client.encode_rpdo(Setpoint(0x0F, target_position=123_456 + cycle)))
        network.sync.transmit()
        deadline = time.monotonic() + 1.0
        expected = 2 if cycle % 2 else 1
        got: list[Feedback] = []
        while len(got) < expected and time.monotonic() < deadline:
            msg = reader.get_message(0.05)
            if msg is not None and msg.arbitration_id in client.tpdo_cob_ids:
                got.append(client.decode_tpdo(msg))
        assert len(got) == expected, cycle
        feedback.append(got)
    network.notifier.remove_listener(reader)
    assert all(f[0].state is Cia402State.OPERATION_ENABLED for f in feedback)
    assert feedback[0][0].position_actual == 123_456
    assert [len(f) for f in feedback] == [1, 2, 1, 2]  # TPDO2 every 2nd SYNC
    assert feedback[1][1].velocity_actual == 0
    assert drive.command.position_inc == 123_456 + 3

    client.shutdown()
    _wait_for(lambda: drive.nmt_state is NmtState.STOPPED)
    assert drive.state is Cia402State.SWITCH_ON_DISABLED  # stopped cleanly: no fault


def test_walking_a_faulted_drive_times_out_naming_the_error(network, nodes) -> None:
    client = DriveClient(network, DriveStartup(DRIVE, state_timeout_s=0.3))
    client.start_up(operational=False)
    client.write(0x2001, 0, 0x2310, 0x0006)  # fault injection
    with pytest.raises(BusTimeoutError, match=r"still FAULT .* error code 0x603F = 0x2310"):
        client.walk_to(Cia402State.OPERATION_ENABLED)
    client.write(0x2001, 0, 0, 0x0006)
    assert client.walk_to(Cia402State.OPERATION_ENABLED) is Cia402State.OPERATION_ENABLED
    assert client.disable() is Cia402State.SWITCH_ON_DISABLED


def test_identity_and_profile_are_checked(network, nodes) -> None:
    wrong = DriveStartup(DRIVE, identity=Identity(vendor_id=0x48494C00, product_code=0x999))
    with pytest.raises(ProtocolError, match="product_code is 0x00000402, expected 0x00000999"):
        DriveClient(network, wrong).start_up()
    with pytest.raises(ProtocolError, match="device type 0x00020196 is CiA 406, expected CiA 402"):
        DriveClient(network, DriveStartup(ENCODER, tpdos=(), rpdos=())).start_up()


def test_unsupported_mode_is_refused(network, nodes) -> None:
    config = DriveStartup(DRIVE, mode=OperationMode.PROFILE_POSITION)
    with pytest.raises(ProtocolError, match="mode PROFILED POSITION not supported"):
        DriveClient(network, config).start_up()


def test_encoder_client(network, nodes) -> None:
    client = EncoderClient(network, EncoderStartup(ENCODER, producer_heartbeat_ms=50))
    client.start_up()
    assert client.read_position() == 2 * 65536 + 16384
    reader = can.BufferedReader()
    network.notifier.add_listener(reader)
    network.sync.transmit()
    msg = reader.get_message(1.0)
    while msg is not None and msg.arbitration_id not in client.tpdo_cob_ids:
        msg = reader.get_message(1.0)
    network.notifier.remove_listener(reader)
    assert msg is not None
    assert client.decode_tpdo(msg).position_value == 2 * 65536 + 16384


def test_controller_style_walk_over_pdos(network, nodes) -> None:
    """The cyclic path: the statusword of each TPDO and controlword_toward, no SDO."""
    drive, _, _ = nodes
    client = DriveClient(network, DriveStartup(DRIVE, producer_heartbeat_ms=0))
    client.start_up()
    reader = can.BufferedReader()
    network.notifier.add_listener(reader)
    controlword = 0
    state = Cia402State.SWITCH_ON_DISABLED
    for _ in range(20):
        network.bus.send(client.encode_rpdo(Setpoint(controlword)))
        network.sync.transmit()
        msg = reader.get_message(1.0)
        while msg is not None and msg.arbitration_id not in client.tpdo_cob_ids:
            msg = reader.get_message(1.0)
        assert msg is not None
        state = client.decode_tpdo(msg).state or state
        if state is Cia402State.OPERATION_ENABLED:
            break
        controlword = controlword_toward(state, Cia402State.OPERATION_ENABLED, controlword)
    network.notifier.remove_listener(reader)
    assert state is Cia402State.OPERATION_ENABLED
    assert drive.state is Cia402State.OPERATION_ENABLED


def test_optional_gear_ratio_and_resolution_are_taken_from_the_fallback(
    network, pump, tmp_path
) -> None:
    from drives.client import DriveScaling

    eds = eds_without("drive", tmp_path / "lean_drive.eds", 0x6091, 0x608F)
    drive = Cia402Drive(DRIVE, clock=pump.clock, send=pump.bus.send, eds=eds)
    pump.start(drive)
    client = DriveClient(network, DriveStartup(DRIVE))
    client.reset_and_wait()
    with pytest.raises(ProtocolError, match=r"0x6091 \(gear ratio\) and 0x608F .* absent"):
        client.read_scaling()
    fallback = DriveScaling(2.3, 10.0, 1234, increments_per_rev=4096.0, gear_ratio=16.0)
    s = client.read_scaling(fallback=fallback)
    assert (s.gear_ratio, s.increments_per_rev) == (16.0, 4096.0)
    assert s.absent == ("0x6091 (gear ratio)", "0x608F (position encoder resolution)")
    # what the drive has is read from it, not from the fallback
    assert s.max_torque_permille == client.read(0x6072, 0, 0x0006) != 1234
    assert s.rated_torque_nm == client.read(0x6076, 0, 0x0007) / 1000.0
    assert client.read_optional(0x6091, 1, 0x0007) is None
    assert client.read_optional(0x6076, 0, 0x0007) is not None


def test_reenable_controlword_resets_a_fault_at_the_callers_rate_then_enables() -> None:
    """From FAULT: the rising edge of bit 7 (0x0080), held while no new reset is allowed (no new
    edge), bit 7 low then high again when allowed; then shutdown, switch on, enable operation."""
    fault, sod, rtso, so, oe = 0x0008, 0x0040, 0x0021, 0x0023, 0x0027
    assert reenable_controlword(fault, 0x000F, reset_allowed=True) == 0x0080
    assert reenable_controlword(fault, 0x0080, reset_allowed=False) == 0x0080  # held: no edge
    assert reenable_controlword(fault, 0x0080, reset_allowed=True) == 0x0000  # bit 7 low first
    assert reenable_controlword(fault, 0x0000, reset_allowed=True) == 0x0080  # the edge again
    assert reenable_controlword(fault, 0x0000, reset_allowed=False) == 0x0000
    assert reenable_controlword(sod, 0x0080, reset_allowed=False) == 0x0006
    assert reenable_controlword(rtso, 0x0006, reset_allowed=False) == 0x0007
    assert reenable_controlword(so, 0x0007, reset_allowed=False) == 0x000F
    assert reenable_controlword(oe, 0x000F, reset_allowed=False) == 0x000F
    assert reenable_controlword(0xFFFF, 0x0006, reset_allowed=True) == 0x0006  # no state: held
