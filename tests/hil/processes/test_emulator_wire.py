"""The emulator process on the wire: ``hil emulate`` hosting the gymnast (drives 1, 2, 3 and the
wrist encoder 4), driven across the process boundary by frames of the test's own and by canopen.

One lockstep emulator per transport serves the whole module (its start-up is the slow part); every
test begins with an NMT reset node of all nodes, which restores their power-on state, and no test
enables all three drives, so the plant stays held at its initial state throughout: what the TPDOs
carry is known from the scenario. Tests that release the plant start their own process
(``test_emulator.py``).
"""

from __future__ import annotations

import math
import queue
from collections.abc import Iterator

import can
import canopen
import pytest

from drives import cob_ids
from drives.objects import eds_path
from drives.trace import sdo_upload
from hil.core.config import load_scenario
from hil.processes.emulator import ENCODER_RANGE_REVS
from hil.testing import CYCLIC_MODES, assert_sdo_abort, base_node_402, remote_node, scaled
from plant_emulator.build import build_mechanism

from .conftest import (
    GYMNAST,
    TRANSPORTS,
    EmulatorProcess,
    Wire,
    connect_master,
    disconnect_master,
    spec_of,
    word,
)

DRIVES = (1, 2, 3)
ENCODER = 4
MASTER = 100
VARIANT = load_scenario(GYMNAST).variants[0]  # ideal_paper: what hil emulate hosts by default


