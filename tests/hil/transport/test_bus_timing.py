"""Bus timing model against frames worked out by hand, worst-case bounds and arbitration order.

The hand values: each frame's bits are written out below (SOF first, stuff bits in brackets),
with the CRC-15 found by polynomial long division (message * x^15 mod g), not by a shift
register as in the module.
"""

from __future__ import annotations

import random

import can
import pytest

from hil.core.errors import ConfigError
from hil.transport.bus_timing import (
    FD_DATA_LENGTHS,
    INTERFRAME_SPACE_BITS,
    Frame,
    QueuedFrame,
    crc15,
    frame_bits,
    frame_duration,
    frame_length,
    max_frame_rate,
    schedule_cycle,
    stuffed_region,
)

TRAILER = 1 + 1 + 1 + 7 + INTERFRAME_SPACE_BITS  # CRC delimiter, ACK slot, ACK delimiter, EOF, IFS


def unbracket(text: str) -> list[int]:
    return [int(c) for c in text if c in "01"]


def crc_by_division(bits: list[int]) -> int:
    """CRC-15: remainder of (bits * x^15) / (x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1)."""
    generator = (1 << 15) | 0x4599
    m = int("".join(map(str, bits)), 2) << 15
    while m.bit_length() > 15:
        m ^= generator << (m.bit_length() - 16)
    return m


# -- classical frames, by hand -----------------------------------------------------------------

# SYNC, COB-ID 0x080, DLC 0:
#   SOF 0 | ID 000 1000 0000 | RTR 0 | IDE 0 | r0 0 | DLC 0000 | CRC 001 1100 0000 0101
SYNC_UNSTUFFED = "0000100000000000000"
SYNC_CRC = 0b001110000000101
SYNC_STUFFED = "00001 00000[1] 00000[1] 0000 0[1] 0 111 00000[1] 00 101"

# TPDO1 of node 1 (COB-ID 0x181), 8 bytes 37 02 00 10 00 00 00 00 (statusword 0x0237, ...)
PDO_DATA = bytes.fromhex("3702001000000000")
PDO_CRC = 0x07FA
PDO_STUFFED = (
    "0001100000[1]01000100000[1]11011100000[1]0100000[1]00000[1]00100000[1]00000[1]00000[1]"
    "00000[1]00000[1]00000[1]00000[1]00000[1]1111[0]1111010"
)

# base ID 0, 8 zero bytes: long dominant runs, a stuff bit every five bits
ZEROS_CRC = 0x145B
ZEROS_STUFFED = (
    "00000[1]00000[1]00000[1]100000[1]00000[1]00000[1]00000[1]00000[1]00000[1]00000[1]"
    "00000[1]00000[1]00000[1]00000[1]00000[1]00000[1]00001010001011011"
)


def test_sync_frame_by_hand() -> None:
    sync = Frame(0x080)
    assert crc_by_division(unbracket(SYNC_UNSTUFFED)) == SYNC_CRC
    header, _ = sync.header_bits()
    assert header == unbracket(SYNC_UNSTUFFED)
    assert crc15(header) == SYNC_CRC
    assert stuffed_region(sync) == unbracket(SYNC_STUFFED)
    length = frame_length(sync)
    assert length.stuff_bits == SYNC_STUFFED.count("[") == 4
    # 34 bits SOF..CRC + 4 stuff + 10 trailer + 3 IFS
    assert frame_bits(sync) == 34 + 4 + 10 + 3 == 51
    assert frame_duration(sync, 1_000_000) == pytest.approx(51e-6)
    assert frame_duration(sync, 500_000) == pytest.approx(102e-6)


def test_eight_byte_pdo_by_hand() -> None:
    pdo = Frame(0x181, PDO_DATA)
    bits = pdo.header_bits()[0] + [int(c) for b in PDO_DATA for c in f"{b:08b}"]
    assert crc15(bits) == crc_by_division(bits) == PDO_CRC
    assert stuffed_region(pdo) == unbracket(PDO_STUFFED)
    assert frame_bits(pdo) == 34 + 64 + 14 + TRAILER == 125
    assert frame_length(pdo).stuff_bits == PDO_STUFFED.count("[") == 14


def test_all_zero_frame_by_hand() -> None:
    frame = Frame(0x000, bytes(8))
    assert crc_by_division(frame.header_bits()[0] + [0] * 64) == ZEROS_CRC
    assert stuffed_region(frame) == unbracket(ZEROS_STUFFED)
    assert frame_bits(frame) == 98 + 16 + TRAILER == 127


