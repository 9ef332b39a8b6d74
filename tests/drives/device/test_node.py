"""CiA 301 services of an emulated node, frame by frame on a manual clock (golden traces)."""

from __future__ import annotations

import random
import threading

import can
import pytest
from canopen.objectdictionary import ODVariable, import_od

from drives.device import Cia402Drive
from drives.nmt import NmtState
from drives.objects import eds_path
from drives.trace import emcy_frame as emcy
from drives.trace import parse_frame, sdo_abort, sdo_download, sdo_upload
from hil.core.errors import ConfigError

ID = 5
NAME = "CAN HIL bench emulated CiA 402 servo drive"


# ---------------------------------------------------------------- NMT, boot-up
def test_boot_up_only_at_first_tick(bench) -> None:
    node = Cia402Drive(ID, clock=bench.clock, send=bench.pair.device_send)
    assert node.nmt_state.name == "INITIALISING"
    node.handle(parse_frame(sdo_upload(ID, 0x1000)))  # not booted: nothing answers
    assert bench.received() == []
    assert node.ignored["not booted"] == 1
    bench.add(node)
    assert bench.received() == ["705#00"]
    assert node.nmt_state is NmtState.PRE_OPERATIONAL


def test_nmt_golden_trace(bench, drive) -> None:
    trace = [
        ("000#8205", ["705#00"]),  # reset communication -> boot-up
        ("000#8200", ["705#00"]),  # broadcast reset communication
        ("000#8206", []),  # another node
        ("000#8105", ["705#00"]),  # reset node
        ("000#0105", []),  # start (no heartbeat configured: silent)
        ("000#0205", []),  # stop
        ("000#8005", []),  # enter pre-operational
        ("000#0100", []),  # broadcast start
    ]
    states = []
    for request, answer in trace:
        assert bench.exchange(request) == answer, request
        states.append(drive.nmt_state)
    assert states[-4:] == [
        NmtState.OPERATIONAL,
        NmtState.STOPPED,
        NmtState.PRE_OPERATIONAL,
        NmtState.OPERATIONAL,
    ]


def test_nmt_frames_of_wrong_length_or_command_are_ignored(bench, drive) -> None:
    assert bench.exchange("000#01", "000#010500", "000#0905") == []
    assert drive.nmt_state is NmtState.PRE_OPERATIONAL
    assert drive.ignored["NMT length"] == 2
    assert drive.ignored["NMT command"] == 1


def test_reset_node_restores_application_reset_communication_does_not(bench, drive) -> None:
    assert bench.write(ID, 0x6072, 0, 1500, 2) == 0
    assert bench.write(ID, 0x1017, 0, 0, 2) == 0
    assert bench.write(ID, 0x1006, 0, 1000, 4) == 0
    bench.exchange("000#8205")
    assert bench.read(ID, 0x6072) == 1500  # application object kept
    assert bench.read(ID, 0x1006) == 0  # communication object restored
    bench.exchange("000#8105")
    assert bench.read(ID, 0x6072) == 3000


def test_heartbeat_producer_runs_on_the_injected_clock(bench, drive) -> None:
    assert bench.write(ID, 0x1017, 0, 100, 2) == 0  # 100 ms
    bench.advance(0.099)
    assert bench.received() == []
    bench.advance(0.001)
    assert bench.received() == ["705#7F"]
    bench.advance(0.1)
    assert bench.received() == ["705#7F"]
    assert bench.exchange("000#0105") == ["705#05"]  # state change: heartbeat at once
    bench.advance(0.05)
    assert bench.received() == []
    bench.advance(0.05)
    assert bench.received() == ["705#05"]
    assert bench.exchange("000#0205") == ["705#04"]  # stopped: heartbeat still produced


def test_no_thread_is_started(bench) -> None:
    before = threading.active_count()
    node = Cia402Drive(ID, clock=bench.clock, send=bench.pair.device_send)
    bench.add(node)
    bench.received()
    assert bench.write(ID, 0x1017, 0, 10, 2) == 0  # canopen's LocalNode would start a thread here
    bench.advance(0.05)
    assert threading.active_count() == before


