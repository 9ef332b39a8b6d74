"""The plant emulator process (``hil emulate``): its life cycle, the held plant and its release,
the excavator under an independent master, the drives' reactions to a lost master on both
clocks, and lockstep determinism of whole ``hil emulate`` + ``hil control`` runs.

Every test runs the emulator as its own OS process (``EmulatorProcess``), on each transport, and
ends it with SIGTERM, asserting exit status 0 and a clean shutdown.
"""

from __future__ import annotations

import json
import math
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
import pytest
from canopen.profiles.p402 import BaseNode402

from drives import cob_ids
from drives.cia402 import is_fault
from drives.nmt import sync_message
from drives.objects import eds_path
from hil.core.config import load_scenario
from hil.processes.emulator import SYNC_WATCHDOG_S, Emulator
from hil.testing import needs_cpus, run_hil, scaled
from hil.transport.bus import BusSpec
from hil.transport.bus_load import frames_by_cycle, wire_bits
from plant_emulator.build import build_mechanism, build_plant

from .conftest import (
    EXCAVATOR,
    GYMNAST,
    MOTOR_STEP,
    TRANSPORTS,
    Wire,
    connect_master,
    disconnect_master,
    spec_of,
    word,
)

MASTER = 100
GYMNAST_VARIANT = load_scenario(GYMNAST).variants[0]
EXCAVATOR_VARIANT = load_scenario(EXCAVATOR).variants[0]


def _hil(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return run_hil(*args, timeout=timeout)


# -- the process ---------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_stops_cleanly_on_a_signal(start_emulator, bus_spec: BusSpec, sig: signal.Signals) -> None:
    emu = start_emulator(GYMNAST, bus_spec)
    wire = Wire(bus_spec)
    try:
        assert wire.sdo_read(1, 0x1000) == 0x00020192
    finally:
        wire.close()
    err = emu.stop(sig)
    assert "drives [1, 2, 3], encoders [4]" in err
    truth = emu.truth()
    assert set(truth) >= {"t", "q", "qd", "current", "tau", "synced", "powered", "joint_names"}
    assert truth["q"].shape == (0, 4)  # never released: no rows
    assert list(truth["joint_names"]) == list(build_mechanism(GYMNAST_VARIANT.plant).joint_names)
    summary = json.loads(Path(str(emu.truth_path) + ".json").read_text())
    assert summary["cycles"] == 0
    assert summary["mode"] == "lockstep"
    assert summary["physics_load"] == 0.0  # held throughout: nothing integrated


def test_after_a_file_the_nodes_boot_only_once_it_exists(tmp_path: Path) -> None:
    """``hil emulate --after FILE`` (how ``hil run`` starts its processes at once): it builds
    the plant, then stays silent on the bus until FILE exists, then boots its nodes; stopped
    while it waits, it exits at once, cleanly, having sent nothing."""
    spec = spec_of("loopback")
    wire = Wire(spec)
    procs = []
    try:
        for name in ("go", "never"):
            ready, after = tmp_path / f"{name}.ready", tmp_path / f"{name}.after"
            cmd = [sys.executable, "-m", "hil", "emulate", str(MOTOR_STEP), "--bus", str(spec)]
            cmd += ["--ready-file", str(ready), "--after", str(after)]
            procs.append((subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True), ready, after))
        time.sleep(3.0)  # both have built their plants by now (about a second here)
        assert wire.collect() == []  # neither said a word
        assert not any(ready.exists() for _, ready, _ in procs)
        go, ready, after = procs[0]
        after.touch()
        deadline = time.monotonic() + scaled(10.0)
        while not ready.exists():
            assert go.poll() is None, go.stderr
            assert time.monotonic() < deadline
            time.sleep(0.01)
        frames = wire.collect()
        assert f"{cob_ids.heartbeat(1):03X}#00" in frames  # the boot-up message, after the file
        never = procs[1][0]
        never.send_signal(signal.SIGTERM)
        _, err = never.communicate(timeout=scaled(10.0))
        assert never.returncode == 0, err
        assert "stopped before" in err
        assert wire.collect() == []  # it never booted
    finally:
        wire.close()
        for proc, _, _ in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                proc.communicate(timeout=scaled(10.0))


