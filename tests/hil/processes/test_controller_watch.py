"""The master watches every node during the run: ``hil run`` (recorder, emulator, controller as OS
processes on a loopback bus) with a third bus object that sends what a misbehaving bus would.

In lockstep the third object counts SYNCs and acts after a given one, so the incident's cycle is
known (the duplicate-id test runs in realtime at 50 Hz instead: its answers must fall in the
cycles they answer whatever the host's load, and 0.5 ms lockstep cycles leave it no slack).
Each test asserts the master's reaction (the cycle of detection, the safe stop in the frames log:
quick stop, then no non-zero torque, the drive in SWITCH ON DISABLED), the run's outcome and exit
status, the report's ``incidents``/``emcy``/``node_states``/``malformed_frames`` and the
``drives_operational`` verdict, and that no process of the run is left.
"""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest

from drives import cob_ids
from drives.cia402 import Cia402State, state_from_statusword
from hil.results.rundir import INCIDENTS, PROGRESS, ready_file
from hil.transport.bus import BusSpec, open_bus

from .conftest import MOTOR_STEP

#: the SYNC after which the third object acts (lockstep: a known cycle)
AT_SYNC = 40
#: drive node 1 of the motor step: its TPDO1 (statusword, position, torque) and RPDO1
TPDO1, RPDO1 = cob_ids.tpdo(1), cob_ids.rpdo(1)
QUICK_STOP_CW = 0x0002
#: how long after a SYNC the second node 1 of the duplicate-id test answers (realtime, 50 Hz)
ANSWER_S = 0.003

Injector = Callable[[can.BusABC, int], None]


def _scenario(tmp_path: Path, **control: str) -> Path:
    """The motor step with ``[control]`` keys added (TOML values as text)."""
    text = MOTOR_STEP.read_text()
    for k, v in control.items():  # a key the file has is replaced, another one added
        text, found = re.subn(rf"(?m)^{k} = [^#\n]*", f"{k} = {v} ", text, count=1)
        if not found:
            text = text.replace("[control]\n", f"[control]\n{k} = {v}\n", 1)
    path = tmp_path / "motor_step.toml"
    path.write_text(text)
    return path


def _inject(
    out: Path,
    act: Injector,
    stop: threading.Event,
    errors: list[BaseException],
) -> None:
    """Join the run's bus once the emulator is on it; call ``act(bus, k)`` after each SYNC k."""
    try:
        ready = out / ready_file("emulator")
        while not ready.exists():
            if stop.wait(0.01):
                return
        time.sleep(0.05)  # written atomically, but give the directory a moment
        spec = BusSpec.parse(json.loads(ready.read_text())["bus"])
        with open_bus(spec) as bus:
            k = 0
            while not stop.is_set():
                msg = bus.recv(0.05)
                if msg is None:
                    continue
                if msg.arbitration_id == cob_ids.SYNC:
                    act(bus, k)
                    k += 1
    except BaseException as err:  # reported by the test
        errors.append(err)


def _run_pids(out: Path) -> list[int]:
    """Processes whose command line names the run directory."""
    found = []
    for cmd in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            argv = cmd.read_bytes()
        except OSError:
            continue
        if str(out).encode() in argv and int(cmd.parent.name) != os.getpid():
            found.append(int(cmd.parent.name))
    return found


def _hil_run(
    tmp_path: Path,
    scenario: Path,
    act: Injector | None,
    *args: str,
    during: Callable[[Path], None] | None = None,
) -> tuple[int, dict[str, Any], Path]:
    out = tmp_path / "run"
    stop, errors = threading.Event(), list[BaseException]()
    injector = (
        threading.Thread(target=_inject, args=(out, act, stop, errors)) if act is not None else None
    )
    if injector is not None:
        injector.start()
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "hil", "run", str(scenario), "--variant", "fuzzy_pid"),
            *("--bus", "loopback:watch", "--out", str(out), "--no-recording", "--no-offline"),
            *("--json", "--quiet", *args),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        if during is not None:
            during(out)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        stop.set()
        if injector is not None:
            injector.join(10)
    assert not errors, errors
    assert stdout.strip(), stderr[-3000:]
    deadline = time.monotonic() + 5.0
    while _run_pids(out) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _run_pids(out) == [], "processes of the run left behind"
    return proc.returncode, json.loads(stdout), out


def _frames(out: Path) -> list[can.Message]:
    with can.LogReader(str(out / "frames.blf")) as reader:
        return list(reader)


