"""Lockstep paced by the recorder (hil.processes.pacing): the flag between two processes, the real
recorder setting and clearing it, the lockstep emulator waiting for it with the same frames."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from drives.trace import parse_frame
from hil.core.config import load_scenario
from hil.processes.emulator import Emulator
from hil.processes.pacing import HIGH_WATER, LOW_WATER, MAX_WAIT_S, PaceFlag, behind
from hil.results.rundir import sidecar_path
from hil.testing import released_lockstep_emulator

from .test_frames_recorder import (
    fresh_spec,
    kill_if_running,
    send_bursts,
    start_recorder,
    stop_recorder,
)

REPO = Path(__file__).resolve().parents[3]


def test_behind_from_high_water_to_low_water() -> None:
    cap = 1000
    assert not behind(int(HIGH_WATER * cap) - 1, cap, False)
    assert behind(int(HIGH_WATER * cap), cap, False)
    assert behind(int(LOW_WATER * cap), cap, True)  # stays behind down to the low water
    assert not behind(int(LOW_WATER * cap) - 1, cap, True)
    assert not behind(5, 0, True)  # a socket the kernel does not account


def test_the_flag_crosses_processes(tmp_path: Path) -> None:
    """What the recorder's side sets, a reader in another process sees (mapped memory)."""
    path = tmp_path / "pace"
    flag = PaceFlag(path, create=True)
    reader = (
        "import sys; from pathlib import Path; from hil.processes.pacing import PaceFlag; "
        "f = PaceFlag(Path(sys.argv[1]), create=False); print(int(f.behind), flush=True); "
        "sys.stdin.readline(); print(int(f.behind), flush=True)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", reader, str(path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    assert proc.stdout is not None
    assert proc.stdin is not None
    try:
        assert proc.stdout.readline().strip() == "0"
        flag.set(True)
        proc.stdin.write("\n")
        proc.stdin.flush()
        assert proc.stdout.readline().strip() == "1"
    finally:
        proc.kill()
        proc.communicate()
        flag.close()


def test_the_recorder_says_it_is_behind_and_then_caught_up(tmp_path: Path) -> None:
    """The real recorder, held with SIGSTOP while frames fill some half of its socket's receive
    buffer (a loaded machine), says it is behind once it runs again, then caught up once it has
    read them, and logs every frame."""
    spec = fresh_spec()
    log, ready, pace = tmp_path / "frames.blf", tmp_path / "ready.json", tmp_path / ".pace"
    # 8 MiB of receive buffer once the kernel doubled it
    proc = start_recorder(spec, log, ready, "--pace-file", str(pace), "--receive-buffer", "4194304")
    n_bursts, per_burst = 3_000, 8  # some 4 MB of the kernel's accounting
    seen: list[bool] = []
    try:
        flag = PaceFlag(pace, create=False)  # created before the recorder was ready
        assert not flag.behind
        proc.send_signal(signal.SIGSTOP)
        send_bursts(spec, n_bursts, per_burst)
        proc.send_signal(signal.SIGCONT)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not (True in seen and seen[-1] is False):
            now = flag.behind
            if not seen or seen[-1] != now:
                seen.append(now)
            time.sleep(0.0005)
        _, err = stop_recorder(proc)
    finally:
        kill_if_running(proc)
    assert True in seen, seen  # behind once it ran again with its socket that full
    assert seen[-1] is False, seen  # and caught up
    assert proc.returncode == 0, err
    summary = json.loads(sidecar_path(log).read_text())
    assert summary["frames"] == n_bursts * per_burst, summary
    assert summary["lost"] == 0, summary


def _lockstep_emulator() -> tuple[Emulator, can.BusABC]:
    """A lockstep emulator of the motor step, released by its next SYNC, and the master's bus."""
    return released_lockstep_emulator(
        load_scenario(REPO / "scenarios" / "motor_step.toml").variants[0]
    )


def _cycles(emu: Emulator, master: can.BusABC, n: int) -> list[tuple[int, bytes]]:
    frames = []
    for k in range(n):
        tq = (k * 37) % 201 - 100
        rpdo = bytes([0x0F, 0]) + (tq & 0xFFFF).to_bytes(2, "little")
        emu.serve(can.Message(arbitration_id=0x200 + emu.ids.drives[0], data=rpdo))
        emu.serve(parse_frame("080#"))
        while (m := master.recv(0.0)) is not None:
            frames.append((m.arbitration_id, bytes(m.data)))
    return frames


def test_the_lockstep_emulator_waits_for_a_recorder_behind_with_the_same_frames(
    tmp_path: Path,
) -> None:
    """While the flag says the recorder is behind, each SYNC waits (at most MAX_WAIT_S) before
    simulated time moves; the frames are those of an emulator that never waited."""
    plain, plain_master = _lockstep_emulator()
    paced, paced_master = _lockstep_emulator()
    recorder_side = PaceFlag(tmp_path / "pace", create=True)
    paced.pace = PaceFlag(tmp_path / "pace", create=False)
    try:
        want = _cycles(plain, plain_master, 40)
        recorder_side.set(True)
        t0 = time.monotonic()
        got = _cycles(paced, paced_master, 20)
        took = time.monotonic() - t0
        recorder_side.set(False)
        got += _cycles(paced, paced_master, 20)
        assert got == want
        assert paced.paced_syncs == 20
        assert 20 * MAX_WAIT_S * 0.9 <= paced.paced_s <= took
        assert plain.paced_syncs == 0
    finally:
        for bus in (plain.bus, plain_master, paced.bus, paced_master):
            bus.shutdown()
        recorder_side.close()
