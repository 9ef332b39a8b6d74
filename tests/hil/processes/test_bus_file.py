"""One bus file for both sides (``[bus]`` / ``--bus-config FILE``): node ids 11..14 and master 42
honoured by ``hil emulate``, ``hil control``, ``hil run`` and ``hil check``; identities and the
reactions to a lost master, checked with canopen as an independent master."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from hil.core.config import load_bus_config, load_scenario
from hil.core.errors import ConfigError
from hil.testing import run_hil

from .conftest import GYMNAST, REPO, EmulatorProcess, connect_master, disconnect_master, spec_of

VENDOR, PRODUCT = 0x0000ABCD, 0x00001234

BUS_FILE = f"""
[bus]
master_node_id = 42
heartbeat_ms = 50
bitrate = 1000000

[bus.nodes]
shoulder = 11
hip = 12
knee = 13
wrist = 14

[bus.identity.shoulder]
vendor_id = {VENDOR}
product_code = {PRODUCT}

[bus.on_master_loss]
abort_connection = 3
quick_stop = 2
error_behaviour = 0
"""


@pytest.fixture
def bus_file(tmp_path: Path) -> Path:
    path = tmp_path / "bus.toml"
    path.write_text(BUS_FILE)
    return path


def test_the_bus_file_loads_and_names_bad_keys(tmp_path: Path, bus_file: Path) -> None:
    bus = load_bus_config(bus_file)
    assert bus.master_node_id == 42
    assert dict(bus.nodes) == {"shoulder": 11, "hip": 12, "knee": 13, "wrist": 14}
    assert bus.identity["shoulder"].product_code == PRODUCT
    assert bus.on_master_loss.abort_connection == 3
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus]\nmaster_node_id = 200\n")
    with pytest.raises(ConfigError, match=r"bad.toml: bus.master_node_id: \(=200\) must be a node"):
        load_bus_config(bad)
    bad.write_text("[bus.on_master_loss]\nabort_connection = 7\n")
    with pytest.raises(ConfigError, match=r"bus.on_master_loss.abort_connection: \(=7\)"):
        load_bus_config(bad)
    bad.write_text("[bus]\nbaudrate = 5\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) bus.baudrate"):
        load_bus_config(bad)
    # the same table in a scenario
    scenario = tmp_path / "gymnast.toml"
    scenario.write_text(GYMNAST.read_text() + BUS_FILE)
    assert load_scenario(scenario).bus == bus.__class__(
        **{**vars(bus), "source": bus_source(scenario)}
    )


def bus_source(path: Path) -> str:
    return f"{path}: [bus]"


def test_hil_check_models_the_bus_files_nodes_and_wire(bus_file: Path, tmp_path: Path) -> None:
    out = run_hil("check", str(GYMNAST), "--bus-config", str(bus_file))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "on a 1 Mbit/s wire; drives [11, 12, 13], encoders [14], master 42" in out.stdout
    # the bus file's bitrate is the timing model's: at 500 kbit/s a 1 kHz cycle does not fit
    slow = tmp_path / "slow.toml"
    slow.write_text(BUS_FILE.replace("bitrate = 1000000", "bitrate = 500000"))
    out = run_hil("check", str(GYMNAST), "--bus-config", str(slow))
    assert out.returncode == 1
    assert re.search(r"one SYNC cycle needs \d+ % of its period on a 500 kbit/s wire", out.stdout)
    bad = tmp_path / "elbow.toml"
    bad.write_text("[bus.nodes]\nelbow = 3\n")
    out = run_hil("check", str(GYMNAST), "--bus-config", str(bad))
    assert out.returncode == 1
    assert "bus.nodes.elbow: no joint 'elbow'; the mechanism has wrist, shoulder, hip, knee" in (
        out.stdout
    )


def test_emulator_and_controller_take_their_node_ids_from_one_bus_file(
    start_emulator: Callable[..., EmulatorProcess], bus_file: Path, tmp_path: Path
) -> None:
    spec = spec_of("loopback")
    emu = start_emulator(GYMNAST, spec, "lockstep", "--bus-config", str(bus_file))
    assert (emu.ready["drives"], emu.ready["encoders"], emu.ready["master"]) == (
        [11, 12, 13],
        [14],
        42,
    )
    check = run_hil(
        "control", str(GYMNAST), "--bus", str(spec), "--check", "--bus-config", str(bus_file)
    )
    assert check.returncode == 0, check.stdout + check.stderr
    assert "4 (11, 12, 13, 14)" in check.stdout
    assert f"0x{PRODUCT:08X}" in check.stdout
    # a run: the controller configures what the bus file says
    run = run_hil(
        "control",
        str(GYMNAST),
        *("--bus", str(spec), "--bus-config", str(bus_file), "--duration", "0.05"),
    )
    assert run.returncode == 0, run.stderr
    net = connect_master(spec)
    try:
        net.send_message(0x000, bytes([0x80, 11]))  # NMT pre-operational: SDO again after the stop
        node = net.add_node(11)
        assert node.sdo.upload(0x6007, 0) == (3).to_bytes(2, "little", signed=True)
        assert node.sdo.upload(0x605A, 0) == (2).to_bytes(2, "little", signed=True)
        assert node.sdo.upload(0x1029, 1) == b"\x00"
        consumer = int.from_bytes(node.sdo.upload(0x1016, 1), "little")
        assert (consumer >> 16, consumer & 0xFFFF) == (42, 150)  # master 42, 3 x 50 ms
        assert int.from_bytes(node.sdo.upload(0x1018, 2), "little") == PRODUCT
    finally:
        disconnect_master(net)
    # another identity expected: refused, the mismatch named
    other = tmp_path / "other.toml"
    other.write_text(BUS_FILE.replace(f"product_code = {PRODUCT}", "product_code = 7"))
    out = run_hil(
        "control", str(GYMNAST), "--bus", str(spec), "--check", "--bus-config", str(other)
    )
    assert out.returncode == 1
    assert f"node 11: 0x1018:2 product_code: found 0x{PRODUCT:08X}, expected 0x00000007" in (
        out.stdout
    )
    emu.stop()


def test_hil_run_with_a_bus_file(bus_file: Path, tmp_path: Path) -> None:
    out_dir = tmp_path / "run"
    out = run_hil(
        "run",
        str(GYMNAST),
        *("--duration", "0.05", "--out", str(out_dir), "--bus-config", str(bus_file)),
        *("--no-offline", "--no-recording", "--json", "--quiet"),
        timeout=180,
    )
    report = json.loads(out.stdout)
    assert report["outcome"] == "ok", report.get("error")
    ids = set()
    with can.BLFReader(str(out_dir / "frames.blf")) as frames:
        for msg in frames:
            ids.add(msg.arbitration_id)
    assert 0x700 + 42 in ids  # the master's heartbeat
    assert {0x180 + n for n in (11, 12, 13, 14)} <= ids  # the nodes' TPDOs
    assert not {0x181, 0x182, 0x183, 0x184} & ids
    run_json = json.loads((out_dir / "run.json").read_text())
    assert run_json["bus_config"] == str(bus_file.resolve())


LIMITS_FILE = """
[bus]
enable_torque_limit = 0.5

