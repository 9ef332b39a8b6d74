"""The fault plan as the emulator applies it (:mod:`hil.processes.faults`), frame by frame.

``hil emulate MOTOR_STEP --faults PLAN.toml`` as its own OS process on a real bus; the test is the
master: it enables drive 1 (CST, torque 0) and sends every SYNC itself, so it knows which cycle
each frame answers. The release SYNC is cycle 0 (t = 0); a fault at ``at_s`` = 5 ms acts from
cycle 5 at 1 kHz. Where a standard fixes the reaction it is checked to the frame: the EMCY's code
and error register (CiA 301), the statusword (CiA 402), the NMT state (boot-up, heartbeat), in the
burst that answers the fault's first SYNC.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import canopen
import numpy as np

from drives import cob_ids
from drives.cia402 import Cia402State, state_from_statusword
from drives.emcy import register_bits
from drives.nmt import BOOTUP_STATE, NmtState
from drives.objects import eds_path
from drives.trace import sdo_download
from hil.core.config import load_scenario
from hil.results.fault_log import fault_log_path
from hil.transport.bus import BusSpec
from plant_emulator.build import build_plant
from plant_emulator.drive import ServoDrive

from .conftest import MOTOR_STEP, EmulatorProcess, Wire, connect_master, disconnect_master, word

VARIANT = load_scenario(MOTOR_STEP).variants[0]
PERIOD = VARIANT.control.period_s
START = 5  # the fault's first cycle (at_s = START * PERIOD)
TPDO1 = f"{cob_ids.tpdo(1):03X}#"
EMCY1 = f"{cob_ids.emcy(1):03X}#"
HEARTBEAT1 = f"{cob_ids.heartbeat(1):03X}#"


def _plan(tmp_path: Path, text: str) -> str:
    path = tmp_path / "plan.toml"
    path.write_text(text)
    return str(path)


def _cycles(wire: Wire, n: int, *, quiet: float = 0.05) -> list[list[str]]:
    """Send ``n`` SYNCs; the frames that answer each."""
    return [wire.exchange("080#", quiet=quiet) for _ in range(n)]


def _released(wire: Wire) -> None:
    wire.enable_cst(1)
    wire.drain()


def _emcy(frame: str) -> tuple[int, int]:
    data = bytes.fromhex(frame.split("#")[1])
    return int.from_bytes(data[:2], "little"), data[2]


def test_drive_fault_is_emcy_603f_and_fault_in_the_first_cycle(
    start_emulator, bus_spec: BusSpec, tmp_path: Path
) -> None:
    """EMCY 0x2310 with error register generic + current in the burst of cycle 5, its TPDO in
    FAULT REACTION ACTIVE or FAULT (0x605E), 0x603F = 0x2310; a fault reset is refused while the
    cause lasts (cycles 5..9) and accepted once it cleared (from cycle 10)."""
    plan = _plan(
        tmp_path,
        f"[[faults]]\nkind = 'drive_fault'\nnode = 1\nat_s = {START * PERIOD!r}\n"
        f"duration_s = {5 * PERIOD!r}\ncode = 0x2310\n",
    )
    emu = start_emulator(MOTOR_STEP, bus_spec, "lockstep", "--faults", plan)
    wire = Wire(bus_spec)
    try:
        _released(wire)
        cycles = _cycles(wire, START + 1)
        code_603f = wire.sdo_read(1, 0x603F)
        wire.sdo_write(1, 0x6040, 0, 0x00, 2)
        wire.sdo_write(1, 0x6040, 0, 0x80, 2)  # fault reset while the cause is there
        during = wire.sdo_read(1, 0x6041)
        cycles += _cycles(wire, 5)  # cycles 6..10: the cause clears at cycle 10
        wire.sdo_write(1, 0x6040, 0, 0x00, 2)
        reset = wire.exchange(sdo_download(1, 0x6040, 0, 0x80, 2), count=2)
        after = wire.sdo_read(1, 0x6041)
    finally:
        wire.close()
    emu.stop()
    for k in range(START):
        assert not [f for f in cycles[k] if f.startswith(EMCY1)], k
        (tpdo,) = [f for f in cycles[k] if f.startswith(TPDO1)]
        assert state_from_statusword(word(tpdo)) is Cia402State.OPERATION_ENABLED
    emcys = [f for f in cycles[START] if f.startswith(EMCY1)]
    assert [_emcy(f) for f in emcys] == [(0x2310, 0x01 | register_bits(0x2310))]
    (tpdo,) = [f for f in cycles[START] if f.startswith(TPDO1)]
    reacting = (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.FAULT)
    assert state_from_statusword(word(tpdo)) in reacting
    assert code_603f == 0x2310
    assert state_from_statusword(during) is Cia402State.FAULT  # refused: the cause is present
    assert state_from_statusword(after) is Cia402State.SWITCH_ON_DISABLED  # reset once it cleared
    assert f"{EMCY1}0000000000000000" in reset  # EMCY "error reset", error register 0
    log = json.loads(fault_log_path(emu.truth_path).read_text())["faults"]
    assert log[0]["observed"]["emcy"][0]["code"] == 0x2310
    assert log[0]["window"]["started_s"] == START * PERIOD


def test_reboot_brings_back_the_eds_mapping_in_pre_operational(
    start_emulator, bus_spec: BusSpec, tmp_path: Path
) -> None:
    """TPDO1 remapped by the master (2 entries) before the run; at cycle 5 the node reboots:
    boot-up ``701#00`` in that cycle's answer and no TPDO; read back over SDO (canopen), 0x1A00
    holds the EDS defaults again, and the NMT state is PRE-OPERATIONAL."""
    plan = _plan(tmp_path, f"[[faults]]\nkind = 'reboot'\nnode = 1\nat_s = {START * PERIOD!r}\n")
    emu = start_emulator(MOTOR_STEP, bus_spec, "lockstep", "--faults", plan)
    wire = Wire(bus_spec)
    net = connect_master(bus_spec)
    try:
        tpdo_cob = cob_ids.tpdo(1)
        wire.sdo_write(1, 0x1800, 1, 0x80000000 | tpdo_cob, 4)
        wire.sdo_write(1, 0x1A00, 0, 0, 1)
        wire.sdo_write(1, 0x1A00, 0, 2, 1)  # statusword and position only
        wire.sdo_write(1, 0x1800, 1, tpdo_cob, 4)
        _released(wire)
        cycles = _cycles(wire, START + 1)
        node = net.add_node(1, eds_path("drive"))
        mapping = [node.sdo[0x1A00][sub].raw for sub in range(4)]
        heartbeat_ms = node.sdo[0x1017].raw  # the EDS default: none
        node.sdo[0x1017].raw = 10  # then 10 ms, on simulated time: ten SYNCs
        later = [f for c in _cycles(wire, 11, quiet=0.01) for f in c]
    finally:
        disconnect_master(net)
        wire.close()
    emu.stop()
    assert len(bytes.fromhex(cycles[START - 1][0].split("#")[1])) == 6  # remapped before
    assert f"{HEARTBEAT1}{BOOTUP_STATE:02X}" in cycles[START]
    assert not [f for f in cycles[START] if f.startswith(TPDO1)]  # PDOs only in OPERATIONAL
    od = canopen.import_od(eds_path("drive"), 1)
    defaults = [od.get_variable(0x1A00, sub) for sub in range(4)]
    expected = [v.default for v in defaults if v is not None]
    assert mapping == expected
    assert expected[0] == 3  # the EDS maps three objects (what the remapping changed)
    heartbeat_default = od.get_variable(0x1017)
    assert heartbeat_default is not None
    assert heartbeat_ms == heartbeat_default.default
    heartbeats = [f for f in later if f.startswith(HEARTBEAT1)]
    assert heartbeats == [f"{HEARTBEAT1}{NmtState.PRE_OPERATIONAL:02X}"]
    assert not [f for f in later if f.startswith(TPDO1)]


def test_crash_is_silent_for_the_window_then_boots(
    start_emulator, bus_spec: BusSpec, tmp_path: Path
) -> None:
    """Cycles 5..9: nothing from node 1 (no TPDO, no EMCY, no SDO answer); cycle 10: boot-up."""
    plan = _plan(
        tmp_path,
        f"[[faults]]\nkind = 'crash'\nnode = 1\nat_s = {START * PERIOD!r}\n"
        f"duration_s = {5 * PERIOD!r}\n",
    )
    emu = start_emulator(MOTOR_STEP, bus_spec, "lockstep", "--faults", plan)
    wire = Wire(bus_spec)
    try:
        _released(wire)
        cycles = _cycles(wire, START + 2)
        silent_sdo = wire.exchange("601#4041600000000000", quiet=0.2)
        cycles += _cycles(wire, 4)  # cycles 7..9 down, 10 boots
    finally:
        wire.close()
    emu.stop()
    assert all(any(f.startswith(TPDO1) for f in cycles[k]) for k in range(START))
    for k in range(START, START + 5):
        assert cycles[k] == [], (k, cycles[k])
    assert silent_sdo == []
    assert cycles[START + 5] == [f"{HEARTBEAT1}{BOOTUP_STATE:02X}"]
    truth = emu.truth()
    assert not truth["powered"][START:, 0].any()  # its power stage went off with it


def _positions(cycles: list[list[str]]) -> list[int]:
    out = []
    for frames in cycles:
        (tpdo,) = [f for f in frames if f.startswith(TPDO1)]
        data = bytes.fromhex(tpdo.split("#")[1])
        out.append(int.from_bytes(data[2:6], "little", signed=True))
    return out


def _true_increments(q: np.ndarray) -> list[int]:
    rad = 2.0 * math.pi / build_plant(VARIANT.plant).drives[0].encoder_cpr  # as the drive counts
    return [math.floor(float(x) / rad + 1e-9) for x in q]


def test_encoder_offset_freeze_and_noise(start_emulator, bus_spec: BusSpec, tmp_path: Path) -> None:
    """A load torque turns the shaft (the drive commands 0); 0x6064 in the TPDO is the true
    position plus 1000 increments in cycles 5..9, frozen at cycle 10's in cycles 10..14, the true
    one plus a non-zero integer draw in cycles 15..19 (seeded), and the true one after."""
    plan = _plan(
        tmp_path,
        "[[faults]]\nkind = 'load_torque'\njoint = 'shaft'\nat_s = 0.0\ntorque_nm = 2.0\n"
        f"[[faults]]\nkind = 'encoder'\nnode = 1\nmode = 'offset'\nvalue = 1000\n"
        f"at_s = {START * PERIOD!r}\nduration_s = {5 * PERIOD!r}\n"
        f"[[faults]]\nkind = 'encoder'\nnode = 1\nmode = 'freeze'\n"
        f"at_s = {2 * START * PERIOD!r}\nduration_s = {5 * PERIOD!r}\n"
        f"[[faults]]\nkind = 'encoder'\nnode = 1\nmode = 'noise'\nvalue = 50\nseed = 3\n"
        f"at_s = {3 * START * PERIOD!r}\nduration_s = {5 * PERIOD!r}\n",
    )
    emu = start_emulator(MOTOR_STEP, bus_spec, "lockstep", "--faults", plan)
    wire = Wire(bus_spec)
    try:
        _released(wire)
        cycles = _cycles(wire, 4 * START + 3)
    finally:
        wire.close()
    emu.stop()
    measured = _positions(cycles)
    true = _true_increments(emu.truth()["q"][: len(cycles), 0])
    assert true[-1] > true[START] + 100  # it turns
    diff = [m - t for m, t in zip(measured, true, strict=True)]
    assert diff[:START] == [0] * START
    assert diff[START : 2 * START] == [1000] * START
    assert measured[2 * START : 3 * START] == [true[2 * START]] * START
    noise = diff[3 * START : 4 * START]
    rng = np.random.default_rng(3)
    assert noise == [round(float(rng.normal(0.0, 50.0))) for _ in range(START)]
    assert any(noise)
    assert diff[4 * START :] == [0] * 3


def test_load_torque_impulse_of_one_period(
    start_emulator, bus_spec: BusSpec, tmp_path: Path
) -> None:
    """A one-period load of 3 N·m at cycle 5 on the shaft at rest (drive torque 0): the true
    velocity stays 0 up to cycle 5 and is the impulse over the shaft's inertia, τ·T/J, at
    cycle 6 (the drive's current loop only answers the back-EMF: within 2 %)."""
    torque = 3.0
    plan = _plan(
        tmp_path,
        f"[[faults]]\nkind = 'load_torque'\njoint = 'shaft'\nat_s = {START * PERIOD!r}\n"
        f"duration_s = {PERIOD!r}\ntorque_nm = {torque!r}\n",
    )
    emu = start_emulator(MOTOR_STEP, bus_spec, "lockstep", "--faults", plan)
    wire = Wire(bus_spec)
    try:
        _released(wire)
        _cycles(wire, START + 4)
    finally:
        wire.close()
    emu.stop()
    qd = emu.truth()["qd"][:, 0]
    plant = build_plant(VARIANT.plant)
    # the bare shaft: the rotor's inertia (its mechanism adds none)
    drive = plant.drives[0]
    assert isinstance(drive, ServoDrive)
    inertia = float(plant.mechanism.mass_matrix(np.zeros(1))[0, 0]) + drive.motor.J
    assert np.all(qd[: START + 1] == 0.0)
    np.testing.assert_allclose(qd[START + 1], torque * PERIOD / inertia, rtol=0.02)


def _torque_ramp(k: int) -> str:
    """The test master's RPDO1 of cycle ``k``: controlword enable operation, a target torque
    0x6071 of 0 before cycle ``START`` and a ramp of 40 ‰ of the rated torque per cycle from it."""
    torque = 40 * (k - START + 1) if k >= START else 0
    return f"{cob_ids.rpdo(1):03X}#0F00{torque.to_bytes(2, 'little', signed=True).hex().upper()}"


def _ramp_run(
    emu_start: Any, bus_spec: BusSpec, n: int, *args: str
) -> tuple[list[str], EmulatorProcess]:
    """``n`` cycles of the torque ramp: each SYNC, its burst, then the cycle's RPDO; node 1's
    TPDO of each cycle and the emulator's truth. A last SYNC closes the run, so that the emulator
    has read the last RPDO before it is stopped (the bus hands frames over in order)."""
    emu = emu_start(MOTOR_STEP, bus_spec, "lockstep", *args)
    wire = Wire(bus_spec)
    tpdos = []
    try:
        _released(wire)
        for k in range(n):
            (tpdo,) = [f for f in wire.exchange("080#", quiet=0.05) if f.startswith(TPDO1)]
            tpdos.append(tpdo)
            wire.send(_torque_ramp(k))
        closing = wire.exchange("080#", quiet=0.05)
        assert any(f.startswith(TPDO1) for f in closing), closing  # it served that SYNC
    finally:
        wire.close()
    emu.stop()
    return tpdos, emu


def test_an_overrun_past_the_period_makes_each_rpdo_govern_one_sync_later(
    start_emulator, bus_spec: BusSpec, tmp_path: Path
) -> None:
    """The test master sends a torque ramp from cycle 5, one RPDO per cycle after its burst,
    to a healthy emulator and to one whose plan overruns the master's compute by 1.5 ms (more
    than the 1 ms period) from cycle 5: each RPDO of the window arrives after the next SYNC and
    governs one SYNC later, so the shaft does under the overrun what it did one period earlier
    without it: the TPDO at SYNC k + 1 (statusword, position, torque) is the healthy one at SYNC
    k, and so is the true state. The emulator counts the cycles and the late RPDOs."""
    n = START + 12
    plan = _plan(
        tmp_path, f"[[faults]]\nkind = 'overrun'\nat_s = {START * PERIOD!r}\nextra_us = 1500.0\n"
    )
    healthy, emu_h = _ramp_run(start_emulator, bus_spec, n)
    overrun, emu_o = _ramp_run(start_emulator, bus_spec, n, "--faults", plan)
    assert healthy[START + 2] != healthy[START + 1]  # RPDO START governs from SYNC START + 1
    assert overrun[: START + 2] == healthy[: START + 2]
    assert overrun[START + 1 :] == healthy[START : n - 1]
    truth_h, truth_o = emu_h.truth(), emu_o.truth()
    for key in ("q", "qd", "current"):
        np.testing.assert_allclose(
            truth_o[key][START + 1 : n], truth_h[key][START : n - 1], rtol=1e-9, atol=0.0
        )
    assert np.abs(truth_h["qd"][n - 1, 0]) > 0.0
    (entry,) = json.loads(fault_log_path(emu_o.truth_path).read_text())["faults"]
    assert (entry["kind"], entry["target"]) == ("overrun", "controller")
    assert entry["observed"]["cycles"] == n + 1 - START  # with the closing SYNC's
    assert entry["observed"]["late_rpdos"] == n - START  # every RPDO of the window
    assert entry["window"]["started_s"] == START * PERIOD
