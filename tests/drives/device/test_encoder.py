"""The emulated CiA 406 encoder: device type, position value, preset, TPDO at SYNC."""

from __future__ import annotations

import pytest

from drives.device import Cia406Encoder
from drives.process_image import EncoderActuals
from hil.core.errors import ConfigError

ID = 9


def test_device_type_golden(bench, encoder) -> None:
    assert bench.exchange("609#4000100000000000") == ["589#4300100096010200"]


@pytest.mark.parametrize(
    ("steps", "operating", "expected"),
    [
        (12345, 0x0004, 12345 * 65536 // 65536),  # scaling on, 0x6001 = 0x6501
        (-1, 0x0004, 0x10000000 - 1),  # wraps into the total measuring range
        (12345, 0x0005, 0x10000000 - 12345),  # code sequence counter-clockwise
        (70_000, 0x0000, 70_000),  # scaling off: physical steps
    ],
)
def test_position_value(bench, encoder, plant, steps: int, operating: int, expected: int) -> None:
    assert bench.write(ID, 0x6000, 0, operating, 2) == 0
    plant.encoder = EncoderActuals(position_inc=steps)
    assert bench.read(ID, 0x6004) == expected
    assert bench.read(ID, 0x6500) == operating


def test_scaling_to_fewer_units_per_revolution(bench, encoder, plant) -> None:
    assert bench.write(ID, 0x6001, 0, 4096, 4) == 0
    assert bench.write(ID, 0x6002, 0, 4096 * 16, 4) == 0
    plant.encoder = EncoderActuals(position_inc=65536 * 3 + 32768)  # 3.5 revolutions
    assert bench.read(ID, 0x6004) == 4096 * 3 + 2048
    plant.encoder = EncoderActuals(position_inc=65536 * 17)  # 17 revolutions: wraps at 16
    assert bench.read(ID, 0x6004) == 4096
    assert bench.write(ID, 0x6001, 0, 65537, 4) == 0x06090031  # above the physical resolution
    assert bench.write(ID, 0x6002, 0, 65536 * 4097, 4) == 0x06090031


def test_preset(bench, encoder, plant) -> None:
    plant.encoder = EncoderActuals(position_inc=5000)
    assert bench.write(ID, 0x6003, 0, 100, 4) == 0
    assert bench.read(ID, 0x6004) == 100
    plant.encoder = EncoderActuals(position_inc=5010)
    assert bench.read(ID, 0x6004) == 110
    assert bench.write(ID, 0x6003, 0, 0x10000000, 4) == 0x06090031


def test_tpdo_at_sync(bench, encoder, plant) -> None:
    bench.exchange("000#0109")
    plant.encoder = EncoderActuals(position_inc=0x01020304)
    assert bench.exchange("080#") == ["189#04030201"]
    plant.encoder = EncoderActuals(position_inc=7)
    assert bench.exchange("080#") == ["189#07000000"]


def test_no_rpdo_objects(bench, encoder) -> None:
    assert bench.abort_code(ID, "609#4000140100000000") == 0x06020000


def test_bad_sample_argument() -> None:
    with pytest.raises(ConfigError, match="sample must be a callable"):
        Cia406Encoder(ID, clock=lambda: 0.0, send=lambda m: None, sample=3)  # type: ignore[arg-type]


def test_high_resolution_encoder(bench, plant) -> None:
    """A 20-bit, 2048-turn encoder (the gymnast's wrist): resolution set as power-on values."""
    steps, revs = 1 << 20, 2048
    node = Cia406Encoder(
        ID,
        clock=bench.clock,
        send=bench.pair.device_send,
        sample=plant.sample_encoder,
        parameters={0x6501: steps, 0x6502: revs, 0x6001: steps, 0x6002: steps * revs},
    )
    bench.add(node)
    assert bench.received() == ["709#00"]
    plant.encoder = EncoderActuals(position_inc=-1)  # one step below zero: wraps at 2^31
    assert bench.read(ID, 0x6004) == steps * revs - 1
    assert bench.write(ID, 0x6001, 0, steps + 1, 4) == 0x06090031
    assert bench.write(ID, 0x6002, 0, steps * revs + 1, 4) == 0x06090031


@pytest.mark.parametrize(
    ("parameters", "says"),
    [
        ({0x6001: 65537}, r"0x6001 \(=65537\) must be in \[1, 65536\]"),
        ({0x6501: 4096, 0x6001: 4096, 0x6002: 4096 * 4097}, r"0x6002 .* in \[1, 16777216\]"),
    ],
)
def test_inconsistent_resolution_parameters_are_refused(parameters, says: str) -> None:
    with pytest.raises(ConfigError, match=says):
        Cia406Encoder(ID, clock=lambda: 0.0, send=lambda m: None, parameters=parameters)