[bus.limits.shaft]
position_max = 0.4
torque_max = 20.0

[bus.zero_offset]
shaft = 0.1
"""


def _sdo_writes(
    frames: list[can.Message], node: int, index: int, sub: int
) -> list[tuple[int, int]]:
    """The values of the expedited SDO downloads to ``index:sub`` of ``node``, in order, with
    the position of each in ``frames``."""
    out = []
    for i, m in enumerate(frames):
        d = bytes(m.data)
        request = m.arbitration_id == 0x600 + node and len(d) == 8 and d[0] & 0xE3 == 0x23
        if request and int.from_bytes(d[1:3], "little") == index and d[3] == sub:
            n = 4 - ((d[0] >> 2) & 3)
            out.append((i, int.from_bytes(d[4 : 4 + n], "little", signed=True)))
    return out


def test_limits_zero_offset_and_a_first_enable_at_reduced_torque(tmp_path: Path) -> None:
    import numpy as np

    from hil.core.config import load_scenario
    from plant_emulator.build import build_plant
    from plant_emulator.drive import ServoDrive

    bus_file = tmp_path / "limits.toml"
    bus_file.write_text(LIMITS_FILE)
    scenario = REPO / "scenarios" / "motor_step.toml"
    out_dir = tmp_path / "run"
    out = run_hil(
        "run",
        str(scenario),
        *("--duration", "0.3", "--out", str(out_dir), "--bus-config", str(bus_file)),
        *("--no-offline", "--no-recording", "--json", "--quiet"),
        timeout=180,
    )
    report = json.loads(out.stdout)
    assert report["error"] is None or "incident" not in str(report["error"]), report
    drive = build_plant(load_scenario(scenario).variants[0].plant).drives[0]
    res = 2 * np.pi / (drive.encoder_cpr * drive.gear_ratio)
    joint_nm_per_pm = drive.gear_ratio * round(drive.rated_torque * 1000) / 1e6
    with can.BLFReader(str(out_dir / "frames.blf")) as reader:
        frames = list(reader)
    # written at start-up, through the drive's scaling, with the zero offset
    limit_inc = int(np.floor((0.4 - 0.1) / res))
    assert [v for _, v in _sdo_writes(frames, 1, 0x607D, 2)] == [limit_inc]
    torque_pm = int(np.floor(20.0 / joint_nm_per_pm))
    max_writes = _sdo_writes(frames, 1, 0x6072, 0)
    # 0x6072: the limit, then the first enable at half of it, then the limit again
    assert [v for _, v in max_writes] == [torque_pm, int(np.floor(0.5 * torque_pm)), torque_pm]
    enable = [i for i, v in _sdo_writes(frames, 1, 0x6040, 0) if v == 0x0F]
    assert max_writes[1][0] < enable[0] < max_writes[2][0]
    # the zero offset: the drive reports from 0.1 rad, the controller sees the joint angle
    with np.load(out_dir / "truth.npz") as t:
        q, tau = t["q"][:, 0], t["tau"][:, 0]
    with np.load(out_dir / "control.npz") as c:
        position, statusword = c["position"][:, 0], c["statusword"][:, 0]
        torque_cmd = c["torque_cmd"][:, 0]
    first = next(m for m in frames if m.arbitration_id == 0x181)
    assert int.from_bytes(bytes(first.data[2:6]), "little", signed=True) == int(
        np.floor(-0.1 / res + 1e-9)
    )
    assert abs(position[0] - q[0]) < 2 * res
    # enforced by the emulated drive: its torque clamped to the limit (its current loop
    # overshoots a step of command, so the peak is above 20 N·m but well below the drive's own
    # peak, 3 x rated) ...
    assert isinstance(drive, ServoDrive)
    own_peak = drive.gear_ratio * drive.motor.K_T * drive.current_limit
    assert tau.max() < 0.8 * own_peak
    # the drive's verdict each cycle (bit 11 at SYNC k, on the command of cycle k - 1 and the
    # position sampled at SYNC k: truth row k): no torque outward past 0.4 rad, else as commanded
    n = min(len(q), len(statusword), len(torque_cmd))
    limited = (statusword[1:n] & 0x0800) != 0
    pushed_out = (q[1:n] > 0.41) & (torque_cmd[: n - 1] > 0.5)
    inside = (q[1:n] < 0.39) | (torque_cmd[: n - 1] < -0.5)
    assert pushed_out.any(), "the run never met its limit: it shows nothing"
    assert inside.any()
    assert limited[pushed_out].all()
    assert not limited[inside].any()


def test_the_bus_file_of_docs_physical_drives_loads(tmp_path: Path) -> None:
    """The bus file a user copies from docs/physical-drives.md is one the bench reads, every key
    as the doc says it (a renamed key would be refused by name)."""
    doc = (REPO / "docs" / "physical-drives.md").read_text()
    block = next(b for b in re.findall(r"```toml\n(.*?)```", doc, re.S) if "[bus]" in b)
    path = tmp_path / "bus.toml"
    path.write_text(block)
    bus = load_bus_config(path)
    assert bus.master_node_id == 42
    assert dict(bus.nodes) == {"shoulder": 11, "hip": 12, "knee": 13, "wrist": 14}
    assert bus.identity["shoulder"].vendor_id == 0x9A
    assert bus.on_master_loss.abort_connection == 3
    assert bus.limits["shoulder"].torque_max == 400.0
    assert bus.zero_offset["shoulder"] == 0.0123