# ----------------------------------------------------------------------- SDO
def test_sdo_upload_of_device_type_golden(bench, drive) -> None:
    assert bench.exchange("605#4000100000000000") == ["585#4300100092010200"]


def test_sdo_segmented_upload_of_the_device_name(bench, drive) -> None:
    assert bench.exchange(sdo_upload(ID, 0x1008)) == [f"585#41081000{len(NAME):02X}000000"]
    text = NAME.encode()
    got = b""
    toggle = 0
    while True:
        (answer,) = bench.exchange(f"605#{0x60 | toggle:02X}00000000000000")
        data = bytes.fromhex(answer[4:])
        assert data[0] & 0x10 == toggle
        size = 7 - ((data[0] >> 1) & 7)
        got += data[1 : 1 + size]
        toggle ^= 0x10
        if data[0] & 1:
            break
    assert got == text
    first = bench.exchange(sdo_upload(ID, 0x1008), "605#6000000000000000")
    assert first[1] == "585#0043414E2048494C"  # "CAN HIL"


def test_sdo_segmented_download_and_read_back(bench, drive) -> None:
    assert bench.exchange("605#210020000D000000") == ["585#6000200000000000"]
    assert bench.exchange("605#006C6566742073 68".replace(" ", "")) == ["585#2000000000000000"]
    assert bench.exchange("605#136F756C64657200") == ["585#3000000000000000"]
    assert drive.value(0x2000) == "left shoulder"


def test_segmented_download_with_wrong_indicated_size_is_aborted(bench, drive) -> None:
    bench.exchange("605#2100200020000000")  # says 32 bytes
    assert bench.exchange("605#0B41420000000000") == [sdo_abort(ID, 0x2000, 0, 0x06070010)]
    assert drive.value(0x2000) == "servo drive"


ABORTS = [
    ("object missing", sdo_upload(ID, 0x1010), 0x06020000),
    ("sub-index missing", sdo_upload(ID, 0x1018, 7), 0x06090011),
    ("array sub-index missing", sdo_upload(ID, 0x1003, 9), 0x06090011),
    ("read-only", sdo_download(ID, 0x1000, 0, 0, 4), 0x06010002),
    ("read-only segmented", "605#2100100020000000", 0x06010002),
    ("write-only", sdo_upload(ID, 0x2001), 0x06010001),
    ("length mismatch", sdo_download(ID, 0x1017, 0, 100, 4), 0x06070010),
    ("value invalid", sdo_download(ID, 0x6060, 0, 3, 1), 0x06090030),
    ("value too high", sdo_download(ID, 0x6007, 0, 4, 2), 0x06090031),
    ("value too low", sdo_download(ID, 0x605A, 0, -1, 2), 0x06090032),
    ("mapping of a valid PDO", sdo_download(ID, 0x1600, 0, 0, 1), 0x08000022),
    ("unknown command specifier", "605#E000100000000000", 0x05040001),
    ("segment without transfer", "605#6000000000000000", 0x05040001),
    ("block upload", "605#A000100000000000", 0x05040001),
    ("block download", "605#C000100000000000", 0x05040001),
    ("no error history entry", sdo_upload(ID, 0x1003, 1), 0x08000024),
    ("29-bit PDO COB-ID", sdo_download(ID, 0x1401, 1, 0xA0000305, 4), 0x06090030),
    ("restricted PDO COB-ID", sdo_download(ID, 0x1401, 1, 0x00000705, 4), 0x06090030),
    ("reserved transmission type", sdo_download(ID, 0x1800, 2, 252, 1), 0x06090030),
    ("history sub 0 not 0", sdo_download(ID, 0x1003, 0, 1, 1), 0x06090030),
    ("SYNC producer bit", sdo_download(ID, 0x1005, 0, 0x40000080, 4), 0x06090030),
    ("heartbeat entry reserved bits", sdo_download(ID, 0x1016, 1, 0x01010064, 4), 0x06090030),
]


@pytest.mark.parametrize(("what", "request_", "code"), ABORTS)
def test_sdo_abort_codes(bench, drive, what: str, request_: str, code: int) -> None:
    assert bench.abort_code(ID, request_) == code, what