def test_remote_and_extended_layout() -> None:
    remote = Frame(0x701, is_remote_frame=True, dlc=1)
    header, _ = remote.header_bits()
    #                      SOF  ID 111 0000 0001   RTR IDE r0 DLC 0001
    assert header == unbracket("0 11100000001 1 0 0 0001")
    ext = Frame(0x1ABCDE0, is_extended_id=True)
    header, _ = ext.header_bits()
    ident = 0x1ABCDE0
    expected = f"0 {ident >> 18:011b} 1 1 {ident & 0x3FFFF:018b} 0 0 0 0000"
    assert header == unbracket(expected)


@pytest.mark.parametrize(
    ("frame", "bits"),
    [
        # Davis et al. (2007): (g + 8s + 13 + floor((g + 8s - 1) / 4)) with g = 34 / 54
        (Frame(0x7FF, bytes(8)), 135),
        (Frame(0x000), 55),
        (Frame(0x1FFFFFFF, bytes(8), is_extended_id=True), 160),
        (Frame(0x000, is_extended_id=True), 80),
        (Frame(0x123, bytes(4)), 34 + 32 + 13 + (34 + 32 - 1) // 4),
    ],
)
def test_classical_worst_case_matches_the_textbook_bound(frame: Frame, bits: int) -> None:
    assert frame_bits(frame, worst_case=True) == bits


def test_actual_stuffing_never_exceeds_the_worst_case() -> None:
    rng = random.Random(4)
    patterns = [0x00, 0xFF, 0x0F, 0xF0, 0x1E, 0x83, 0xC1, 0xE0, 0x55]
    for _ in range(3000):
        fd = rng.random() < 0.5
        ext = rng.random() < 0.5
        n = rng.choice(FD_DATA_LENGTHS if fd else range(9))
        data = bytes(rng.choice([*patterns, rng.randrange(256)]) for _ in range(n))
        frame = Frame(
            rng.randrange(1 << (29 if ext else 11)),
            data,
            is_extended_id=ext,
            is_fd=fd,
            bitrate_switch=fd and rng.random() < 0.5,
        )
        actual, worst = frame_length(frame), frame_length(frame, worst_case=True)
        assert actual.nominal_bits <= worst.nominal_bits, frame
        assert actual.data_bits <= worst.data_bits, frame


# -- CAN FD, by hand -------------------------------------------------------------------------


def test_fd_frame_without_dynamic_stuffing() -> None:
    # SOF 0 | ID 001 0010 0011 | RRS 0 | IDE 0 | FDF 1 | res 0 | BRS 0 | ESI 0 | DLC 1001 (12 B)
    # then 12 x 0x55: no run reaches five. CRC field: FSB + 4 stuff count + 17 CRC + 5 FSB = 27.
    frame = Frame(0x123, bytes([0x55] * 12), is_fd=True)
    assert stuffed_region(frame) == unbracket("0 00100100011 0 0 1 0 0 0 1001" + "01010101" * 12)
    length = frame_length(frame)
    assert length.stuff_bits == 0
    assert length.fixed_stuff_bits == 6
    assert length.total_bits == 22 + 96 + 27 + TRAILER == 158
    brs = frame_length(Frame(0x123, bytes([0x55] * 12), is_fd=True, bitrate_switch=True))
    # SOF..BRS (17) + CRC delimiter .. IFS (13) nominal; ESI, DLC, data, CRC field at data rate
    assert (brs.nominal_bits, brs.data_bits) == (17 + 13, 5 + 96 + 27)
    assert brs.duration(1_000_000, 5_000_000) == pytest.approx(30e-6 + 128 / 5e6)


def test_fd_fixed_stuff_bit_replaces_a_dynamic_one_after_the_data() -> None:
    # ID 0, 1 byte: SOF + ID + RRS + IDE = 14 zeros -> 00000[1]00000[1]0000, FDF 1,
    # res BRS ESI DLC 000 -> 00000[1]0 1; data 1110 0000 ends on five zeros: the stuff bit that
    # would follow is the fixed stuff bit before the stuff count (ISO 11898-1:2015, 10.5).
    frame = Frame(0x000, b"\xe0", is_fd=True)
    assert stuffed_region(frame) == unbracket("00000[1]00000[1]0000 1 00000[1]01 11100000")
    assert frame_length(frame).stuff_bits == 3
    assert frame_bits(frame) == 30 + 3 + 27 + TRAILER == 73
    # the same frame with BRS: BRS=1 breaks the run, two stuff bits, both before BRS
    brs = frame_length(Frame(0x000, b"\xe0", is_fd=True, bitrate_switch=True))
    assert (brs.nominal_bits, brs.data_bits, brs.stuff_bits) == (17 + 2 + 13, 5 + 8 + 27, 2)


def test_fd_crc21_and_worst_case() -> None:
    # 64 bytes: stuffed region L = 22 + 512 = 534 bits, at most floor((534 - 2) / 4) = 133 stuff
    # bits; CRC field 4 + 21 + 7 FSB = 32 bits
    worst = frame_length(Frame(0x123, bytes(64), is_fd=True), worst_case=True)
    assert worst.fixed_stuff_bits == 7
    assert worst.stuff_bits == 133
    assert worst.total_bits == 534 + 133 + 32 + TRAILER == 712
    # with BRS: SOF..BRS (17 bits) holds floor((17 - 2) / 4) = 3 of them
    brs = frame_length(Frame(0x123, bytes(64), is_fd=True, bitrate_switch=True), worst_case=True)
    assert brs.nominal_bits == 17 + 3 + 13
    assert brs.data_bits == 712 - 33
    assert frame_length(Frame(0x1, bytes(16), is_fd=True)).fixed_stuff_bits == 6
    assert frame_length(Frame(0x1, bytes(20), is_fd=True)).fixed_stuff_bits == 7


def test_max_frame_rate_of_a_1mbit_bus() -> None:
    assert max_frame_rate(Frame(0x181, bytes(8)), 1_000_000, worst_case=True) == pytest.approx(
        1e6 / 135
    )
    assert max_frame_rate(Frame(0x080), 1_000_000) == pytest.approx(1e6 / 51)


# -- validation and python-can messages ------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "says"),
    [
        ({"arbitration_id": 0x800}, r"arbitration_id \(=0x800\) must be in \[0, 0x7ff\]"),
        ({"arbitration_id": 1 << 29, "is_extended_id": True}, "29-bit"),
        ({"arbitration_id": 1, "data": bytes(9)}, "classical data length"),
        ({"arbitration_id": 1, "data": bytes(9), "is_fd": True}, "FD data length"),
        ({"arbitration_id": 1, "is_fd": True, "is_remote_frame": True}, "no remote frames"),
        ({"arbitration_id": 1, "data": b"x", "is_remote_frame": True}, "carries no data"),
        ({"arbitration_id": 1, "bitrate_switch": True}, "set is_fd"),
        ({"arbitration_id": 1, "data": b"xy", "dlc": 3}, "does not match"),
    ],
)
def test_frame_validation_names_the_field(kwargs: dict[str, object], says: str) -> None:
    with pytest.raises(ConfigError, match=says):
        Frame(**kwargs)  # type: ignore[arg-type]


