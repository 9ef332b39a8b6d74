"""Lockstep: the master's RPDOs and the next cycle's SYNC go in one burst (one datagram on the
loopback transport, so one receive stamp in the frames log), RPDOs first; the cycle is recorded
while the emulator serves that SYNC. No SYNC is sent ahead of a cycle the run does not have."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can

REPO = Path(__file__).resolve().parents[3]
MOTOR = REPO / "scenarios" / "motor_step.toml"


def test_the_next_sync_goes_with_the_rpdos_in_lockstep(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "hil", "run", str(MOTOR), "--out", str(out), "--mode"]
    cmd += ["lockstep", "--duration", "0.2", "--no-offline", "--no-recording", "--plots", "none"]
    done = subprocess.run([*cmd, "--quiet"], cwd=REPO, capture_output=True, check=False)
    assert done.returncode == 0, done.stderr.decode()
    control = json.loads((out / "control.json").read_text())
    cycles = control["cycles"]
    assert cycles == control["cycles_planned"] == 200
    frames = list(can.LogReader(str(out / "frames.blf")))
    syncs = [i for i, m in enumerate(frames) if m.arbitration_id == 0x080]
    with_rpdos = [
        i
        for i in syncs
        if i > 0
        and frames[i - 1].arbitration_id >> 7 == 4  # an RPDO right before it
        and frames[i - 1].timestamp == frames[i].timestamp  # in the same datagram
    ]
    # every cycle's SYNC but the first (the loop's first is sent on its own)
    assert len(with_rpdos) == cycles - 1
    # after the last cycle's RPDOs no SYNC came with them: the safe stop's SYNCs are its own
    last = with_rpdos[-1]
    after = [i for i in syncs if i > last]
    assert after, "the safe stop sends SYNCs of its own"
    assert all(frames[i].timestamp != frames[i - 1].timestamp for i in after[:1])