def test_abort_echoes_the_multiplexer(bench, drive) -> None:
    assert bench.exchange(sdo_upload(ID, 0x1018, 7)) == [sdo_abort(ID, 0x1018, 7, 0x06090011)]


def test_software_limit_min_above_max_is_refused(bench, drive) -> None:
    assert bench.write(ID, 0x607D, 2, 1000, 4) == 0
    assert bench.write(ID, 0x607D, 1, 1001, 4) == 0x06090036
    assert bench.write(ID, 0x607D, 1, 1000, 4) == 0


def test_application_tag_length_is_limited(bench, drive) -> None:
    bench.exchange("605#2100200021000000")  # 33 characters announced
    toggle = 0
    answers = []
    text = b"x" * 33
    for start in range(0, 33, 7):
        chunk = text[start : start + 7]
        last = start + 7 >= 33
        command = toggle | ((7 - len(chunk)) << 1) | int(last)
        answers += bench.exchange(f"605#{command:02X}{chunk.hex().upper().ljust(14, '0')}")
        toggle ^= 0x10
    assert answers[-1] == sdo_abort(ID, 0x2000, 0, 0x06070012)


def test_sdo_toggle_error_aborts(bench, drive) -> None:
    bench.exchange(sdo_upload(ID, 0x1008))
    assert bench.abort_code(ID, "605#7000000000000000") == 0x05030000


def test_sdo_is_silent_in_stopped_and_ignores_short_frames(bench, drive) -> None:
    assert bench.exchange("605#40001000") == []
    assert drive.ignored["SDO length"] == 1
    bench.exchange("000#0205")
    assert bench.exchange(sdo_upload(ID, 0x1000)) == []
    assert drive.ignored["SDO in STOPPED"] == 1
    bench.exchange("000#8005")
    assert bench.exchange(sdo_upload(ID, 0x1000)) == ["585#4300100092010200"]


# ------------------------------------------------------------- bad frames
@pytest.mark.parametrize(
    "frame",
    [
        "00000705#05",  # 29-bit id whose low bits are a heartbeat
        "00000000#8205",  # ... an NMT reset
        "00000605#4000100000000000",  # ... an SDO request
        "00000080#",  # ... a SYNC
        "00000205#0F000000",  # ... RPDO1
    ],
)
def test_29_bit_frames_are_never_canopen_services(bench, drive, frame: str) -> None:
    bench.exchange("000#0105")
    bench.exchange(sdo_download(ID, 0x1017, 0, 0, 2))
    assert bench.exchange(frame) == []
    assert drive.ignored["29-bit identifier"] == 1
    assert drive.nmt_state is NmtState.OPERATIONAL


def test_remote_and_error_frames_are_ignored(bench, drive) -> None:
    rtr = can.Message(arbitration_id=0x185, is_extended_id=False, is_remote_frame=True, dlc=8)
    err = can.Message(arbitration_id=0x605, is_extended_id=False, is_error_frame=True)
    bench.send(rtr, err)
    bench.advance()
    assert bench.received() == []
    assert drive.ignored["error, RTR or FD frame"] >= 1


# ------------------------------------------------------------ EMCY, errors
def _operational_with_master_heartbeat(bench, behaviour: int) -> None:
    assert bench.write(ID, 0x1016, 1, (1 << 16) | 100, 4) == 0  # master node 1, 100 ms
    assert bench.write(ID, 0x1029, 1, behaviour, 1) == 0
    bench.exchange("000#0105")


@pytest.mark.parametrize(
    ("behaviour", "state"),
    [(0, NmtState.PRE_OPERATIONAL), (1, NmtState.OPERATIONAL), (2, NmtState.STOPPED)],
)
def test_master_heartbeat_lost(bench, drive, behaviour: int, state: NmtState) -> None:
    _operational_with_master_heartbeat(bench, behaviour)
    bench.advance(1.0)
    assert bench.received() == []  # monitoring starts with the first heartbeat
    bench.exchange("701#05")
    bench.advance(0.1)
    assert bench.received() == []
    bench.advance(0.001)
    assert bench.received() == [emcy(ID, 0x8130, 0x11)]
    assert drive.nmt_state is state
    assert drive.error_register == 0x11
    bench.advance(1.0)
    assert bench.received() == []  # one EMCY per loss
    answer = bench.exchange("701#05")
    assert answer == ([emcy(ID, 0x0000, 0x00)] if state is not NmtState.STOPPED else [])
    assert drive.error_register == 0