def test_bitrate_validation() -> None:
    sync = Frame(0x080)
    with pytest.raises(ConfigError, match=r"bitrate \(=2000000\) must be in"):
        frame_duration(sync, 2_000_000)
    with pytest.raises(ConfigError, match="data_bitrate is required"):
        frame_duration(Frame(1, is_fd=True, bitrate_switch=True), 1_000_000)
    with pytest.raises(ConfigError, match="data_bitrate"):
        frame_duration(sync, 500_000, 250_000)


def test_frame_from_python_can_message() -> None:
    msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=PDO_DATA)
    assert Frame.from_message(msg) == Frame(0x181, PDO_DATA)
    fd = can.Message(
        arbitration_id=0x5, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(20)
    )
    assert Frame.from_message(fd) == Frame(0x5, bytes(20), is_fd=True, bitrate_switch=True)
    rtr = can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1)
    assert Frame.from_message(rtr).dlc == 1
    with pytest.raises(ConfigError, match="error frame"):
        Frame.from_message(can.Message(is_error_frame=True))


# -- arbitration -------------------------------------------------------------------------------


def ids(schedule_frames: list[QueuedFrame]) -> list[int]:
    schedule = schedule_cycle(schedule_frames, bitrate=1_000_000, period=1e-3)
    return [d.queued.frame.arbitration_id for d in schedule.departures]


def test_lowest_identifier_wins_among_queue_heads() -> None:
    frames = [
        QueuedFrame(Frame(0x201, bytes(8)), "master"),
        QueuedFrame(Frame(0x182, bytes(8)), "drive2"),
        QueuedFrame(Frame(0x080), "master"),
        QueuedFrame(Frame(0x181, bytes(8)), "drive1"),
        QueuedFrame(Frame(0x202, bytes(8)), "master"),
    ]
    # master's FIFO is 0x201, 0x080, 0x202 (given order): 0x201 blocks SYNC behind it
    assert ids(frames) == [0x181, 0x182, 0x201, 0x080, 0x202]
    frames[0], frames[2] = frames[2], frames[0]  # SYNC first in the master's queue
    assert ids(frames) == [0x080, 0x181, 0x182, 0x201, 0x202]