def test_bad_arguments_exit_with_a_message_naming_them(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    run = _hil("emulate", str(missing), "--bus", "loopback:unused")
    assert run.returncode == 2
    assert f"{missing}: scenario file not found" in run.stderr
    run = _hil("emulate", str(GYMNAST), "--bus", "carrier-pigeon:1")
    assert run.returncode == 2
    assert "unknown interface 'carrier-pigeon'" in run.stderr
    run = _hil("emulate", str(GYMNAST), "--bus", "loopback:unused", "--sync-watchdog", "0")
    assert run.returncode == 2
    assert "--sync-watchdog (=0.0) must be a number of seconds > 0" in run.stderr
    run = _hil("emulate", str(GYMNAST), "--variant", "nope", "--bus", "loopback:unused")
    assert run.returncode == 2
    assert "--variant 'nope'" in run.stderr


def test_the_cli_default_watchdog_is_the_emulators() -> None:
    from hil.commands import emulate

    assert emulate.SYNC_WATCHDOG_S == SYNC_WATCHDOG_S


def test_emulator_checks_its_arguments() -> None:
    from hil.core.errors import ConfigError

    bus = can.Bus(interface="virtual", channel="emulator-args")
    try:
        with pytest.raises(ConfigError, match=r"mode .* must be 'realtime' or 'lockstep'"):
            Emulator(GYMNAST_VARIANT, bus, "sometimes")  # type: ignore[arg-type]
        with pytest.raises(ConfigError, match="sync_watchdog_s"):
            Emulator(GYMNAST_VARIANT, bus, sync_watchdog_s=-1.0)
    finally:
        bus.shutdown()


# -- the held plant --------------------------------------------------------------------------------


def test_plant_is_held_until_every_drive_is_enabled(start_emulator, bus_spec: BusSpec) -> None:
    """Drives 1 and 2 enabled: SYNCs sample the plant at rest, no truth; drive 3 enabled: the
    next SYNC is t = 0 at the initial state, and the plant moves from there."""
    emu = start_emulator(GYMNAST, bus_spec)
    wire = Wire(bus_spec)
    try:
        wire.enable_cst(1, 2)
        held = [wire.exchange("080#", count=2) for _ in range(20)]  # TPDOs of drives 1, 2
        assert all(frames == held[0] for frames in held)  # nothing moves
        assert all(word(f, 6) == 0 for f in held[0])  # no torque
        held_encoder = wire.sdo_read(4, 0x6004)
        wire.enable_cst(3)
        wire.send("000#0104")  # the encoder too: four TPDOs per SYNC from here
        cycles = [wire.exchange("080#", count=4) for _ in range(30)]
    finally:
        wire.close()
    emu.stop()
    truth = emu.truth()
    assert len(truth["t"]) == 30  # one row per SYNC from the release
    assert truth["synced"].all()
    np.testing.assert_array_equal(truth["t"], np.arange(30) * GYMNAST_VARIANT.control.period_s)
    plant = GYMNAST_VARIANT.plant
    np.testing.assert_array_equal(truth["q"][0], plant.initial_position)
    np.testing.assert_array_equal(truth["qd"][0], plant.initial_velocity)
    assert cycles[0][:2] == held[0]  # t = 0: still at the initial position
    (wrist,) = build_mechanism(plant).passive
    assert not np.allclose(truth["q"][-1, wrist], truth["q"][0, wrist])  # released: it moves
    encoder = [int.from_bytes(bytes.fromhex(c[3].split("#")[1]), "little") for c in cycles]
    cpr = plant.passive_encoder_cpr
    expected = [math.floor(q * cpr / (2 * math.pi)) % (cpr * 2048) for q in truth["q"][:, wrist]]
    assert encoder == expected  # the CiA 406 encoder samples the true wrist at each SYNC
    assert encoder[0] == held_encoder


def test_target_torque_latched_one_cycle_late_and_clamped(
    start_emulator, bus_spec: BusSpec
) -> None:
    """Ideal drives (the truth torque is the command): a target sent after SYNC k acts over the
    period after SYNC k+1, so it shows in truth row k+2; one beyond 0x6072 acts clamped, with
    statusword bit 11."""
    emu = start_emulator(GYMNAST, bus_spec)
    wire = Wire(bus_spec)
    try:
        wire.sdo_write(1, 0x6072, 0, 500, 2)  # max torque: 50 % of 0x6076 (100 N·m)
        wire.enable_cst(1, 2, 3)
        statuswords = []
        for k in range(12):
            if k == 4:
                wire.send("201#0F002C01")  # 300 per mille, sent after row 3's SYNC
            if k == 8:
                wire.send("201#0F00FF7F")  # 32767 per mille, sent after row 7's SYNC
            wire.send("080#")
            tpdo, _ = wire.wait_for("181#")
            statuswords.append(word(tpdo))
    finally:
        wire.close()
    emu.stop()
    tau = emu.truth()["tau"][:, 0]
    np.testing.assert_array_equal(tau[:12], [0.0] * 5 + [30.0] * 4 + [50.0] * 3)
    assert [bool(sw & 0x0800) for sw in statuswords] == [False] * 8 + [True] * 4


def test_a_sync_the_drives_reject_does_not_move_the_plant(
    start_emulator, bus_spec: BusSpec
) -> None:
    """A SYNC of the wrong length (a counter the nodes do not expect) is EMCY 0x8240 from every
    node and nothing else: no TPDO, and simulated time does not advance (truth rows stay one
    period apart, one per accepted SYNC)."""
    emu = start_emulator(GYMNAST, bus_spec)
    wire = Wire(bus_spec)
    accepted = 0
    try:
        wire.enable_cst(1, 2, 3)
        wire.send("201#0F002C01")  # 300 per mille: the plant moves while time runs
        for k in range(10):
            if k in (3, 4, 7):
                frames = wire.exchange("080#01", quiet=0.2)
                # the EMCY when the error comes (k = 3, 7: cleared by the good SYNC between)
                emcy = [f"08{n}#4082110000000000" for n in (1, 2, 3, 4)] if k != 4 else []
                assert frames == emcy, frames
                continue
            wire.send("080#")
            wire.wait_for("183#")  # the last drive's TPDO (the encoder is not started)
            accepted += 1
    finally:
        wire.close()
    emu.stop()
    t = emu.truth()["t"]
    period = GYMNAST_VARIANT.control.period_s
    assert len(t) == accepted
    np.testing.assert_allclose(t, np.arange(accepted) * period, atol=1e-12)


# -- the excavator under an independent master -----------------------------------------------------


def _base_node(net: canopen.Network, node_id: int) -> BaseNode402:
    node = BaseNode402(node_id, str(eds_path()))
    net.add_node(node)
    booted = threading.Event()
    node.nmt.add_heartbeat_callback(lambda state: booted.set() if state == 0 else None)
    node.nmt.send_command(0x82)
    assert booted.wait(2.0), f"node {node_id}: no boot-up message"
    return node


@needs_cpus(2, "canopen's SYNC and RPDO threads (250 Hz, wall clock) and the excavator's emulator")
def test_excavator_driven_by_canopen(start_emulator, bus_spec: BusSpec) -> None:
    """canopen boots the three drives, reads their identity and scaling, configures and enables
    them with BaseNode402, runs them on SYNC; the plant is released and moves; a target torque
    beyond 0x6072 is reported clamped (statusword bit 11) and pushes the arm its way."""
    emu = start_emulator(EXCAVATOR, bus_spec)
    plant = build_plant(EXCAVATOR_VARIANT.plant)
    net = connect_master(bus_spec)
    nodes: list[BaseNode402] = []
    try:
        absent = canopen.RemoteNode(4, str(eds_path()))
        net.add_node(absent)
        absent.sdo.RESPONSE_TIMEOUT = 0.2
        with pytest.raises(canopen.SdoCommunicationError):
            absent.sdo[0x1000].raw  # noqa: B018  (three drives, no encoder)
        for node_id, drive in zip((1, 2, 3), plant.drives, strict=True):
            node = _base_node(net, node_id)
            assert node.sdo[0x1000].raw == 0x00020192
            assert node.sdo[0x1018][4].raw == 0x20000000 + node_id
            assert node.sdo[0x6091][1].raw / node.sdo[0x6091][2].raw == drive.gear_ratio
            assert node.sdo[0x608F][1].raw == drive.encoder_cpr
            assert node.sdo[0x6076].raw == round(drive.rated_torque * 1000)  # mN·m
            node.setup_402_state_machine(read_pdos=True)
            node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
            node.nmt.state = "OPERATIONAL"
            nodes.append(node)
        net.sync.start(0.004)
        for node in nodes:
            node.rpdo[1].start(0.004)
        for node in nodes:
            node.state = "OPERATION ENABLED"
        positions: queue.Queue[int] = queue.Queue()
        nodes[0].tpdo[1].add_callback(lambda m: positions.put(m["Position actual value"].raw))
        first = positions.get(timeout=10.0)  # generous: CI machines are loaded
        nodes[0].sdo[0x6072].raw = 500  # 50 % of the rated torque
        nodes[0].rpdo[1]["Target torque"].raw = 32767
        deadline = time.monotonic() + 15.0
        while not nodes[0].statusword & 0x0800:
            assert time.monotonic() < deadline, "statusword bit 11 never set"
            nodes[0].check_statusword()
        assert nodes[0].state == "OPERATION ENABLED"
        time.sleep(0.6)  # ~150 SYNCs at the clamped torque
        while not positions.empty():
            positions.get()
        last = positions.get(timeout=10.0)
    finally:  # the periodic senders first: they must not outlive the bus
        for node in nodes:
            node.rpdo[1].stop()
        net.sync.stop()
        disconnect_master(net)
    err = emu.stop()
    assert "all drives enabled" in err
    assert last > first  # released, and driven positive by the clamped torque
    truth = emu.truth()
    assert len(truth["t"]) > 100
    np.testing.assert_array_equal(truth["q"][0], EXCAVATOR_VARIANT.plant.initial_position)
    assert truth["tau"][-1, 0] > 0


# -- reactions to a lost master --------------------------------------------------------------------


def _excavator_enabled(wire: Wire, *, heartbeat_ms: int, quick_stop: bool) -> None:
    for node in (1, 2, 3):
        if heartbeat_ms:
            wire.sdo_write(node, 0x1016, 1, (MASTER << 16) | heartbeat_ms, 4)
        wire.sdo_write(node, 0x1029, 1, 1, 1)  # stay OPERATIONAL: the TPDOs go on
        if quick_stop:
            wire.sdo_write(node, 0x6007, 0, 3, 2)  # abort connection: quick stop
    wire.enable_cst(1, 2, 3)


def test_master_heartbeat_loss_switches_the_drives_off_on_time(
    start_emulator, bus_spec: BusSpec
) -> None:
    """Lockstep, consumer time 100 ms, 0x6007 = 2 (disable voltage): at the 101st SYNC after the
    master's last heartbeat every drive reports EMCY 0x8130 and switches off; the truth shows no
    torque from the next period on (the arm then falls freely), not the last torque held."""
    emu = start_emulator(EXCAVATOR, bus_spec)
    wire = Wire(bus_spec)
    cycles = []
    try:
        _excavator_enabled(wire, heartbeat_ms=100, quick_stop=False)
        for node in (1, 2, 3):
            wire.sdo_write(node, 0x6007, 0, 2, 2)
        for k in range(150):
            if k == 0:
                wire.send("201#0F006400", "202#0F006400", "203#0F006400")  # 100 per mille
            wire.send("080#")
            if k in (0, 10):  # the master's last heartbeats, handled at rows 0 and 10
                wire.send(f"{cob_ids.heartbeat(MASTER):03X}#05")
            tpdo3, before = wire.wait_for("183#")
            cycles.append([*before, tpdo3])
    finally:
        wire.close()
    emu.stop()
    emcy = [k for k, c in enumerate(cycles) if "081#3081110000000000" in c]
    assert emcy == [111]  # > 100 ms after row 10, on simulated time; once
    assert sorted(f for f in cycles[111] if f.startswith("08")) == [
        f"08{n}#3081110000000000" for n in (1, 2, 3)
    ]
    states = [[word(f) & 0x6F for f in c if f[:3] in ("181", "182", "183")] for c in cycles]
    assert all(st == [0x27] * 3 for st in states[:111])  # OPERATION ENABLED up to then
    assert all(st == [0x40] * 3 for st in states[111:])  # SWITCH ON DISABLED from then on
    truth = emu.truth()
    tau = truth["tau"]
    assert np.all(tau[2:112] != 0)  # the commanded torque acted ...
    assert np.all(tau[113:] == 0)  # ... and is gone one period after the loss: nothing held
    assert np.all(truth["current"][113:] == 0)
    assert truth["powered"][:111].all()
    assert not truth["powered"][111:].any()


def test_a_mechanism_at_a_singularity_faults_its_drives_and_the_emulator_goes_on(
    start_emulator, bus_spec: BusSpec
) -> None:
    """Lockstep: the bucket's drive at full torque turns the bucket until the excavator's model
    reaches a singular configuration (the bucket loop folds). There it stops at rest (a physical
    arm would be at its end stop), every drive sends EMCY 0xFF01 (manufacturer-specific, error
    register: generic + manufacturer) once and goes to FAULT, the fault cannot be reset while
    jammed, and the emulator still serves the bus and stops cleanly (it used to die with the
    model's error, exit 2)."""
    emu = start_emulator(EXCAVATOR, bus_spec)
    wire = Wire(bus_spec)
    cycles: list[list[str]] = []
    try:
        _excavator_enabled(wire, heartbeat_ms=0, quick_stop=False)
        for _ in range(3000):
            wire.send("201#0F000000", "202#0F000000", "203#0F00E803", "080#")  # 1000 per mille
            tpdo3, before = wire.wait_for("183#")
            cycles.append([*before, tpdo3])
            if is_fault(word(tpdo3)):
                break
        wire.send("201#8F000000", "202#8F000000", "203#8F000000", "080#")  # fault reset
        wire.wait_for("183#")
        wire.send("080#")
        after_reset, _ = wire.wait_for("183#")
        code = wire.sdo_read(1, 0x603F)
    finally:
        wire.close()
    err = emu.stop()
    emcy = [(k, f) for k, c in enumerate(cycles) for f in c if f[:3] in ("081", "082", "083")]
    assert emcy, "no EMCY: the mechanism never jammed in 3 s"
    k_jam = emcy[0][0]
    assert sorted(f for _, f in emcy) == [f"08{n}#01FF810000000000" for n in (1, 2, 3)]
    assert {k for k, _ in emcy} == {k_jam}  # all three in the same cycle, once
    assert code == 0xFF01
    assert is_fault(word(after_reset))  # still jammed: no reset
    assert "mechanism jammed" in err
    assert "singularity" in err
    truth = emu.truth()
    assert np.all(truth["qd"][k_jam] == 0)  # at rest where it jammed (then off, it falls)
    assert not truth["powered"][k_jam + 1 :].any()
    assert np.all(np.isfinite(truth["q"]))


def _excavator_quick_stop(wire: Wire) -> None:
    for node in (1, 2, 3):
        wire.sdo_write(node, 0x6007, 0, 3, 2)


def test_sync_loss_in_lockstep_lets_simulated_time_run_on(
    start_emulator, bus_spec: BusSpec
) -> None:
    """Lockstep, 0x1006 = one period: the master stops sending SYNC; after the watchdog (0.3 s
    of wall time) simulated time runs on from the last SYNC, each drive reports EMCY 0x8100 and
    takes its fault reaction (0x6007 = 1, 0x605E = 2), and time stops again once all are off."""
    emu = start_emulator(GYMNAST, bus_spec, "lockstep", "--sync-watchdog", "0.3")
    wire = Wire(bus_spec)
    period_us = round(GYMNAST_VARIANT.control.period_s * 1e6)
    try:
        for node in (1, 2, 3):
            wire.sdo_write(node, 0x1006, 0, period_us, 4)
        wire.enable_cst(1, 2, 3)
        for _ in range(50):
            wire.send("201#0F002C01", "202#0F000000", "203#0F000000", "080#")  # 300 per mille
            wire.collect(count=3)
        t_last = time.monotonic()
        emcy: list[str] = []
        while len(emcy) < 3:
            text, _ = wire.wait_for("08", timeout=5.0)
            if text.endswith("#0081110000000000"):
                emcy.append(text[:3])
        waited = time.monotonic() - t_last
        deadline = time.monotonic() + 5.0
        while not all(is_fault(wire.sdo_read(n, 0x6041)) for n in (1, 2, 3)):
            assert time.monotonic() < deadline, "the drives did not reach FAULT"
        assert wire.sdo_read(1, 0x603F) == 0x8100
        torques = [wire.sdo_read(n, 0x6077) for n in (1, 2, 3)]
    finally:
        wire.close()
    err = emu.stop()
    assert sorted(emcy) == ["081", "082", "083"]
    assert waited >= 0.3 - 0.05  # not before the watchdog (t_last: after the last TPDOs came)
    assert "simulated time runs on from the last SYNC" in err
    assert "every power stage off" in err
    truth = emu.truth()
    synced = truth["synced"]
    assert synced[:50].all()
    assert len(synced) > 50
    assert not synced[50:].any()  # the rows of the reaction
    np.testing.assert_allclose(np.diff(truth["t"]), GYMNAST_VARIANT.control.period_s)
    assert truth["tau"][49, 0] == pytest.approx(30.0)  # 300 per mille of 100 N·m, held ...
    assert truth["powered"][:50].all()
    assert not truth["powered"][-1].any()  # ... but not forever: every drive off at the end
    assert torques == [0, 0, 0]
    assert len(synced) - 50 < 1000  # a stop of less than a second: well inside the stop timeout


@needs_cpus(2, "the emulator must keep its SYNC watchdog on time while the test sends SYNCs")
def test_sync_loss_in_realtime(start_emulator, bus_spec: BusSpec) -> None:
    """Realtime, 0x1006 = 50 ms (SYNC every 10 ms): each drive reports EMCY 0x8100 no sooner
    than 1.5 communication cycle periods after the last SYNC (the loss criterion) and not much
    later, takes its fault reaction (0x6007 = 1, 0x605E = 2: brake, then FAULT), and holds no
    torque after it. (The gymnast: the excavator's dynamics take 0.9 ms of CPU per ms of
    simulated time, too close to real time on a shared 2-core machine.)"""
    emu = start_emulator(GYMNAST, bus_spec, "realtime")
    wire = Wire(bus_spec)
    try:
        for node in (1, 2, 3):
            wire.sdo_write(node, 0x1006, 0, 50_000, 4)
            wire.sdo_write(node, 0x1029, 1, 1, 1)  # stay OPERATIONAL: the TPDOs go on
        wire.enable_cst(1, 2, 3)
        sync = sync_message()
        for _ in range(10):  # SYNC every 10 ms (the last one's send time is what counts)
            wire.send(sync)
            t_last = time.monotonic()
            time.sleep(0.01)
        emcy: dict[str, float] = {}
        while len(emcy) < 3:
            text, _ = wire.wait_for("08", timeout=5.0)
            if text.endswith("#0081110000000000"):
                emcy[text[:3]] = time.monotonic() - t_last
        deadline = time.monotonic() + 5.0
        while not all(is_fault(wire.sdo_read(n, 0x6041)) for n in (1, 2, 3)):
            assert time.monotonic() < deadline, "the drives did not reach FAULT"
        torques = [wire.sdo_read(n, 0x6077) for n in (1, 2, 3)]
    finally:
        wire.close()
    emu.stop()
    assert sorted(emcy) == ["081", "082", "083"]
    for delay in emcy.values():
        assert 0.075 <= delay < 0.075 + 0.5  # 1.5 x 50 ms after the last SYNC, not before
    assert torques == [0, 0, 0]
    truth = emu.truth()
    assert truth["synced"][:9].all()  # the SYNCs after the release
    assert (~truth["synced"]).any()  # then rows while the drives reacted without SYNC
    assert truth["powered"][0].all()
    assert not truth["powered"][-1].any()


# -- lockstep determinism --------------------------------------------------------------------------


def _sender(msg: can.Message) -> str:
    """Who sent a frame, from its COB-ID: "master" (NMT, SYNC, RPDOs, SDO requests, the master's
    heartbeat) or "nodes" (EMCY, TPDOs, SDO responses, the nodes' heartbeats)."""
    cob = msg.arbitration_id
    if cob in (cob_ids.NMT, cob_ids.SYNC, cob_ids.heartbeat(MASTER)):
        return "master"
    if cob_ids.node_of_sdo_request(cob) is not None:
        return "master"
    if any(cob_ids.node_of_rpdo(cob, n) is not None for n in (1, 2, 3, 4)):
        return "master"
    return "nodes"


def _lockstep_run(scenario: Path, spec: BusSpec, workdir: Path, start_emulator) -> dict[str, Any]:
    """``hil record`` + ``hil emulate`` + ``hil control --duration 0.2``, all lockstep."""
    log = workdir / "frames.blf"
    ready = workdir / "recorder.ready"
    recorder = subprocess.Popen(
        [
            *(sys.executable, "-m", "hil", "record", "--bus", str(spec)),
            *("--out", str(log), "--ready-file", str(ready)),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 30.0
        while not ready.exists():
            assert recorder.poll() is None, recorder.communicate()
            assert time.monotonic() < deadline, "recorder not ready"
            time.sleep(0.01)
        emu = start_emulator(scenario, spec, "lockstep")
        control = _hil(
            *("control", str(scenario), "--bus", str(spec), "--mode", "lockstep"),
            *("--duration", "0.2", "--out", str(workdir / "control.npz")),
            timeout=120.0,
        )
        assert control.returncode == 0, control.stderr
        emu.stop()
        time.sleep(0.2)  # the last frames reach the recorder
    finally:
        if recorder.poll() is None:
            recorder.send_signal(signal.SIGTERM)
        _, rec_err = recorder.communicate(timeout=10)
    assert recorder.returncode == 0, rec_err
    frames = list(can.LogReader(log))
    with np.load(workdir / "control.npz") as c:
        control_rec = {k: c[k] for k in ("position", "torque_cmd", "statusword")}
    return {
        "frames": frames,
        "truth": emu.truth(),
        "control": control_rec,
        "load": json.loads(Path(str(emu.truth_path) + ".json").read_text()),
    }


@pytest.mark.parametrize("scenario", [MOTOR_STEP, GYMNAST], ids=["motor_step", "gymnast"])
@pytest.mark.parametrize("transport", TRANSPORTS)
def test_two_lockstep_runs_give_identical_frames(
    tmp_path: Path, start_emulator, scenario: Path, transport: str
) -> None:
    runs = []
    for k in range(2):
        workdir = tmp_path / f"run{k}"
        workdir.mkdir()
        runs.append(_lockstep_run(scenario, spec_of(transport), workdir, start_emulator))
    a, b = runs
    for who in ("master", "nodes"):  # each sender's frames, in its order (ids and data)
        seq_a = [(m.arbitration_id, bytes(m.data)) for m in a["frames"] if _sender(m) == who]
        seq_b = [(m.arbitration_id, bytes(m.data)) for m in b["frames"] if _sender(m) == who]
        assert len(seq_a) > 200  # at least a frame per cycle
        assert seq_a == seq_b, f"{who}: the runs differ at frame {_first_difference(seq_a, seq_b)}"
    for key in a["truth"]:
        np.testing.assert_array_equal(a["truth"][key], b["truth"][key], err_msg=key)
    for key in a["control"]:
        np.testing.assert_array_equal(a["control"][key], b["control"][key], err_msg=key)
    assert len(a["truth"]["t"]) >= 200  # the run, then the controller's safe stop
    # the bus load the emulator measured is the load of the recorded frames
    recorded = sum(
        wire_bits(*f) for c in frames_by_cycle(a["frames"], sync_id=cob_ids.SYNC) for f in c
    )
    assert sum(a["load"]["bits"]) == recorded


def _first_difference(a: list[Any], b: list[Any]) -> int:
    return next(
        (k for k, (x, y) in enumerate(zip(a, b, strict=False)) if x != y), min(len(a), len(b))
    )