def test_29_bit_lookalike_of_the_master_heartbeat_does_not_feed_the_monitor(bench, drive) -> None:
    _operational_with_master_heartbeat(bench, 1)
    bench.exchange("701#05")
    for _ in range(20):
        bench.send("00000701#05")  # 29-bit frames with the master's heartbeat id in their low bits
        bench.advance(0.01)
    assert bench.received() == [emcy(ID, 0x8130, 0x11)]
    assert drive.ignored["29-bit identifier"] == 20


def test_duplicate_consumer_entry_is_refused(bench, drive) -> None:
    assert bench.write(ID, 0x1016, 1, (1 << 16) | 100, 4) == 0
    assert bench.write(ID, 0x1016, 2, (1 << 16) | 200, 4) == 0x06040043
    assert bench.write(ID, 0x1016, 2, (2 << 16) | 200, 4) == 0


def test_sync_lost(bench, drive) -> None:
    assert bench.write(ID, 0x1006, 0, 10_000, 4) == 0  # 10 ms
    bench.exchange("080#")
    bench.advance(0.015)
    assert bench.received() == []
    bench.advance(0.0011)
    assert bench.received() == [emcy(ID, 0x8100, 0x11)]
    assert bench.exchange("080#") == [emcy(ID, 0x0000, 0x00)]


def test_sync_with_data_is_not_processed(bench, drive, plant) -> None:
    samples = plant.samples
    assert bench.exchange("080#01") == [emcy(ID, 0x8240, 0x11)]
    assert bench.exchange("080#02") == []
    assert plant.samples == samples
    assert bench.exchange("080#") == [emcy(ID, 0x0000, 0x00)]
    assert plant.samples == samples + 1


def test_error_history(bench, drive) -> None:
    bench.exchange("080#01")
    bench.exchange("080#")
    bench.exchange("080#01")
    assert bench.read(ID, 0x1003, 0) == 2
    assert bench.read(ID, 0x1003, 1) == 0x8240
    assert bench.write(ID, 0x1003, 0, 0, 1) == 0
    assert bench.read(ID, 0x1003, 0) == 0
    assert drive.error_history == ()
    assert bench.read(ID, 0x1001) == 0x11  # clearing the history does not clear active errors


def test_no_emcy_in_stopped(bench, drive) -> None:
    bench.exchange("000#0205")
    assert bench.exchange("080#01") == []
    assert drive.error_history == ()  # SYNC is not consumed in STOPPED either


# -------------------------------------------------------------------- PDOs
def _configure_tpdo1(bench, words: list[int], trans_type: int = 1) -> None:
    steps = [
        (0x1800, 1, 0xC0000185, 4),  # disable
        (0x1800, 2, trans_type, 1),
        (0x1A00, 0, 0, 1),
        *[(0x1A00, i, w, 4) for i, w in enumerate(words, 1)],
        (0x1A00, 0, len(words), 1),
        (0x1800, 1, 0x40000185, 4),  # enable
    ]
    for index, sub, value, size in steps:
        assert bench.write(ID, index, sub, value, size) == 0, (hex(index), sub)


def test_pdo_configuration_procedure(bench, drive, plant) -> None:
    plant.actuals = plant.actuals.__class__(position_inc=-2, velocity_inc_s=300)
    _configure_tpdo1(bench, [0x60410010, 0x606C0020])
    bench.exchange("000#0105")
    assert bench.exchange("080#") == ["185#5002" + "2C010000"]