def test_fifo_queue_causes_priority_inversion() -> None:
    frames = [
        QueuedFrame(Frame(0x300), "a"),
        QueuedFrame(Frame(0x100), "a"),
        QueuedFrame(Frame(0x200), "b"),
    ]
    assert ids(frames) == [0x200, 0x300, 0x100]


def test_base_frame_beats_extended_and_data_beats_remote() -> None:
    frames = [
        QueuedFrame(Frame(0x123 << 18, is_extended_id=True), "ext"),
        QueuedFrame(Frame(0x123, is_remote_frame=True), "rtr"),
        QueuedFrame(Frame(0x124), "later"),
        QueuedFrame(Frame(0x123), "data"),
    ]
    assert ids(frames) == [0x123, 0x123, 0x123 << 18, 0x124]
    schedule = schedule_cycle(frames, bitrate=1_000_000, period=1e-3)
    assert [d.queued.node for d in schedule.departures] == ["data", "rtr", "ext", "later"]


def test_departure_times_with_enqueue_times_and_idle_bus() -> None:
    a = QueuedFrame(Frame(0x300, bytes(8)), "a", 0.0)
    b = QueuedFrame(Frame(0x100, bytes(2)), "b", 10e-6)  # arrives while a is on the wire
    c = QueuedFrame(Frame(0x050), "c", 500e-6)  # arrives on an idle bus
    schedule = schedule_cycle([c, b, a], bitrate=1_000_000, period=1e-3)
    da, db, dc = schedule.departures
    assert [d.queued for d in schedule.departures] == [a, b, c]
    bits = [frame_bits(q.frame) for q in (a, b, c)]
    assert da.start == 0.0
    assert da.end == pytest.approx(bits[0] * 1e-6)
    assert db.start == pytest.approx(da.end)
    assert db.latency == pytest.approx(da.end + bits[1] * 1e-6 - 10e-6)
    assert dc.start == pytest.approx(500e-6)
    assert schedule.end_time == pytest.approx(500e-6 + bits[2] * 1e-6)
    assert schedule.bus_time == pytest.approx(sum(bits) * 1e-6)
    assert schedule.load == pytest.approx(sum(bits) * 1e-6 / 1e-3)
    assert schedule.fits


def test_cycle_load_and_fit() -> None:
    # SYNC, three TPDOs of 8 bytes, three RPDOs queued when the controller is done at 300 us
    frames = [QueuedFrame(Frame(0x080), "master")]
    frames += [QueuedFrame(Frame(0x180 + n, bytes(8)), f"drive{n}") for n in (1, 2, 3)]
    frames += [QueuedFrame(Frame(0x200 + n, bytes(8)), "master", 300e-6) for n in (1, 2, 3)]
    total = sum(frame_bits(q.frame) for q in frames)
    ok = schedule_cycle(frames, bitrate=1_000_000, period=1e-3)
    assert ok.bus_time == pytest.approx(total * 1e-6)
    assert ok.fits
    assert 0 < ok.load < 1
    worst = schedule_cycle(frames, bitrate=1_000_000, period=1e-3, worst_case=True)
    assert worst.bus_time > ok.bus_time
    tight = schedule_cycle(frames, bitrate=1_000_000, period=0.5e-3)
    assert not tight.fits  # the RPDOs start at 300 us and need more than 200 us
    assert tight.end_time > 0.5e-3
    slow = schedule_cycle(frames, bitrate=125_000, period=1e-3)
    assert slow.load > 1
    assert not slow.fits


def test_schedule_rejects_shared_identifiers_and_bad_periods() -> None:
    twice = [QueuedFrame(Frame(0x181), "drive1"), QueuedFrame(Frame(0x181), "drive2")]
    with pytest.raises(ConfigError, match="sent by two nodes"):
        schedule_cycle(twice, bitrate=1_000_000, period=1e-3)
    with pytest.raises(ConfigError, match="period"):
        schedule_cycle([], bitrate=1_000_000, period=0.0)
    with pytest.raises(ConfigError, match="enqueue_time"):
        QueuedFrame(Frame(1), "x", -1e-6)
    empty = schedule_cycle([], bitrate=1_000_000, period=1e-3)
    assert empty.departures == ()
    assert empty.fits