@pytest.fixture(scope="module", params=TRANSPORTS)
def gymnast(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[EmulatorProcess]:
    """One ``hil emulate scenarios/gymnast_case1.toml`` (lockstep) per transport."""
    spec = spec_of(str(request.param))
    emu = EmulatorProcess(GYMNAST, spec, tmp_path_factory.mktemp("gymnast"), "lockstep")
    yield emu
    if emu.alive:
        err = emu.stop()
        assert "all drives enabled" not in err  # no test of this module released the plant
        assert len(emu.truth()["t"]) == 0
    else:
        emu.kill()
        pytest.fail(f"hil emulate died:\n{emu.stderr()}")


@pytest.fixture
def wire(gymnast: EmulatorProcess) -> Iterator[Wire]:
    """A bus of the test's own; every node reset to its power-on state first."""
    w = Wire(gymnast.spec)
    # what the emulator still answers of the test before (a lockstep emulator serves every SYNC
    # it got, and canopen's SYNC thread sent them faster than a user-mode kernel's emulator
    # answers: CI once saw twelve of node 3's TPDOs here) comes before the reset, not after it
    w.collect(quiet=scaled(0.3))
    boot = w.exchange("000#8100", count=4)  # NMT reset node, all nodes
    assert sorted(boot) == ["701#00", "702#00", "703#00", "704#00"]
    yield w
    w.close()
    assert gymnast.alive, f"hil emulate died:\n{gymnast.stderr()}"


@pytest.fixture
def master(gymnast: EmulatorProcess, wire: Wire) -> Iterator[canopen.Network]:
    """canopen's Network on the emulator's bus (after the reset of ``wire``)."""
    net = connect_master(gymnast.spec)
    yield net
    disconnect_master(net)


# -- the process -----------------------------------------------------------------------------------


def test_ready_file_names_the_nodes(gymnast: EmulatorProcess) -> None:
    assert gymnast.ready["pid"] == gymnast.proc.pid
    assert gymnast.ready["bus"] == str(gymnast.spec)
    assert gymnast.ready["mode"] == "lockstep"
    assert gymnast.ready["drives"] == list(DRIVES)
    assert gymnast.ready["encoders"] == [ENCODER]
    assert gymnast.ready["master"] == MASTER


# -- golden frames ---------------------------------------------------------------------------------


GOLDEN = [  # what, request(s), the answer: every frame that comes back, in order
    ("NMT reset communication of node 1 only", ["000#8201"], ["701#00"]),
    ("NMT reset node of the encoder", ["000#8104"], ["704#00"]),
    ("NMT to node 5: there is none", ["000#8205"], []),
    ("NMT reset communication, all nodes", ["000#8200"], ["701#00", "702#00", "703#00", "704#00"]),
    ("NMT frame of the wrong length: ignored", ["000#01"], []),
    ("NMT start, pre-operational: no heartbeat producer, silent", ["000#0100", "000#8000"], []),
    ("device type of a drive (CiA 402)", ["601#4000100000000000"], ["581#4300100092010200"]),
    ("device type of the encoder (CiA 406)", ["604#4000100000000000"], ["584#4300100096010200"]),
    ('vendor id "HIL"', ["602#4018100100000000"], ["582#43181001004C4948"]),
    ("serial number 0x20000003", ["603#4018100400000000"], ["583#4318100403000020"]),
    ("SDO to node 5: there is none", ["605#4000100000000000"], []),
    ("SDO request of DLC 7: not a request", ["601#40001000000000"], []),
]


@pytest.mark.parametrize(
    ("request_", "answer"), [pytest.param(g[1], g[2], id=g[0]) for g in GOLDEN]
)
def test_golden_frames(wire: Wire, request_: list[str], answer: list[str]) -> None:
    assert wire.exchange(*request_, count=len(answer), quiet=0.2) == answer


# -- the independent master ------------------------------------------------------------------------


def test_every_node_identifies_itself_to_canopen(master: canopen.Network) -> None:
    for node_id, kind, device_type, product, serial in (
        *((d, "drive", 0x00020192, 0x402, 0x20000000 + d) for d in DRIVES),
        (ENCODER, "encoder", 0x00020196, 0x406, 0x40000000 + ENCODER),
    ):
        node = remote_node(master, node_id, kind)
        assert node.sdo[0x1000].raw == device_type
        identity = node.sdo[0x1018]
        assert identity[1].raw == 0x48494C00
        assert identity[2].raw == product
        assert identity[4].raw == serial
    absent = canopen.RemoteNode(5, str(eds_path()))
    master.add_node(absent)
    absent.sdo.RESPONSE_TIMEOUT = 0.2
    with pytest.raises(canopen.SdoCommunicationError):
        absent.sdo[0x1000].raw  # noqa: B018


ABORTS = [  # what, node, index, sub-index, data to download (None: upload), abort code
    ("object missing", 1, 0x1010, 0, None, 0x06020000),
    ("sub-index missing", 2, 0x1018, 9, None, 0x06090011),
    ("sub-index of a plain variable", 1, 0x1000, 7, None, 0x06090011),
    ("read-only", 3, 0x1000, 0, b"\0\0\0\0", 0x06010002),
    ("write-only", 1, 0x2001, 0, None, 0x06010001),
    ("length mismatch", 2, 0x1017, 0, b"\x64\0\0\0", 0x06070010),
    ("value invalid", 3, 0x6060, 0, b"\x03", 0x06090030),
    ("value too high", 1, 0x6007, 0, b"\x04\x00", 0x06090031),
    ("value too low", 2, 0x605A, 0, b"\xff\xff", 0x06090032),
    ("mapping of a valid PDO", 3, 0x1600, 0, b"\x00", 0x08000022),
    ("encoder: above the physical resolution", ENCODER, 0x6001, 0, b"\x01\x00\x10\x00", 0x06090031),
]


@pytest.mark.parametrize(
    ("node_id", "index", "sub", "data", "code"), [pytest.param(*a[1:], id=a[0]) for a in ABORTS]
)
def test_aborts_seen_by_canopen(
    master: canopen.Network, node_id: int, index: int, sub: int, data: bytes | None, code: int
) -> None:
    node = canopen.RemoteNode(node_id, str(eds_path("encoder" if node_id == ENCODER else "drive")))
    master.add_node(node)
    assert_sdo_abort(node, index, sub, data, code)


def test_pdo_configuration_and_one_cycle_latch(master: canopen.Network) -> None:
    node = remote_node(master, 2)
    node.rpdo.read()
    node.tpdo.read()
    assert [v.index for v in node.rpdo[1].map] == [0x6040, 0x6071]
    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6064, 0x6077]
    tpdo2 = node.tpdo[2]  # canopen's standard procedure: disable, sub 0 = 0, map, sub 0, enable
    tpdo2.clear()
    tpdo2.add_variable(0x6041)
    tpdo2.add_variable(0x6071)  # the target torque, read back
    tpdo2.trans_type = 1
    tpdo2.enabled = True
    tpdo2.save()
    node.tpdo.read()
    assert [v.index for v in node.tpdo[2].map] == [0x6041, 0x6071]
    node.sdo[0x6060].raw = 10
    for controlword in (0x06, 0x0F):
        node.sdo[0x6040].raw = controlword
    node.nmt.state = "OPERATIONAL"
    got: queue.Queue[tuple[int, tuple[int, int]]] = queue.Queue()
    node.tpdo[1].add_callback(
        lambda m: got.put((1, (m["Position actual value"].raw, m["Torque actual value"].raw)))
    )
    node.tpdo[2].add_callback(lambda m: got.put((2, (m[0].raw, m[1].raw))))

    def sync() -> dict[int, tuple[int, int]]:
        master.sync.transmit()
        return dict(got.get(timeout=2.0) for _ in range(2))

    first = sync()  # SYNC k
    rpdo = node.rpdo[1]
    rpdo["Controlword"].raw = 0x0F
    rpdo["Target torque"].raw = 500
    rpdo.transmit()  # received after SYNC k
    latched = sync()  # SYNC k+1: latched, in force from here
    assert latched[2][0] & 0x6F == 0x27  # OPERATION ENABLED
    assert first[2][1] == 0
    assert latched[2][1] == 500
    later = sync()
    # the plant is held (drives 1 and 3 are not enabled): nothing moves, no torque acts
    assert first[1] == latched[1] == later[1] == (first[1][0], 0)


