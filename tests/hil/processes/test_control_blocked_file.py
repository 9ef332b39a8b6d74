"""The controller's loop never waits on the file system (:mod:`hil.results.background_writes`):
``hil control --progress P`` in realtime against ``hil emulate``, with a FIFO where the progress
file's temporary file goes. Opening a FIFO for writing blocks in the kernel until a reader opens
it, as a write to a stalled disk blocks: the loop must keep its SYNCs on time all the while (a
third bus object stamps them), and once a reader opens the FIFO every write lands and the
controller ends as usual."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from drives import cob_ids
from hil.testing import scaled
from hil.transport.bus import BusSpec, open_bus

from .conftest import MOTOR_STEP, EmulatorProcess, spec_of

RATE_HZ = 250.0
DURATION_S = 0.4  # 100 cycles


def _stamp_syncs(spec: BusSpec, stop: threading.Event, stamps: list[float]) -> None:
    with open_bus(spec) as bus:
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is not None and msg.arbitration_id == cob_ids.SYNC:
                stamps.append(msg.timestamp)


def test_a_blocked_progress_write_holds_up_no_cycle(tmp_path: Path) -> None:
    spec = spec_of("loopback")
    emu = EmulatorProcess(MOTOR_STEP, spec, tmp_path, "realtime", "--rate", str(RATE_HZ))
    progress = tmp_path / "progress"
    os.mkfifo(progress.with_suffix(".tmp"))  # where the progress file is written first
    stop, stamps = threading.Event(), list[float]()
    watcher = threading.Thread(target=_stamp_syncs, args=(spec, stop, stamps))
    watcher.start()
    cycles = round(RATE_HZ * DURATION_S)
    ctl = subprocess.Popen(
        [
            *(sys.executable, "-m", "hil", "control", str(MOTOR_STEP), "--bus", str(spec)),
            *("--mode", "realtime", "--rate", str(RATE_HZ), "--duration", str(DURATION_S)),
            *("--progress", str(progress), "--out", str(tmp_path / "control.npz")),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        # the loop's cycles, and the safe stop's after them, while the FIFO has no reader
        deadline = time.monotonic() + scaled(20.0)
        while len(stamps) < cycles + 5 and ctl.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        during = list(stamps)
        still_running = ctl.poll() is None  # it waits for its writes before it ends
        got = progress.with_suffix(".tmp").read_text()  # the reader: the writes go on
        _, stderr = ctl.communicate(timeout=scaled(30.0))
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.communicate()
        stop.set()
        watcher.join(10)
        emu.kill()
    assert len(during) >= cycles + 5, f"{len(during)} SYNCs while the progress write was blocked"
    assert still_running
    gaps = [b - a for a, b in itertools.pairwise(during)]
    # a shared host's noise, never a stall: the drives' SYNC watchdog (6 periods) kept
    assert max(gaps) < 6 / RATE_HZ, max(gaps)
    assert ctl.returncode == 0, stderr[-3000:]
    assert got.split()[1] == str(cycles)  # the first progress write, through the FIFO
    assert progress.read_text().split() == [str(cycles), str(cycles)]