def test_pdo_mapping_checks(bench, drive) -> None:
    assert bench.write(ID, 0x1A01, 1, 0x60640020, 4) == 0x08000022  # sub 0 is 2
    assert bench.write(ID, 0x1A01, 0, 0, 1) == 0  # TPDO2 is disabled by default
    assert bench.write(ID, 0x1A01, 1, 0x10080008, 4) == 0x06040041  # not mappable
    assert bench.write(ID, 0x1A01, 1, 0x20000008, 4) == 0x06040041  # a string
    assert bench.write(ID, 0x1A01, 1, 0x30000010, 4) == 0x06020000  # no such object
    assert bench.write(ID, 0x1A01, 1, 0x60640010, 4) == 0x06040043  # wrong length
    assert bench.write(ID, 0x1601, 1, 0x60410010, 4) == 0x08000022  # RPDO2 sub 0 is 2
    assert bench.write(ID, 0x1601, 0, 0, 1) == 0
    assert bench.write(ID, 0x1601, 1, 0x60410010, 4) == 0x06040041  # read-only into an RPDO
    for sub in (1, 2, 3):
        assert bench.write(ID, 0x1A01, sub, 0x60640020, 4) == 0
    assert bench.write(ID, 0x1A01, 0, 3, 1) == 0x06040042  # 96 bits
    assert bench.write(ID, 0x1A01, 0, 9, 1) == 0x06040042  # more than 8 entries
    assert bench.write(ID, 0x1A01, 0, 4, 1) == 0x06040043  # entry 4 is empty
    assert bench.write(ID, 0x1A01, 0, 2, 1) == 0
    assert bench.write(ID, 0x1801, 3, 10, 2) == 0  # inhibit time while not valid
    assert bench.write(ID, 0x1801, 1, 0x40000285, 4) == 0
    assert bench.write(ID, 0x1801, 3, 10, 2) == 0x08000022  # ... but not while valid
    assert bench.write(ID, 0x1801, 1, 0x40000286, 4) == 0x06090030  # CAN-ID change while valid
    bench.exchange("000#0105")
    assert bench.write(ID, 0x1801, 1, 0xC0000285, 4) == 0x08000022  # not in OPERATIONAL


def test_dummy_mapping_in_an_rpdo(bench, drive) -> None:
    for index, sub, value, size in [
        (0x1401, 1, 0x80000305, 4),
        (0x1601, 0, 0, 1),
        (0x1601, 1, 0x60400010, 4),
        (0x1601, 2, 0x00060010, 4),  # 16 dummy bits
        (0x1601, 3, 0x60710010, 4),
        (0x1601, 0, 3, 1),
        (0x1401, 1, 0x00000305, 4),
    ]:
        assert bench.write(ID, index, sub, value, size) == 0, (hex(index), sub)
    assert bench.write(ID, 0x1A01, 0, 0, 1) == 0
    assert bench.write(ID, 0x1A01, 1, 0x00060010, 4) == 0x06040041  # no dummies in a TPDO
    bench.exchange("000#0105")
    bench.exchange("305#0600FFFF2C01", "080#")
    assert drive.value(0x6040) == 0x0006
    assert drive.value(0x6071) == 300


def test_tpdo_transmission_types(bench, drive, plant) -> None:
    _configure_tpdo1(bench, [0x60640020], trans_type=2)
    bench.exchange("000#0105")
    answers = [bench.exchange("080#") for _ in range(4)]
    assert answers == [[], ["185#00000000"], [], ["185#00000000"]]
    bench.exchange("000#8005")
    _configure_tpdo1(bench, [0x60640020], trans_type=0)  # acyclic: on change, at SYNC
    bench.exchange("000#0105")
    assert bench.exchange("080#") == ["185#00000000"]
    assert bench.exchange("080#") == []
    plant.actuals = plant.actuals.__class__(position_inc=7)
    assert bench.exchange("080#") == ["185#07000000"]