def test_base_node_402_walks_switches_modes_and_stops(master: canopen.Network) -> None:
    node = base_node_402(master, 3)
    # SYNC and RPDO 1 every 20 ms: a lockstep emulator serves every SYNC it gets, and one in a
    # user-mode kernel on a slow host fell behind a 5 ms SYNC (its TPDOs came later and later,
    # and canopen's walk to OPERATION ENABLED ran out of its deadline in CI)
    master.sync.start(0.02)
    node.rpdo[1].start(0.02)
    try:
        for mode in CYCLIC_MODES:
            node.op_mode = mode
            assert node.op_mode == mode
        node.state = "OPERATION ENABLED"
        node.state = "QUICK STOP ACTIVE"
        node.state = "OPERATION ENABLED"  # transition 16 (option 6)
        node.sdo[0x2001].raw = 0x2310  # fault injection: over-current
        node.check_statusword()
        node.check_statusword()
        assert node.is_faulted()
        assert node.sdo[0x603F].raw == 0x2310
        node.sdo[0x2001].raw = 0
        node.reset_from_fault()
        assert node.state == "OPERATION ENABLED"
        node.state = "SWITCH ON DISABLED"
    finally:
        node.rpdo[1].stop()
        master.sync.stop()


def test_encoder_samples_the_held_wrist_at_sync(master: canopen.Network) -> None:
    node = remote_node(master, ENCODER, "encoder")
    node.tpdo.read()
    assert [v.index for v in node.tpdo[1].map] == [0x6004]
    cpr = node.sdo[0x6501].raw
    assert cpr == VARIANT.plant.passive_encoder_cpr
    assert node.sdo[0x6502].raw == ENCODER_RANGE_REVS
    assert node.sdo[0x6002].raw == cpr * ENCODER_RANGE_REVS
    (wrist,) = build_mechanism(VARIANT.plant).passive
    assert VARIANT.plant.initial_position is not None
    q0 = VARIANT.plant.initial_position[wrist]
    expected = math.floor(q0 * cpr / (2 * math.pi)) % (cpr * ENCODER_RANGE_REVS)
    assert node.sdo[0x6004].raw == expected
    node.nmt.state = "OPERATIONAL"
    got: queue.Queue[int] = queue.Queue()
    node.tpdo[1].add_callback(lambda m: got.put(m["Position value"].raw))
    for _ in range(3):
        master.sync.transmit()
        assert got.get(timeout=2.0) == expected  # held: the same value at every SYNC


# -- bad input on the wire -------------------------------------------------------------------------


def _one(wire: Wire, request: str) -> str:
    """The one frame ``request`` gets back (and nothing else within 0.2 s)."""
    (answer,) = wire.exchange(request, count=1, quiet=0.2)
    return answer


def test_rpdo_of_the_wrong_length(wire: Wire) -> None:
    wire.enable_cst(1)
    assert _one(wire, "201#0600") == "081#1082110000000000"  # short: EMCY 0x8210, not applied
    statusword = word(wire.exchange("080#", count=1)[0], 0)
    assert statusword & 0x6F == 0x27  # still OPERATION ENABLED: the short controlword was dropped
    answer = wire.exchange("201#0F000000AA", count=2, quiet=0.2)  # one byte long: EMCY 0x8220
    assert answer == ["081#0000000000000000", "081#2082110000000000"]  # 0x8210 gone, 0x8220 new
    assert _one(wire, "201#0F000000") == "081#0000000000000000"  # right length: error reset


