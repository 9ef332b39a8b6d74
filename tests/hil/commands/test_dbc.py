"""``hil dbc``: the DBC it writes loads with cantools and decodes a real run's frames (read from
the run's frames.blf with python-can's reader) into the values the controller recorded, in rad
and N·m at the joints."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from hil.processes.emulator import ENCODER_RANGE_REVS
from hil.testing import run_hil

REPO = Path(__file__).resolve().parents[3]
GYMNAST = REPO / "scenarios" / "gymnast_case1.toml"


@pytest.fixture(scope="module")
def gymnast_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, dict[str, Any], Path]:
    """The gymnast on servo drives (three drives, one encoder), 0.2 s over the bus, and its DBC."""
    tmp = tmp_path_factory.mktemp("dbc")
    dbc = tmp / "gymnast.dbc"
    r = run_hil("dbc", str(GYMNAST), "--variant", "servo_coupled", "--out", str(dbc), cwd=tmp)
    assert r.returncode == 0, r.stderr
    assert f"hil dbc: {dbc}:" in r.stdout
    out = tmp / "run"
    r = run_hil(
        *("run", str(GYMNAST), "--variant", "servo_coupled", "--duration", "0.2"),
        *("--out", str(out), "--no-offline", "--no-recording", "--json", "--quiet"),
        cwd=tmp,
    )
    assert r.stdout.strip(), r.stderr
    report = json.loads(r.stdout)
    assert report["outcome"] == "ok", report["error"]
    return cantools.database.load_file(str(dbc)), report, out


def _decoded(db: Any, log: Path) -> dict[str, list[Any]]:
    """Every signal of every frame of ``log`` that ``db`` knows, in order, by name."""
    values: dict[str, list[Any]] = defaultdict(list)
    known = {m.frame_id for m in db.messages}
    with can.LogReader(str(log)) as reader:
        for frame in reader:
            if frame.arbitration_id in known:
                for name, value in db.decode_message(frame.arbitration_id, frame.data).items():
                    values[name].append(value)
    return values


@pytest.mark.slow
def test_the_dbc_decodes_the_runs_frames_into_the_controllers_values(gymnast_run: Any) -> None:
    db, _, out = gymnast_run
    values = _decoded(db, out / "frames.blf")
    with np.load(out / "control.npz") as control:
        position, torque_cmd = control["position"], control["torque_cmd"]
    joints = ("wrist", "shoulder", "hip", "knee")  # the gymnast's joints; the wrist is passive
    # the drives' TPDO1: the positions the controller read are among those decoded, in rad
    for k, joint in enumerate(("shoulder", "hip", "knee")):
        decoded = np.array(values[f"{joint}_position_actual"], dtype=float)
        recorded = position[:, joints.index(joint)]
        step = db.get_message_by_name(f"{joint}_TPDO1").get_signal_by_name(
            f"{joint}_position_actual"
        )
        assert step.unit == "rad"
        gaps = np.min(np.abs(recorded[:, None] - decoded[None, :]), axis=1)
        assert np.all(gaps < 1e-9), f"{joint}: {gaps.max()} rad from any decoded position"
        assert np.ptp(recorded) > 10 * step.scale  # the joint moved: not a match of zeros
        # RPDO1: the torque commands, in N·m at the joint, within one per mille of rated torque
        commands = np.array(values[f"{joint}_target_torque"], dtype=float)
        quantum = (
            db.get_message_by_name(f"{joint}_RPDO1")
            .get_signal_by_name(f"{joint}_target_torque")
            .scale
        )
        gaps = np.min(np.abs(torque_cmd[:, k][:, None] - commands[None, :]), axis=1)
        assert np.all(gaps <= quantum * (1 + 1e-9)), f"{joint}: torque {gaps.max()} N·m off"
        assert np.max(np.abs(commands)) > 10 * quantum
    # the encoder of the passive wrist (CiA 406, unsigned, wraps at its range)
    wrist = np.array(values["wrist_encoder_position_value"], dtype=float)
    signal = db.get_message_by_name("wrist_encoder_TPDO1").get_signal_by_name(
        "wrist_encoder_position_value"
    )
    span = signal.maximum + signal.scale  # it counts modulo its range 0x6002, in rad
    assert span == pytest.approx(ENCODER_RANGE_REVS * 2 * math.pi)  # the emulated encoder's
    recorded = np.mod(position[:, 0], span)
    gaps = np.min(np.abs(recorded[:, None] - wrist[None, :]), axis=1)
    assert np.all(np.minimum(gaps, span - gaps) < 2 * math.pi / 2**20 + 1e-9)


@pytest.mark.slow
def test_the_dbc_names_the_nodes_and_their_states(gymnast_run: Any) -> None:
    db, report, out = gymnast_run
    assert [n.name for n in db.nodes] == ["master", "shoulder", "hip", "knee", "wrist_encoder"]
    assert db.get_message_by_name("shoulder_TPDO1").frame_id == 0x181
    assert db.get_message_by_name("wrist_encoder_TPDO1").frame_id == 0x184
    assert db.get_message_by_name("SYNC").cycle_time == 1  # ms, the 1 kHz control rate
    values = _decoded(db, out / "frames.blf")
    states = {str(v) for v in values["shoulder_nmt_state"]}
    assert {"boot_up", "operational"} <= states, states
    assert len(values["shoulder_statusword"]) >= report["cycles"]


def test_bad_out_is_refused_with_exit_2(tmp_path: Path) -> None:
    r = run_hil("dbc", str(GYMNAST), "--out", str(tmp_path / "bus.txt"), cwd=tmp_path)
    assert r.returncode == 2
    assert "--out" in r.stderr
    assert ".dbc" in r.stderr
    assert not (tmp_path / "bus.txt").exists()


def test_the_dbc_takes_the_node_ids_of_the_bus_file(tmp_path: Path) -> None:
    """Node ids moved by a bus file (drives 11..13, the encoder 14, the master 42): the DBC's
    PDOs, heartbeats and EMCYs carry them."""
    bus = tmp_path / "bus.toml"
    bus.write_text(
        "[bus]\nmaster_node_id = 42\n\n"
        "[bus.nodes]\nshoulder = 11\nhip = 12\nknee = 13\nwrist = 14\n"
    )
    dbc = tmp_path / "moved.dbc"
    args = ("dbc", str(GYMNAST), "--variant", "servo_coupled", "--bus-config", str(bus))
    r = run_hil(*args, "--out", str(dbc), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    db: Any = cantools.database.load_file(str(dbc))
    ids = {m.frame_id for m in db.messages}
    for nid in (11, 12, 13, 14):
        assert {0x180 + nid, 0x700 + nid, 0x080 + nid} <= ids, hex(nid)
    assert 0x700 + 42 in ids
    assert not ids & {0x181, 0x701, 0x764}  # nothing left at the bench's default ids