def _assert_safe_stop(out: Path, report: dict[str, Any], fake: bytes | None = None) -> int:
    """Quick stop in the RPDOs, never a non-zero torque after it, the drive's last state
    SWITCH ON DISABLED; returns the SYNC cycles from the quick stop to SWITCH ON DISABLED.
    ``fake``: the data of a third bus object's TPDO1s, left out of the drive's states."""
    frames = _frames(out)
    rpdos = [
        (i, struct.unpack_from("<Hh", m.data))
        for i, m in enumerate(frames)
        if m.arbitration_id == RPDO1
    ]
    first_qs = next(i for i, (cw, _) in rpdos if cw == QUICK_STOP_CW)
    after = [(cw, tq) for i, (cw, tq) in rpdos if i >= first_qs]
    assert all(tq == 0 for _, tq in after), after[:10]
    states = [
        (i, state_from_statusword(struct.unpack_from("<H", m.data)[0]))
        for i, m in enumerate(frames)
        if m.arbitration_id == TPDO1 and len(m.data) == 8 and i > first_qs and bytes(m.data) != fake
    ]
    disabled = next(i for i, st in states if st == Cia402State.SWITCH_ON_DISABLED)
    assert states[-1][1] == Cia402State.SWITCH_ON_DISABLED, states[-3:]
    syncs = sum(1 for m in frames[first_qs:disabled] if m.arbitration_id == cob_ids.SYNC)
    # the quick stop went out in the cycle of detection: the records end in that cycle
    (inc, *_) = report["incidents"]
    assert report["cycles"] == inc["cycle"] + 1
    return syncs


def _assert_failed(code: int, report: dict[str, Any], cause: str) -> dict[str, Any]:
    assert code == 1, report.get("error")
    assert report["outcome"] == "failed"
    (verdict,) = [v for v in report["verdicts"] if v["target"] == "drives_operational"]
    assert not verdict["pass"]
    inc = report["incidents"][0]
    assert inc["cause"] == cause, report["incidents"]
    assert f"node {inc['node']}" in report["error"]
    assert f"cycle {inc['cycle']}" in report["error"]
    assert set(inc) == {"cycle", "t_s", "node", "cause", "code", "text", "error_register"}
    return inc


def _after(k0: int, *frames: can.Message) -> Injector:
    def act(bus: can.BusABC, k: int) -> None:
        if k == k0:
            for m in frames:
                bus.send(m)

    return act