def test_unknown_sdo_command_and_missing_object(wire: Wire) -> None:
    assert _one(wire, "602#E000100000000000") == "582#8000100001000405"  # 0x05040001
    assert _one(wire, sdo_upload(2, 0x1010)) == "582#8010100000000206"  # 0x06020000
    assert _one(wire, sdo_upload(4, 0x6071)) == "584#8071600000000206"  # the encoder: no torque


def test_out_of_range_target_torque_is_clamped_with_statusword_bit_11(wire: Wire) -> None:
    wire.sdo_write(1, 0x6072, 0, 1000, 2)  # max torque 100.0 %
    wire.enable_cst(1)
    wire.exchange("080#", count=1)

    def statusword(torque: int) -> int:
        wire.send("201#0F00" + (torque % 65536).to_bytes(2, "little").hex())
        return word(wire.exchange("080#", count=1)[0], 0)

    assert statusword(1500) & 0x0800  # clamped: internal limit active
    assert not statusword(1000) & 0x0800  # at the limit: in range
    assert statusword(-1001) & 0x0800
    assert not statusword(0) & 0x0800
    assert statusword(1500) & 0x6F == 0x27  # clamping does not stop the drive


def test_29_bit_lookalikes_are_ignored(wire: Wire) -> None:
    wire.sdo_write(1, 0x1016, 1, (MASTER << 16) | 20, 4)  # 20 ms
    wire.sdo_write(1, 0x1029, 1, 1, 1)  # stay OPERATIONAL on the loss
    wire.enable_cst(1)
    assert wire.exchange("00000601#4000100000000000") == []  # 29-bit "SDO request"
    assert wire.exchange("00000000#8201") == []  # 29-bit "NMT reset"
    rtr = can.Message(arbitration_id=0x601, is_extended_id=False, is_remote_frame=True, dlc=8)
    assert wire.exchange(rtr) == []
    # the master's heartbeat, once: monitoring starts
    wire.send(f"{cob_ids.heartbeat(MASTER):03X}#05")
    emcy_at = []
    for k in range(1, 26):  # 25 ms of simulated time, fed only 29-bit heartbeat lookalikes
        wire.send(f"00000{cob_ids.heartbeat(MASTER):03X}#05", "080#")
        _, before = wire.wait_for("181#")
        if "081#3081110000000000" in before:
            emcy_at.append(k)
    assert emcy_at == [21]  # the monitor timed out all the same: > 20 ms after the real one
    assert wire.sdo_read(1, 0x1000) == 0x00020192  # still serving


def test_master_heartbeat_loss_takes_the_configured_reaction_in_simulated_time(wire: Wire) -> None:
    """0x1016 = 50 ms, 0x6007 = 2 (disable voltage), 0x1029 = 1: the TPDO of the 51st SYNC after
    the last heartbeat reports the drive switched off, with EMCY 0x8130 before it."""
    wire.sdo_write(2, 0x1016, 1, (MASTER << 16) | 50, 4)
    wire.sdo_write(2, 0x1029, 1, 1, 1)
    wire.sdo_write(2, 0x6007, 0, 2, 2)
    wire.enable_cst(2)
    wire.exchange("080#")
    wire.send(f"{cob_ids.heartbeat(MASTER):03X}#05")  # at the time of the last SYNC
    states = []
    for k in range(1, 53):
        wire.send("080#")
        tpdo, before = wire.wait_for("182#")
        states.append((k, word(tpdo, 0) & 0x6F, "082#3081110000000000" in before))
    assert states[49] == (50, 0x27, False)  # 50 ms after the heartbeat: still enabled
    assert states[50] == (51, 0x40, True)  # > 50 ms: EMCY, then SWITCH ON DISABLED (0x6007 = 2)
    assert states[51] == (52, 0x40, False)


def test_sync_with_data_and_unknown_nmt_command(wire: Wire) -> None:
    # a SYNC counter (0x1019 absent, so none is expected): EMCY 0x8240 from every node, in order
    assert wire.exchange("080#01", count=4) == [f"08{n}#4082110000000000" for n in (1, 2, 3, 4)]
    assert wire.exchange("000#0701") == []  # no such NMT command: ignored
    assert wire.exchange("080#", count=4) == [f"08{n}#0000000000000000" for n in (1, 2, 3, 4)]
