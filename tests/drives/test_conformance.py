"""Conformance driven by an independent master: canopen's RemoteNode and BaseNode402.

The emulated nodes run in a :class:`Pump` thread on the device end of the bus pair; canopen runs
the master end with its own notifier thread, SDO client, PDO maps and SYNC producer, exactly as it
would against a physical drive.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Iterator

import canopen
import pytest

from drives.device import Cia402Drive, Cia406Encoder
from drives.process_image import Actuals, EncoderActuals
from hil.testing import CYCLIC_MODES, assert_sdo_abort, base_node_402, remote_node

DRIVE = 5
ENCODER = 9
NAME = "CAN HIL bench emulated CiA 402 servo drive"


class EchoPlant:
    """A plant whose torque actual is the torque the drive commanded (ideal current loop)."""

    def __init__(self) -> None:
        self.drive: Cia402Drive | None = None
        self.position = 0

    def __call__(self) -> Actuals:
        torque = self.drive.command.torque_permille if self.drive is not None else 0
        return Actuals(position_inc=self.position, torque_permille=torque)


@pytest.fixture
def served(pump) -> Iterator[tuple[Cia402Drive, Cia406Encoder]]:
    plant = EchoPlant()
    drive = Cia402Drive(DRIVE, clock=pump.clock, send=pump.bus.send, sample=plant)
    plant.drive = drive
    encoder = Cia406Encoder(
        ENCODER,
        clock=pump.clock,
        send=pump.bus.send,
        sample=lambda: EncoderActuals(position_inc=0x00ABCDEF),
    )
    pump.start(drive, encoder)
    yield drive, encoder
    pump.stop()


def test_boot_identity_and_segmented_transfers(network, served) -> None:
    node = remote_node(network, DRIVE)
    assert node.sdo[0x1000].raw == 0x00020192
    identity = node.sdo[0x1018]
    assert [identity[i].raw for i in (1, 2, 3)] == [0x48494C00, 0x402, 0x00010000]
    assert identity[4].raw == 0x20000000 + DRIVE
    assert node.sdo[0x1008].raw == NAME  # segmented upload
    node.sdo[0x2000].raw = "left shoulder joint"  # segmented download
    assert node.sdo[0x2000].raw == "left shoulder joint"
    assert node.sdo[0x6502].raw == 0x380


ABORTS = [  # what, index, sub-index, data to download (None: upload), abort code
    ("object missing", 0x1010, 0, None, 0x06020000),
    ("sub-index missing", 0x1018, 9, None, 0x06090011),
    ("read-only", 0x1000, 0, b"\0\0\0\0", 0x06010002),
    ("write-only", 0x2001, 0, None, 0x06010001),
    ("length mismatch", 0x1017, 0, b"\x64\0\0\0", 0x06070010),
    ("value invalid", 0x6060, 0, b"\x03", 0x06090030),
    ("value too high", 0x6007, 0, b"\x04\x00", 0x06090031),
    ("value too low", 0x605A, 0, b"\xff\xff", 0x06090032),
    ("mapping of a valid PDO", 0x1600, 0, b"\x00", 0x08000022),
]


@pytest.mark.parametrize(
    ("index", "sub", "data", "code"), [pytest.param(*a[1:], id=a[0]) for a in ABORTS]
)
def test_aborts_seen_by_canopen(
    network, served, index: int, sub: int, data: bytes | None, code: int
) -> None:
    node = remote_node(network, DRIVE)
    assert_sdo_abort(node, index, sub, data, code)


def test_pdo_configuration_and_one_cycle_latch(network, served) -> None:
    drive, _ = served
    node = remote_node(network, DRIVE)
    node.rpdo.read()
    node.tpdo.read()
    assert [v.index for v in node.rpdo[1].map] == [0x6040, 0x6071]
    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6064, 0x6077]
    # reconfigure TPDO2 with canopen's standard procedure (disable, sub 0 = 0, map, sub 0, enable)
    tpdo2 = node.tpdo[2]
    tpdo2.clear()
    tpdo2.add_variable(0x6041)
    tpdo2.add_variable(0x6061)
    tpdo2.add_variable(0x6071)  # the target torque, read back (rww: mappable both ways)
    tpdo2.trans_type = 1
    tpdo2.enabled = True
    tpdo2.save()
    node.tpdo.read()
    assert node.tpdo[2].enabled
    assert [v.index for v in node.tpdo[2].map] == [0x6041, 0x6061, 0x6071]

    node.sdo[0x6060].raw = 10
    for word in (0x06, 0x0F):
        node.sdo[0x6040].raw = word
    node.nmt.state = "OPERATIONAL"
    rpdo = node.rpdo[1]
    got: queue.Queue[tuple[int, int]] = queue.Queue()
    # values are read in canopen's notifier thread as each TPDO arrives (wait_for_reception
    # would miss a TPDO that came before the wait began)
    node.tpdo[1].add_callback(lambda m: got.put((1, m["Torque actual value"].raw)))
    node.tpdo[2].add_callback(lambda m: got.put((2, m[0].raw | m[2].raw << 16)))

    def sync() -> tuple[int, int, int]:
        network.sync.transmit()
        frames = dict(got.get(timeout=1.0) for _ in range(2))
        statusword, target_echo = frames[2] & 0xFFFF, frames[2] >> 16
        return statusword, frames[1], target_echo

    sync()  # SYNC k
    rpdo["Controlword"].raw = 0x0F
    rpdo["Target torque"].raw = 500
    rpdo.transmit()  # received after SYNC k
    statusword, torque_actual, target_echo = sync()  # SYNC k+1: latched, applied from now
    assert statusword & 0x6F == 0x27  # OPERATION ENABLED
    assert target_echo == 500
    assert torque_actual == 0  # sampled at k+1, before the new command acted
    assert drive.command.torque_permille == 500
    _, torque_actual, _ = sync()  # SYNC k+2: the plant applied it during the cycle
    assert torque_actual == 500


def test_base_node_402_walks_switches_modes_and_resets_faults(network, served) -> None:
    drive, _ = served
    node = base_node_402(network, DRIVE)
    # 50 Hz: the drive, canopen's notifier and this test share one process (one GIL); at 200 Hz
    # the SYNCs and RPDOs that the kernel sends on its own clock (BCM) outran the drive in CI's
    # one-CPU user-mode kernel, whose socket then dropped the SDO request among them
    network.sync.start(0.02)
    node.rpdo[1].start(0.02)
    try:
        for mode in CYCLIC_MODES:
            node.op_mode = mode
            assert node.op_mode == mode
        node.state = "OPERATION ENABLED"
        assert drive.state.label == "OPERATION ENABLED"
        node.state = "QUICK STOP ACTIVE"
        assert drive.state.label == "QUICK STOP ACTIVE"
        node.state = "OPERATION ENABLED"  # transition 16 (option 6)
        node.state = "SWITCH ON DISABLED"
        assert drive.state.label == "SWITCH ON DISABLED"

        node.sdo[0x2001].raw = 0x2310  # fault injection
        node.check_statusword()
        node.check_statusword()
        assert node.is_faulted()
        with pytest.raises(RuntimeError, match="Timeout"):
            node.state = "SWITCH ON DISABLED"  # fault reset edge, cause still present
        assert node.is_faulted()
        node.sdo[0x2001].raw = 0
        node.reset_from_fault()  # canopen: 0x00, then the rising edge 0x80, then on to enabled
        assert node.state == "OPERATION ENABLED"
        assert node.sdo[0x603F].raw == 0
        node.state = "SWITCH ON DISABLED"
    finally:
        node.rpdo[1].stop()
        network.sync.stop()


def _await_emcy(node: canopen.RemoteNode, code: int, timeout: float = 1.0) -> None:
    """Wait until canopen has logged an EMCY ``code`` from ``node``.

    canopen's ``emcy.wait`` waits for the *next* EMCY only, and misses one that arrived before
    the call; on a fast transport the node answers before the test gets there. Its log does not.
    """
    deadline = time.monotonic() + timeout
    while not any(e.code == code for e in node.emcy.log):
        assert time.monotonic() < deadline, (
            f"no EMCY 0x{code:04X} within {timeout} s; got {[hex(e.code) for e in node.emcy.log]}"
        )
        time.sleep(0.002)


def test_emcy_seen_by_canopen(network, served) -> None:
    node = remote_node(network, DRIVE)
    node.sdo[0x1016][1].raw = (1 << 16) | 50  # master node 1, 50 ms
    node.sdo[0x1400][1].raw = 0x80000205
    node.sdo[0x1400][5].raw = 30  # RPDO1 deadline 30 ms
    node.sdo[0x1400][1].raw = 0x00000205
    node.sdo[0x1029][1].raw = 1  # stay OPERATIONAL on communication errors
    node.nmt.state = "OPERATIONAL"
    network.send_message(0x205, b"\x06\x00\x00")  # one byte short
    _await_emcy(node, 0x8210)
    network.send_message(0x205, b"\x06\x00\x00\x00")  # starts the deadline monitoring
    _await_emcy(node, 0x8250)
    network.send_message(0x701, b"\x05")  # one master heartbeat, then silence
    _await_emcy(node, 0x8130)
    assert node.sdo[0x1001].raw & 0x11 == 0x11
    assert node.sdo[0x1003][1].raw == 0x8130


def test_encoder_with_canopen(network, served) -> None:
    node = remote_node(network, ENCODER, "encoder")
    assert node.sdo[0x1000].raw == 0x00020196
    node.tpdo.read()
    assert [v.index for v in node.tpdo[1].map] == [0x6004]
    node.nmt.state = "OPERATIONAL"
    got: queue.Queue[int] = queue.Queue()
    node.tpdo[1].add_callback(lambda m: got.put(m["Position value"].raw))
    network.sync.transmit()
    assert got.get(timeout=1.0) == 0x00ABCDEF