def _msg(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def test_nmt_stop_by_a_third_object_stops_the_run(tmp_path: Path) -> None:
    act = _after(AT_SYNC, _msg(0x000, bytes((0x02, 1))))  # NMT stop, node 1
    code, report, out = _hil_run(tmp_path, MOTOR_STEP, act, "--duration", "2")
    inc = _assert_failed(code, report, "nmt")
    # the node reports its new state at once (heartbeat STOPPED)
    assert inc["code"] == 0x04
    assert "STOPPED" in report["error"]
    assert AT_SYNC <= inc["cycle"] <= AT_SYNC + 2
    assert inc["t_s"] == pytest.approx(inc["cycle"] * 1e-3)
    assert {"t_s": inc["t_s"], "node": 1, "nmt": "STOPPED"} in report["node_states"]
    assert report["cycles"] == inc["cycle"] + 1
    # the node sends no TPDO any more: the master's quick stop, then NMT stop to all
    frames = _frames(out)
    rpdo = [struct.unpack_from("<Hh", m.data) for m in frames if m.arbitration_id == RPDO1]
    qs = next(i for i, (cw, _) in enumerate(rpdo) if cw == QUICK_STOP_CW)
    assert all(tq == 0 for _, tq in rpdo[qs:])
    assert (out / INCIDENTS).exists()


def test_emcy_from_a_third_object_stops_the_run(tmp_path: Path) -> None:
    act = _after(AT_SYNC, _msg(cob_ids.emcy(1), bytes((0x10, 0x23, 0x03, 0, 0, 0, 0, 0))))
    code, report, out = _hil_run(tmp_path, MOTOR_STEP, act, "--duration", "2")
    inc = _assert_failed(code, report, "emcy")
    assert inc["code"] == 0x2310
    assert inc["error_register"] == 0x03
    assert "continuous over-current" in inc["text"]
    assert "0x2310 (continuous over-current)" in report["error"]
    assert AT_SYNC <= inc["cycle"] <= AT_SYNC + 2
    syncs = _assert_safe_stop(out, report)
    assert syncs <= 1000  # quick stop (at rest) then disable, within the safe stop's 2 s
    report_md = (out / "report.md").read_text()
    assert "| emcy |" in report_md


def test_boot_up_of_a_node_stops_the_run(tmp_path: Path) -> None:
    act = _after(AT_SYNC, _msg(cob_ids.heartbeat(1), b"\x00"))
    code, report, out = _hil_run(tmp_path, MOTOR_STEP, act, "--duration", "2")
    inc = _assert_failed(code, report, "bootup")
    assert AT_SYNC <= inc["cycle"] <= AT_SYNC + 2
    assert any(s.get("nmt") == "INITIALISING" for s in report["node_states"])
    _assert_safe_stop(out, report)


def test_duplicate_node_id_stops_the_run(tmp_path: Path) -> None:
    """A second node 1 answers every SYNC from AT_SYNC on with its own TPDO1, ``ANSWER_S`` after
    it: after the real node's, which ended the master's wait for the cycle, and well before the
    next SYNC (20 ms at 50 Hz, realtime). Its receive stamp says it was sent in the cycle whose
    TPDO1 the master has: a second TPDO1 of that cycle, found as the master reads on, in the
    next one. In lockstep the cycles follow each other as fast as the processes go (0.5 ms): a
    third bus object's frame then falls in one cycle or the next by how soon this thread runs on
    a loaded host, and the run of duplicate cycles breaks (CI: detected at cycle 50, not by 45)."""
    fake = _msg(TPDO1, struct.pack("<HiH", 0x0627, 12345, 0))

    def act(bus: can.BusABC, k: int) -> None:
        if k >= AT_SYNC:
            time.sleep(ANSWER_S)
            bus.send(fake)

    code, report, out = _hil_run(
        tmp_path,
        MOTOR_STEP,
        act,
        *("--mode", "realtime", "--rate", "50", "--duration", "1"),
    )
    inc = _assert_failed(code, report, "duplicate_id")
    assert inc["node"] == 1
    assert "(4 cycles in a row)" in inc["text"]
    # two TPDOs of node 1 in max_missing_cycles + 1 = 4 cycles in a row (a late TPDO of a
    # node catching up makes two in one cycle, never in four), from AT_SYNC + 1
    assert AT_SYNC + 4 <= inc["cycle"] <= AT_SYNC + 4 + 1
    _assert_safe_stop(out, report, bytes(fake.data))


def _second_device(out: Path, stop: threading.Event, errors: list[BaseException]) -> None:
    """A second device with node id 1 (another serial number): it answers the master's SDO
    upload of 0x1018 sub 4, as the emulated node 1 does, on the same COB-ID."""
    try:
        ready = out / ready_file("emulator")
        while not ready.exists():
            if stop.wait(0.005):
                return
        spec = BusSpec.parse(json.loads(ready.read_text())["bus"])
        with open_bus(spec) as bus:
            while not stop.is_set():
                msg = bus.recv(0.05)
                if (
                    msg is not None
                    and msg.arbitration_id == cob_ids.sdo_request(1)
                    and bytes(msg.data[:4]) == b"\x40\x18\x10\x04"
                ):
                    answer = b"\x43\x18\x10\x04" + (0xD0B1E).to_bytes(4, "little")
                    bus.send(_msg(cob_ids.sdo_response(1), answer))
    except BaseException as err:  # reported by the test
        errors.append(err)


def test_duplicate_node_id_at_start_up_fails_the_run(tmp_path: Path) -> None:
    """Two devices answer node id 1 at start-up: the serial number (0x1018 sub 4) comes twice,
    differently (on physical CAN two identical frames merge; these do not). The master refuses
    to enable anything: the run fails with a duplicate_id incident at cycle -1 (start-up)."""
    out = tmp_path / "run"
    stop, errors = threading.Event(), list[BaseException]()
    device = threading.Thread(target=_second_device, args=(out, stop, errors))
    device.start()
    try:
        code, report, out = _hil_run(tmp_path, MOTOR_STEP, None, "--duration", "0.5")
    finally:
        stop.set()
        device.join(10)
    assert not errors, errors
    assert code == 1, report.get("error")
    assert report["outcome"] == "failed"
    assert "duplicate node id" in report["error"]
    assert "0x000D0B1E" in report["error"]
    (inc,) = report["incidents"]
    assert (inc["cause"], inc["node"], inc["cycle"]) == ("duplicate_id", 1, -1)
    (verdict,) = [v for v in report["verdicts"] if v["target"] == "drives_operational"]
    assert not verdict["pass"]
    # nothing was enabled: no RPDO with a non-zero torque, no drive in OPERATION ENABLED
    for m in _frames(out):
        if m.arbitration_id == RPDO1 and len(m.data) >= 4:
            assert struct.unpack_from("<Hh", m.data)[1] == 0


def test_malformed_tpdos_are_counted_and_ignored(tmp_path: Path) -> None:
    def act(bus: can.BusABC, k: int) -> None:
        if AT_SYNC <= k < AT_SYNC + 10:
            bus.send(_msg(TPDO1, b"\x27\x06"))  # 2 bytes on an 8-byte TPDO

    code, report, _ = _hil_run(tmp_path, MOTOR_STEP, act, "--duration", "0.5")
    assert code == 0, report.get("error")
    assert report["outcome"] == "ok"
    assert report["incidents"] == []
    assert report["malformed_frames"]["count"] == 10
    assert report["malformed_frames"]["first"][0]["data"] == "2706"
    (verdict,) = [v for v in report["verdicts"] if v["target"] == "drives_operational"]
    assert verdict["pass"]


def test_on_fault_continue_records_and_fails(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, on_fault='"continue"')
    act = _after(AT_SYNC, _msg(cob_ids.emcy(1), bytes((0x10, 0x42, 0x09, 0, 0, 0, 0, 0))))
    code, report, _ = _hil_run(tmp_path, scenario, act, "--duration", "0.5")
    assert report["cycles"] == 500  # the run went on
    assert code == 1
    assert report["outcome"] == "failed"
    assert [i["code"] for i in report["incidents"]] == [0x4210]
    (verdict,) = [v for v in report["verdicts"] if v["target"] == "drives_operational"]
    assert not verdict["pass"]
    assert verdict["value"] == 1


def test_sigstop_of_the_controller_in_realtime(tmp_path: Path) -> None:
    """0.5 s of a stalled master: the drives lose SYNC and the master's heartbeat; once it runs
    again the master sees what they reported and stops the run. At 250 Hz, where the drives'
    SYNC watchdog (24 ms) is a margin the shared host keeps until the stall (at 1 kHz its 6 ms
    is not always: an incident of the host's own before the stall)."""

    def stall(out: Path) -> None:
        deadline = time.monotonic() + 60
        progress = out / PROGRESS
        while True:
            assert time.monotonic() < deadline, "the run never cycled"
            if progress.exists() and int(progress.read_text().split()[0] or 0) >= 125:
                break
            time.sleep(0.02)
        pid = next(
            p
            for p in _run_pids(out)
            if b"control" in Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").split()
        )
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.5)
        os.kill(pid, signal.SIGCONT)

    code, report, _out = _hil_run(
        tmp_path,
        MOTOR_STEP,
        None,
        *("--mode", "realtime", "--rate", "250", "--duration", "4"),
        during=stall,
    )
    assert code == 1, report.get("error")
    assert report["outcome"] == "failed"
    causes = {i["cause"] for i in report["incidents"]}
    assert causes & {"emcy", "nmt", "statusword", "missing_tpdo"}, report["incidents"]
    assert report["cycles"] < 1000
    first = report["incidents"][0]
    assert 0.4 <= first["t_s"] <= 3.5
    # the run stops in the cycle the first incident was seen (what the drives sent meanwhile)
    assert report["cycles"] == first["cycle"] + 1, report["incidents"]


def test_on_fault_continue_runs_on_without_the_stopped_node(tmp_path: Path) -> None:
    """A node stopped by a third object: its TPDOs go missing; past the tolerance the run goes
    on to its end without waiting for it (lockstep would otherwise wait a watchdog per cycle)."""
    scenario = _scenario(tmp_path, on_fault='"continue"', max_missing_cycles="2")
    act = _after(AT_SYNC, _msg(0x000, bytes((0x02, 1))))
    t0 = time.monotonic()
    code, report, _ = _hil_run(tmp_path, scenario, act, "--duration", "0.5")
    assert time.monotonic() - t0 < 60
    assert report["cycles"] == 500
    assert code == 1
    causes = [i["cause"] for i in report["incidents"]]
    assert causes[0] == "nmt"
    assert "missing_tpdo" in causes
    (missing,) = [i for i in report["incidents"] if i["cause"] == "missing_tpdo"]
    assert "3 consecutive cycles" in missing["text"]  # more than max_missing_cycles = 2
    # its heartbeats (STOPPED) are still read: no heartbeat loss on top
    assert causes == ["nmt", "missing_tpdo"], report["incidents"]
    assert report["missing_frames"] >= 500 - AT_SYNC - 3
