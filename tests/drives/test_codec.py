"""PDO codecs: layout, round trip, strict range checks naming the signal."""

from __future__ import annotations

import struct

import pytest

from drives.codec import PdoCodec, PdoEntry
from hil.core.errors import ConfigError, ProtocolError


def _codec(*names: str) -> PdoCodec:
    return PdoCodec("RPDO1 of node 5", [PdoEntry.signal(n) for n in names])


def test_layout_is_little_endian_in_mapping_order() -> None:
    codec = _codec("controlword", "target_torque")
    assert codec.size == 4
    assert codec.bits == 32
    assert codec.encode((0x000F, -2)) == bytes([0x0F, 0x00, 0xFE, 0xFF])
    assert codec.decode(bytes([0x0F, 0x00, 0xFE, 0xFF])) == (0x000F, -2)
    assert codec.mapping_words() == (0x60400010, 0x60710010)
    layout = codec.layout()
    assert "bits  0..15  bytes 0..1  controlword (0x6040:00 UNSIGNED16)" in layout
    assert "bits 16..31  bytes 2..3  target_torque (0x6071:00 INTEGER16)" in layout


def test_round_trip_of_the_default_tpdo() -> None:
    codec = _codec("statusword", "position_actual", "torque_actual")
    values = (0x1237, -(2**31), 32767)
    data = codec.encode(values)
    assert data == struct.pack("<HiH", 0x1237, -(2**31), 32767 & 0xFFFF)
    assert codec.decode(data) == values


def test_out_of_range_value_names_the_signal() -> None:
    codec = _codec("controlword", "target_torque")
    with pytest.raises(ProtocolError, match=r"target_torque \(0x6071:00 INTEGER16\) = 40000"):
        codec.encode((0, 40000))
    with pytest.raises(ProtocolError, match=r"controlword .* = -1 outside \[0, 65535\]"):
        codec.encode((-1, 0))
    with pytest.raises(ProtocolError, match=r"target_torque .* is not an integer"):
        codec.encode((0, 1.5))  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="3 values given, the mapping has 2"):
        codec.encode((0, 0, 0))


def test_engineering_limits_are_checked_strictly() -> None:
    entry = PdoEntry("target_torque", 0x6071, 0, 0x0003, low=-1000, high=1000)
    codec = PdoCodec("RPDO1", [PdoEntry.signal("controlword"), entry])
    assert codec.encode((0, 1000)) == bytes([0, 0, 0xE8, 0x03])
    with pytest.raises(ProtocolError, match=r"target_torque .* = 1001 outside its limits"):
        codec.encode((0, 1001))


def test_decode_short_frame_is_an_error_longer_uses_the_mapped_part() -> None:
    codec = _codec("controlword", "target_torque")
    with pytest.raises(ProtocolError, match="3 data bytes, the mapping needs 4"):
        codec.decode(b"\x0f\x00\x01")
    assert codec.decode(b"\x0f\x00\x01\x00\xff\xff") == (0x0F, 1)


def test_dummy_entries_are_pad_bytes() -> None:
    codec = PdoCodec(
        "RPDO2",
        [
            PdoEntry.signal("controlword"),
            PdoEntry("pad", 0x0006, 0, 0x0006),
            PdoEntry.signal("target_torque"),
        ],
    )
    assert codec.size == 6
    assert codec.names == ("controlword", "target_torque")
    assert codec.decode(bytes([1, 0, 0xAA, 0xBB, 2, 0])) == (1, 2)
    assert codec.encode((1, 2)) == bytes([1, 0, 0, 0, 2, 0])
    assert "(dummy, ignored)" in codec.layout()


def test_construction_checks() -> None:
    with pytest.raises(ConfigError, match="80 bits"):
        _codec("statusword", "position_actual", "velocity_actual")
    with pytest.raises(ConfigError, match="unknown PDO signal 'speed'"):
        PdoEntry.signal("speed")
    with pytest.raises(ConfigError, match="byte-aligned integers only"):
        PdoCodec("x", [PdoEntry("name", 0x1008, 0, 0x0009)])