def test_event_driven_tpdo_with_event_timer(bench, drive, plant) -> None:
    _configure_tpdo1(bench, [0x60640020], trans_type=254)
    bench.exchange("000#8005")
    assert bench.write(ID, 0x1800, 1, 0xC0000185, 4) == 0
    assert bench.write(ID, 0x1800, 5, 50, 2) == 0  # 50 ms
    assert bench.write(ID, 0x1800, 1, 0x40000185, 4) == 0
    assert bench.exchange("000#0105") == ["185#00000000"]  # first: changed from nothing
    bench.advance(0.049)
    assert bench.received() == []
    bench.advance(0.001)
    assert bench.received() == ["185#00000000"]
    assert bench.exchange("080#") == []  # not synchronous


def _enable_in_cst(bench) -> None:
    assert bench.write(ID, 0x6060, 0, 10, 1) == 0
    for cw in (0x06, 0x0F):
        assert bench.write(ID, 0x6040, 0, cw, 2) == 0
    bench.exchange("000#0105")


def test_rpdo_takes_effect_at_the_next_sync(bench, drive) -> None:
    _enable_in_cst(bench)
    bench.exchange("080#")
    bench.exchange("205#0F00E803")  # target torque 1000 after SYNC k
    assert drive.value(0x6071) == 0
    assert drive.command.torque_permille == 0
    bench.exchange("205#0F00D007")  # the latest one before the SYNC wins
    assert bench.exchange("080#") == ["185#371200000000" + "0000"]  # SYNC k+1: latched
    assert drive.value(0x6071) == 2000
    assert drive.command.torque_permille == 2000
    assert drive.command.enabled


def test_rpdo_not_in_pre_operational(bench, drive) -> None:
    bench.exchange("205#0F00E803", "080#")
    assert drive.value(0x6071) == 0
    assert drive.ignored["RPDO outside OPERATIONAL"] == 1


def test_short_rpdo_is_not_applied(bench, drive) -> None:
    _enable_in_cst(bench)
    assert bench.exchange("205#0F00E8") == [emcy(ID, 0x8210, 0x11)]
    bench.exchange("080#")
    assert drive.value(0x6071) == 0
    assert bench.exchange("205#0F00E803") == [emcy(ID, 0x0000, 0x00)]
    bench.exchange("080#")
    assert drive.value(0x6071) == 1000


def test_long_rpdo_is_applied_from_its_first_bytes(bench, drive) -> None:
    _enable_in_cst(bench)
    assert bench.exchange("205#0F00E803AABBCCDD") == [emcy(ID, 0x8220, 0x11)]
    bench.exchange("080#")
    assert drive.value(0x6071) == 1000
    assert bench.exchange("205#0F00E803") == [emcy(ID, 0x0000, 0x00)]


def test_rpdo_deadline(bench, drive) -> None:
    assert bench.write(ID, 0x1400, 1, 0x80000205, 4) == 0
    assert bench.write(ID, 0x1400, 5, 20, 2) == 0  # 20 ms deadline
    assert bench.write(ID, 0x1400, 1, 0x00000205, 4) == 0
    bench.exchange("000#0105")
    bench.advance(1.0)
    assert bench.received() == []  # monitoring starts with the first RPDO
    bench.exchange("205#06000000")
    bench.advance(0.02)
    assert bench.received() == []
    bench.advance(0.001)
    assert bench.received() == [emcy(ID, 0x8250, 0x11)]
    assert drive.nmt_state is NmtState.PRE_OPERATIONAL  # 0x1029 default: communication error


def test_same_frames_give_the_same_frames() -> None:
    """Lockstep determinism: a scripted run twice, frames and timestamps compared."""

    def run() -> list[tuple[float, int, bytes]]:
        t = [0.0]
        out: list[tuple[float, int, bytes]] = []
        node = Cia402Drive(
            ID,
            clock=lambda: t[0],
            send=lambda m: out.append((m.timestamp, m.arbitration_id, bytes(m.data))),
        )
        script = [
            sdo_download(ID, 0x1017, 0, 10, 2),
            sdo_download(ID, 0x1016, 1, (1 << 16) | 30, 4),
            sdo_download(ID, 0x6060, 0, 10, 1),
            sdo_download(ID, 0x6040, 0, 6, 2),
            sdo_download(ID, 0x6040, 0, 15, 2),
            "000#0105",
        ]
        for step in range(100):
            t[0] = step * 0.001
            if 1 <= step <= len(script):  # the node boots at its first tick (step 0)
                node.handle(_msg(script[step - 1]))
            if step % 10 == 9:
                node.handle(_msg("701#05"))
            if step % 4 == 0:
                node.handle(_msg("080#"))
                node.handle(_msg(f"205#0F00{step:02X}00"))
            node.tick(t[0])
        return out

    first, second = run(), run()
    assert first == second
    assert len(first) > 30


