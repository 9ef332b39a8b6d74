"""The two transports carry the same bench: a lockstep run gives the same frames, CAN-ID by
CAN-ID, over the loopback transport and over SocketCAN vcan0 (run under ``hil vcan`` where the
kernel has no vcan: ``hil vcan -- pytest -m socketcan``).

What is compared is every frame before the run's 201st SYNC (0-based :data:`COMPARED`): the
start-up and the control cycles of the 0.2 s run. After its last cycle the controller goes on
sending SYNC and heartbeats until ``hil run`` stops it, on the wall clock, without waiting for
the emulator's answers: how long that tail is, and whether a node's heartbeat due at one of its
SYNCs reaches the log before the next SYNC, depends on the machine, not on the transport (CI
once saw node 3's one heartbeat fall on either side of the shorter log's last SYNC).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest

from hil.results.rundir import FRAMES_LOG
from hil.testing import scaled, socketcan_spec
from hil.transport.bus import BusSpec

REPO = Path(__file__).resolve().parents[3]
SYNC = 0x080
#: frames before this SYNC (0-based) are compared: no later than the first after the run's
#: 200 cycles, lockstep all of them (each waits for the emulator's answers to the one before)
COMPARED = 200


def _lockstep_frames(spec: BusSpec, scenario: str, out: Path) -> list[can.Message]:
    """``hil run SCENARIO --mode lockstep`` on ``spec`` (its report ok); the frames it logged."""
    done = subprocess.run(
        [
            *(sys.executable, "-m", "hil", "run", str(REPO / "scenarios" / scenario)),
            *("--mode", "lockstep", "--duration", "0.2", "--bus", str(spec)),
            *("--out", str(out), "--json", "--quiet"),
            *("--no-offline", "--no-recording"),  # what is compared is the frames log
        ],
        capture_output=True,
        text=True,
        timeout=scaled(120.0),
        cwd=REPO,
    )
    assert done.stdout.strip(), done.stderr
    report = json.loads(done.stdout)
    assert report["outcome"] == "ok", report.get("error")
    assert report["cycles"] == 200
    with can.LogReader(str(out / FRAMES_LOG)) as log:
        return list(log)


def _per_id_before_sync(frames: list[can.Message], syncs: int) -> dict[int, list[tuple]]:
    """The frames before SYNC number ``syncs`` (0-based) per CAN-ID, in order, as (extended,
    remote, error, fd, dlc, data)."""
    per_id: dict[int, list[tuple]] = {}
    seen = 0
    for m in frames:
        if m.arbitration_id == SYNC:
            if seen == syncs:
                break
            seen += 1
        fields = (m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.is_fd, m.dlc)
        per_id.setdefault(m.arbitration_id, []).append((*fields, bytes(m.data)))
    return per_id


def _syncs(frames: list[can.Message]) -> int:
    return sum(m.arbitration_id == SYNC for m in frames)


@pytest.mark.socketcan
@pytest.mark.parametrize("scenario", ["motor_step.toml", "gymnast_case1.toml"])
def test_lockstep_frames_per_can_id_are_the_same_over_loopback_and_vcan(
    tmp_path: Path, scenario: str
) -> None:
    vcan = socketcan_spec("vcan0")
    loopback_log = _lockstep_frames(BusSpec("loopback", "parity"), scenario, tmp_path / "lo")
    vcan_log = _lockstep_frames(vcan, scenario, tmp_path / "vcan0")
    # every cycle of the run and a SYNC after it (each log holds all of its own run)
    assert min(_syncs(loopback_log), _syncs(vcan_log)) > COMPARED
    loopback = _per_id_before_sync(loopback_log, COMPARED)
    socketcan = _per_id_before_sync(vcan_log, COMPARED)
    assert sorted(socketcan) == sorted(loopback)
    for can_id in sorted(loopback):
        assert socketcan[can_id] == loopback[can_id], f"CAN-ID 0x{can_id:03X} differs"
    assert len(loopback) >= 5  # SYNC, NMT, SDO, PDOs and heartbeats at least
