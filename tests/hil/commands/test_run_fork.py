"""``hil run``'s children: forked from it in lockstep (the imports it has made are not made again),
spawned as new interpreters in realtime and with ``HIL_SPAWN=1``. The frames are the same either
way; a forked child shows its own command line, is the run's child and dies with it."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can

REPO = Path(__file__).resolve().parents[3]
MOTOR = REPO / "scenarios" / "motor_step.toml"
ROLES = {"recorder": "record", "emulator": "emulate", "controller": "control"}


def _hil_run(out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "hil",
        "run",
        str(MOTOR),
        *("--out", str(out), "--no-offline", "--no-recording", "--plots", "none", "--quiet"),
        *extra,
    ]


def _frames(log: Path) -> dict[int, tuple[int, str]]:
    """Per CAN id: the number of frames of a frames log and the SHA-256 of their data, in order
    (the order between ids is the scheduler's: two senders in one cycle)."""
    hashes: dict[int, Any] = {}
    counts: dict[int, int] = {}
    for msg in can.LogReader(str(log)):
        hashes.setdefault(msg.arbitration_id, hashlib.sha256()).update(
            bytes([msg.dlc]) + bytes(msg.data)
        )
        counts[msg.arbitration_id] = counts.get(msg.arbitration_id, 0) + 1
    return {k: (counts[k], hashes[k].hexdigest()) for k in sorted(hashes)}


def _started_as(out: Path) -> dict[str, str]:
    return dict(json.loads((out / "run.json").read_text())["started_as"])


def test_forked_and_spawned_children_put_the_same_frames_on_the_bus(tmp_path: Path) -> None:
    lockstep = ("--mode", "lockstep", "--duration", "0.3", "--poll-us", "0")
    fork, spawn = tmp_path / "fork", tmp_path / "spawn"
    done = subprocess.run(_hil_run(fork, *lockstep), cwd=REPO, capture_output=True, check=False)
    assert done.returncode == 0, done.stderr.decode()
    env = {**os.environ, "HIL_SPAWN": "1"}
    done = subprocess.run(
        _hil_run(spawn, *lockstep), cwd=REPO, capture_output=True, check=False, env=env
    )
    assert done.returncode == 0, done.stderr.decode()
    assert _started_as(fork) == dict.fromkeys(ROLES, "fork")
    assert _started_as(spawn) == dict.fromkeys(ROLES, "spawn")
    frames = _frames(fork / "frames.blf")
    assert sum(n for n, _ in frames.values()) > 1000
    assert _frames(spawn / "frames.blf") == frames
    for role in ROLES:  # each forked child's output went to its own log, none of the parent's
        log = (fork / f"{role}.log").read_text()
        assert log.strip()
        assert "hil run:" not in log


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_forked_child_shows_its_command_and_dies_with_the_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        _hil_run(out, "--mode", "lockstep", "--duration", "60", "--poll-us", "0"),
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while not (out / ".progress").exists() or not (out / "controller.process.json").exists():
            assert proc.poll() is None, f"hil run exited with {proc.returncode}"
            assert time.monotonic() < deadline, "the run never started cycling"
            time.sleep(0.02)
        pids = {}
        for role, command in ROLES.items():
            pid = json.loads((out / f"{role}.process.json").read_text())["pid"]
            status = Path(f"/proc/{pid}/status").read_text()
            assert f"PPid:\t{proc.pid}\n" in status  # the run's own child
            line = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            assert f" -m hil {command} " in line, line  # its command, not hil run's
            assert str(out) in line
            pids[role] = pid
        proc.send_signal(signal.SIGKILL)  # no handler, no shutdown: the kernel's word only
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in pids.values()):
            assert time.monotonic() < deadline, f"children outlived the run: {pids}"
            time.sleep(0.02)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_realtime_children_are_spawned(tmp_path: Path) -> None:
    """Realtime: a forked child's first writes to the pages it shares with ``hil run`` would be
    copy-on-write faults inside measured cycles."""
    out = tmp_path / "run"
    done = subprocess.run(
        _hil_run(out, "--mode", "realtime", "--duration", "0.2", "--force"),
        cwd=REPO,
        capture_output=True,
        check=False,
    )
    assert done.returncode in (0, 3), done.stderr.decode()
    assert _started_as(out) == dict.fromkeys(ROLES, "spawn")