def _msg(text: str) -> can.Message:
    return parse_frame(text)


# ------------------------------------------------------------ construction
def test_construction_checks(bench) -> None:
    send = bench.pair.device_send
    with pytest.raises(ConfigError, match=r"node_id \(=0\) must be an integer in \[1, 127\]"):
        Cia402Drive(0, clock=bench.clock, send=send)
    with pytest.raises(ConfigError, match="parameter 0x3000:00: no such object"):
        Cia402Drive(ID, clock=bench.clock, send=send, parameters={0x3000: 1})
    with pytest.raises(ConfigError, match=r"0x6072:00 \(Max torque\) = 40000 outside \[0, 32767\]"):
        Cia402Drive(ID, clock=bench.clock, send=send, parameters={0x6072: 40000})
    with pytest.raises(ConfigError, match="RPDO1 of node 5: mapping 0x1600 is invalid"):
        Cia402Drive(ID, clock=bench.clock, send=send, parameters={(0x1600, 1): 0x60410010})
    with pytest.raises(ConfigError, match="stop_timeout_s"):
        Cia402Drive(ID, clock=bench.clock, send=send, stop_timeout_s=0)


def test_parameters_set_power_on_values(bench) -> None:
    node = Cia402Drive(
        ID,
        clock=bench.clock,
        send=bench.pair.device_send,
        parameters={0x6076: 2300, (0x608F, 1): 65536, (0x1018, 4): 1234},
    )
    bench.add(node)
    bench.received()
    assert bench.read(ID, 0x6076) == 2300
    assert bench.read(ID, 0x608F, 1) == 65536
    assert bench.read(ID, 0x1018, 4) == 1234


def test_random_frames_never_crash_the_node(bench, drive) -> None:
    """Fuzz: frames on every id the node listens to, random lengths and bytes (seeded); SDO
    requests mostly address objects that exist, with random command bytes and data."""
    rng = random.Random(402)
    od = import_od(str(eds_path()), ID)
    keys = [
        (obj.index, sub)
        for obj in od.values()
        if obj.index >= 0x1000
        for sub in ([0] if isinstance(obj, ODVariable) else list(obj.subindices))
    ]
    commands = [0x40, 0x23, 0x27, 0x2B, 0x2F, 0x21, 0x20, 0x60, 0x70, 0x00, 0x10, 0x0B, 0x80, 0xA0]
    ids = [0x000, 0x080, 0x205, 0x305, 0x405, 0x505, 0x605, 0x605, 0x605, 0x701, 0x185, 0x7FF]
    bench.exchange("000#0105")
    for _ in range(4000):
        ident = rng.choice(ids)
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        if ident == 0x000 and rng.random() < 0.9:
            continue  # keep most NMT traffic out, or the node mostly resets
        if ident == 0x605 and rng.random() < 0.8:
            index, sub = rng.choice(keys)
            value = rng.choice([0, 1, 0xFF, rng.randrange(1 << 32)])
            data = bytes([rng.choice(commands), index & 0xFF, index >> 8, sub])
            data += value.to_bytes(4, "little")
        drive.handle(can.Message(arbitration_id=ident, data=data, is_extended_id=False))
        bench.clock.now += 0.0005
        drive.tick(bench.clock.now)
    answers = bench.received()
    aborts = {a[12:] for a in answers if a.startswith("585#80")}
    assert len(aborts) >= 8  # many different abort codes were given ...
    assert any(a.startswith(("585#4", "585#6")) for a in answers)  # ... and some answers
    assert any(a.startswith("085#") for a in answers)  # EMCY (bad RPDO / SYNC lengths)
    assert drive.nmt_state in tuple(NmtState)
