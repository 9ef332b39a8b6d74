"""The controller process (``hil control``) against ``hil emulate`` in realtime, on loopback.

A TPDO that reaches the master after its cycle's deadline must never pass for the next cycle's:
here a third bus object sends a drive TPDO reporting FAULT after each cycle's deadline and before
the next SYNC. The master that took it for the next cycle's feedback would stop the run with
"reports FAULT"; it must instead tell it by its receive stamp (before the SYNC) and skip it. To
the master's watch such a frame is a second TPDO of node 1 in one SYNC cycle (a duplicate node
id): with ``on_fault = "continue"`` the run goes on, and the only incident is that one.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

from drives import cob_ids
from hil.transport.bus import BusSpec, open_bus

from .conftest import MOTOR_STEP, EmulatorProcess, spec_of

RATE_HZ = 50.0  # a 20 ms period: the TPDO deadline is at 12 ms (0.6 of the period)
DRIVE_TPDO1 = cob_ids.tpdo(1)  # motor step: one drive, node 1; TPDO1 = statusword, position, torque
FAULT_TPDO = struct.pack("<HiH", 0x0008, 0, 0)  # statusword FAULT


def _inject_after_each_deadline(spec: BusSpec, stop: threading.Event, sent: list[int]) -> None:
    """After each SYNC's TPDO deadline, a TPDO reporting FAULT, surely before the next SYNC."""
    period = 1.0 / RATE_HZ
    with open_bus(spec) as bus:
        while not stop.is_set():
            msg = bus.recv(0.1)
            if msg is None or msg.arbitration_id != cob_ids.SYNC:
                continue
            # on the SYNC's own receive stamp (wall clock): at 0.75 of the period, and never
            # past 0.85 (a frame sent after the next SYNC would rightly count as its TPDO)
            wait = msg.timestamp + 0.75 * period - time.time()
            if wait <= 0:
                continue  # this SYNC was read late: wait for the next one
            time.sleep(wait)
            if time.time() < msg.timestamp + 0.85 * period:
                bus.send(
                    can.Message(arbitration_id=DRIVE_TPDO1, is_extended_id=False, data=FAULT_TPDO)
                )
                sent.append(1)


def test_realtime_master_skips_a_tpdo_sent_before_its_sync(tmp_path: Path) -> None:
    spec = spec_of("loopback")
    scenario = tmp_path / "motor_step.toml"
    text = MOTOR_STEP.read_text()
    assert 'on_fault = "stop"' in text
    scenario.write_text(text.replace('on_fault = "stop"', 'on_fault = "continue"', 1))
    emu = EmulatorProcess(MOTOR_STEP, spec, tmp_path, "realtime", "--rate", str(RATE_HZ))
    stop, sent = threading.Event(), list[int]()
    injector = threading.Thread(target=_inject_after_each_deadline, args=(spec, stop, sent))
    injector.start()
    try:
        control = subprocess.run(
            [
                *(sys.executable, "-m", "hil", "control", str(scenario)),
                *("--bus", str(spec), "--mode", "realtime", "--rate", str(RATE_HZ)),
                *("--duration", "2.0", "--out", str(tmp_path / "control.npz")),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )
    finally:
        stop.set()
        injector.join(10)
        emu.kill()
    assert control.returncode == 0, control.stderr[-3000:]
    events = json.loads((tmp_path / "incidents.json").read_text())
    # never taken for the next cycle's statusword (FAULT); seen as what it is, a duplicate id
    assert {i["cause"] for i in events["incidents"]} == {"duplicate_id"}, events["incidents"]
    assert not any("FAULT" in s.get("cia402", "") for s in events["node_states"])
    assert len(sent) >= 30, f"only {len(sent)} stale TPDOs injected in 100 cycles"
