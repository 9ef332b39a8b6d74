"""The fixed-rate controller process: CANopen master, SYNC producer, control loop.

Start-up (the same against a physical CiA 402 drive; nothing of the emulator is assumed): for every
node, NMT reset communication and boot-up, device type and identity (0x1000, 0x1018), PDO mappings
written over SDO by the standard procedure, heartbeat producer and consumer, SYNC period, mode of
operation (CST), the drives' scaling read back (0x6075, 0x6076, 0x6072, 0x608F, 0x6091; CiA 406
0x6001, 0x6002), NMT start, and each drive walked to OPERATION ENABLED. Then the cyclic loop:

    SYNC -> the cycle's TPDOs -> estimator -> control law -> RPDOs

``realtime``: SYNC on absolute deadlines of the monotonic clock; TPDOs are awaited until a deadline
inside the period (``tpdo_deadline`` of it), a missing one is counted and the estimator predicts
through the cycle. ``lockstep``: no sleeping; every TPDO is awaited (a watchdog of seconds), so
results do not depend on the machine's load; the master's heartbeat runs on simulated time.

Per cycle it records, on the monotonic clock: ``sync_lateness_us`` (the SYNC send call against the
ideal schedule), ``tpdo_latency_us`` (SYNC sent to the cycle's last TPDO received), ``compute_us``,
``rpdo_latency_us`` (SYNC sent to the last RPDO sent), deadline misses (RPDOs not sent before the
next SYNC is due) and missing frames.

On any exit (end, SIGINT/SIGTERM, an error) the drives are brought to a safe state through the
cyclic path (quick stop until the drive reports the stop done, then disable voltage), then NMT stop
is broadcast, and the records are written.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import can
import canopen
import numpy as np

from controllers.base import Controller, PlantInfo
from controllers.build import build_controller, build_estimator
from controllers.cycle import ControlCycle
from drives.cia402 import COMMAND_CONTROLWORD, Cia402State, Command, OperationMode
from drives.client import (
    DriveClient,
    DriveConfig,
    EncoderClient,
    EncoderConfig,
    Feedback,
    PdoConfig,
    Setpoint,
)
from hil.core.config import Variant
from hil.core.errors import BusTimeoutError, HilError, ProtocolError
from hil.processes.clock import (
    FixedRateClock,
    RealtimeSettings,
    realtime_settings,
    restore_settings,
)
from hil.transport.bus import LOCKSTEP_POLL_US, recv_polling
from plant_emulator.build import build_plant
from plant_emulator.mechanisms.base import FloatArray

__all__ = ["ControllerProcess", "DriveScaling", "NodeIds"]

#: python-can buses whose receive timestamps are the host's wall clock (``time.time()``): on them
#: a frame sent before a SYNC is told by its stamp
WALL_CLOCK_BUSES = frozenset({"LoopbackBus", "SocketcanBus", "VirtualBus"})

log = logging.getLogger("hil.control")

Mode = Literal["realtime", "lockstep"]
_U8, _U16, _U32 = 0x0005, 0x0006, 0x0007
SYNC = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
HEARTBEAT_MS = 100
SYNC_WINDOW_PERIODS = 4
#: the nodes' heartbeat periods (ms), staggered so that heartbeats rarely share a SYNC cycle: with
#: every node on 100 ms their heartbeats would all land in the same cycle and, on the gymnast at
#: 1 kHz, push that cycle past 100 % of a 1 Mbit/s wire.
NODE_HEARTBEAT_MS = (97, 101, 103, 107, 109, 113, 127, 131)


@dataclass(frozen=True)
class NodeIds:
    drives: tuple[int, ...]
    encoders: tuple[int, ...]
    master: int = 100


@dataclass(frozen=True)
class DriveScaling:
    """What the drive's own objects say about its units (read over SDO at start-up)."""

    rated_torque_nm: float  # 0x6076, motor side
    rated_current_a: float  # 0x6075
    max_torque_permille: int  # 0x6072
    increments_per_rev: float  # 0x608F: increments per motor revolution
    gear_ratio: float  # 0x6091: motor revolutions per shaft revolution

    @property
    def joint_rad_per_increment(self) -> float:
        return 2.0 * math.pi / (self.increments_per_rev * self.gear_ratio)

    @property
    def joint_nm_per_permille(self) -> float:
        return self.gear_ratio * self.rated_torque_nm / 1000.0


@dataclass
class _Records:
    t: list[float] = field(default_factory=list)
    position: list[FloatArray] = field(default_factory=list)
    velocity: list[FloatArray] = field(default_factory=list)
    velocity_fd: list[FloatArray] = field(default_factory=list)
    torque_cmd: list[FloatArray] = field(default_factory=list)
    torque_meas: list[FloatArray] = field(default_factory=list)
    states: list[list[int]] = field(default_factory=list)
    sync_lateness_us: list[float] = field(default_factory=list)
    tpdo_latency_us: list[float] = field(default_factory=list)
    compute_us: list[float] = field(default_factory=list)
    rpdo_latency_us: list[float] = field(default_factory=list)
    deadline_miss: list[bool] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)


class ControllerProcess:
    """The controller side of a bus run.

    Parameters
    ----------
    variant : Variant
        Scenario variant: the control law, the estimator, the rate and the duration (and the
        design model a law may use for design-time computation).
    bus : can.BusABC
    mode : {"realtime", "lockstep"}
    nodes : NodeIds
        The node ids of the drives (actuated joints, in order) and the encoders (passive joints).
    """

    def __init__(
        self,
        variant: Variant,
        bus: can.BusABC,
        mode: Mode,
        nodes: NodeIds,
        *,
        tpdo_deadline: float = 0.6,
        watchdog_s: float = 1.0,
        poll_us: float = LOCKSTEP_POLL_US,
        compensate_delay: bool = True,
        progress: Path | None = None,
    ) -> None:
        self.variant = variant
        self.bus = bus
        self.mode: Mode = mode
        self.ids = nodes
        self.period = variant.control.period_s
        self.cycles = variant.control.cycles
        self.tpdo_deadline = tpdo_deadline
        self.watchdog_s = watchdog_s
        if not 0 <= poll_us <= 1e6:
            raise HilError(f"poll_us (={poll_us!r}) must be in [0, 1e6] µs")
        # lockstep: poll for the cycle's TPDOs before sleeping (see hil.transport.bus.recv_polling)
        self.poll_s = poll_us * 1e-6 if mode == "lockstep" else 0.0
        self.compensate_delay = compensate_delay
        self.progress = progress
        self.design = build_plant(variant.plant)
        mech = self.design.mechanism
        if len(nodes.drives) != len(mech.actuated) or len(nodes.encoders) != len(mech.passive):
            raise HilError(
                f"node ids {nodes} do not match the plant: {len(mech.actuated)} drives and "
                f"{len(mech.passive)} encoders"
            )
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.02
        # 0x1006, the communication cycle the drives watch SYNC against: a drive declares SYNC lost
        # after 1.5 x 0x1006 without one (CANopenNode's margin). Declaring 4 periods gives 6
        # periods of tolerance: a noisy host's SYNC lateness (p99 ~0.3 ms, worst ~1 ms here)
        # would otherwise trip 1.5 periods at 1 kHz. Lockstep runs are immune either way.
        period_us = round(SYNC_WINDOW_PERIODS * self.period * 1e6)
        common: dict[str, Any] = {
            "master_node_id": nodes.master,
            "consumer_heartbeat_ms": 3 * HEARTBEAT_MS,
            "sync_period_us": period_us,
            "boot_timeout_s": 5.0,
            "state_timeout_s": 5.0,
        }
        self.drives = [
            DriveClient(
                self.network,
                DriveConfig(
                    nid,
                    mode=OperationMode.CYCLIC_SYNCHRONOUS_TORQUE,
                    rpdos=(PdoConfig(("controlword", "target_torque")),),
                    tpdos=(PdoConfig(("statusword", "position_actual", "torque_actual")),),
                    producer_heartbeat_ms=NODE_HEARTBEAT_MS[k % len(NODE_HEARTBEAT_MS)],
                    **common,
                ),
            )
            for k, nid in enumerate(nodes.drives)
        ]
        self.encoders = [
            EncoderClient(
                self.network,
                EncoderConfig(
                    nid,
                    tpdos=(PdoConfig(("position_value",)),),
                    producer_heartbeat_ms=NODE_HEARTBEAT_MS[
                        (len(nodes.drives) + e) % len(NODE_HEARTBEAT_MS)
                    ],
                    **common,
                ),
            )
            for e, nid in enumerate(nodes.encoders)
        ]
        self.records = _Records()
        self._heartbeat = can.Message(
            arbitration_id=0x700 + nodes.master, data=b"\x05", is_extended_id=False
        )
        self.baseline_lateness_us: list[float] = []
        self.loop_wall_s = 0.0
        self.settings = RealtimeSettings()
        self.error: str | None = None
        self.cycles_done = 0
        self.scaling: list[DriveScaling] = []
        self.encoder_units: list[tuple[int, int]] = []
        self.controller: Controller | None = None  # the law, once built (for its reference)

    # -- start-up ---------------------------------------------------------------------------
    def start_up(self) -> None:
        """Boot, configure and enable every node (SDO, with canopen's notifier running)."""
        self.network.connect()
        for c in [*self.drives, *self.encoders]:
            c.start_up()
        for c in self.drives:
            num, den = c.read(0x6091, 1, _U32), c.read(0x6091, 2, _U32)
            inc, revs = c.read(0x608F, 1, _U32), c.read(0x608F, 2, _U32)
            self.scaling.append(
                DriveScaling(
                    rated_torque_nm=c.read(0x6076, 0, _U32) / 1000.0,
                    rated_current_a=c.read(0x6075, 0, _U32) / 1000.0,
                    max_torque_permille=c.read(0x6072, 0, _U16),
                    increments_per_rev=inc / revs,
                    gear_ratio=num / den,
                )
            )
        for e in self.encoders:
            self.encoder_units.append((e.read(0x6001, 0, _U32), e.read(0x6002, 0, _U32)))
        self._check_against_design()
        self.first = [c.enable() for c in self.drives]

    def _check_against_design(self) -> None:
        """Warn where the drives disagree with the scenario's design model (physical drives)."""
        for k, (s, d) in enumerate(zip(self.scaling, self.design.drives, strict=True)):
            if abs(s.gear_ratio - d.gear_ratio) > 1e-6 * d.gear_ratio:
                log.warning(
                    "drive %d: gear ratio %.4g on the drive, %.4g in the scenario",
                    k,
                    s.gear_ratio,
                    d.gear_ratio,
                )

    def plant_info(self) -> PlantInfo:
        """What the law may know, from the drives' own objects."""
        mech = self.design.mechanism
        return PlantInfo(
            joint_names=tuple(mech.joint_names),
            actuated=tuple(mech.actuated),
            torque_limit=np.array(
                [s.max_torque_permille * s.joint_nm_per_permille for s in self.scaling]
            ),
            torque_per_amp=np.array(
                [s.gear_ratio * s.rated_torque_nm / s.rated_current_a for s in self.scaling]
            ),
        )

    # -- the loop ---------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        """Start up, run the cyclic loop until the scenario ends or ``stop`` is set, shut down."""
        try:
            self.start_up()
            controller = build_controller(
                self.variant.controller, self.design, info=self.plant_info()
            )
            self.controller = controller
            self._loop(controller, stop)
        except (HilError, can.CanError, OSError) as err:
            self.error = f"{type(err).__name__}: {err}"
            log.error("controller: %s", self.error)
            raise
        finally:
            try:
                self._safe_stop()
            finally:
                if self.settings.gc_disabled:
                    restore_settings(self.settings)

    def _loop(self, controller: Controller, stop: threading.Event) -> None:
        mech = self.design.mechanism
        n = mech.n
        act, pas = list(mech.actuated), list(mech.passive)
        res = np.empty(n)
        for k, j in enumerate(act):
            res[j] = self.scaling[k].joint_rad_per_increment
        for e, j in enumerate(pas):
            res[j] = 2.0 * math.pi / self.encoder_units[e][0]
        nm_pm = np.array([s.joint_nm_per_permille for s in self.scaling])
        estimator = build_estimator(self.variant.estimator, res, self.period)
        cycle = ControlCycle(
            controller,
            estimator,
            res,
            nm_pm,
            self.period,
            actuation_delay=self.period if self.compensate_delay else 0.0,
        )
        drive_cob = {0x180 + nid: k for k, nid in enumerate(self.ids.drives)}
        enc_cob = {0x180 + nid: e for e, nid in enumerate(self.ids.encoders)}
        expected = len(drive_cob) + len(enc_cob)
        counts = np.zeros(n)
        tpm = np.zeros(len(act))
        states = [0] * len(act)
        enc_raw: list[int | None] = [None] * len(pas)
        enc_turns = [0] * len(pas)
        limits = [s.max_torque_permille for s in self.scaling]
        enable_cw = COMMAND_CONTROLWORD[Command.ENABLE_OPERATION]
        # the first RPDO: what enable() left the drives holding
        for c, sp in zip(self.drives, self.first, strict=True):
            self.bus.send(c.encode_rpdo(sp))
        if self.network.notifier is not None:  # the loop reads the bus itself from here on
            self.network.notifier.stop(1.0)
            self.network.notifier = None
        realtime = self.mode == "realtime"
        if realtime:
            self.settings = realtime_settings()
            self.baseline_lateness_us = self._baseline(self.cycles, stop)
        clock = FixedRateClock(self.period)
        # a TPDO's wait: a deadline inside the period (realtime), or the watchdog (lockstep)
        window = self.tpdo_deadline * self.period if realtime else self.watchdog_s
        # the progress file about 4 times a second of the loop's clock
        progress_every = max(1, round(0.25 / self.period))
        hb_every = max(1, round(HEARTBEAT_MS * 1e-3 / self.period))
        rec = self.records
        prev_sync = None
        wall_stamps = type(self.bus).__name__ in WALL_CLOCK_BUSES
        ideal = clock.start()
        t_loop0 = time.monotonic()
        for k in range(self.cycles):
            if stop.is_set():
                break
            # a TPDO of an earlier cycle that came after its deadline must not pass for this one:
            # what is queued is drained before the wait for the deadline (the own frames' echoes
            # among it would otherwise count in the SYNC's lateness: 20 µs at the median). What
            # comes during the wait is told by its receive stamp where the bus stamps with the
            # host's wall clock (below); on other buses (a PCAN or Kvaser adapter stamps with its
            # own clock) it is drained after the wait, at the cost of a read in the SYNC's time.
            # In lockstep nothing is late (every TPDO is awaited): what is queued, the echoes of
            # the own frames mostly, is read while the TPDOs are awaited, not before the SYNC.
            while realtime and (late := self.bus.recv(timeout=0.0)) is not None:
                self._watch(late)
            if k > 0 and realtime:
                ideal = clock.wait_next()
                if not wall_stamps:
                    while (late := self.bus.recv(timeout=0.0)) is not None:
                        self._watch(late)
            t_sync_wall = time.time()
            t_sync = time.monotonic()
            self.bus.send(SYNC)
            if k % hb_every == hb_every // 2:  # half a period off the nodes' boot-time phase
                self.bus.send(self._heartbeat)
            got = 0
            seen: set[int] = set()
            t_last = t_sync
            limit = t_sync + window
            while got < expected:
                remaining = limit - time.monotonic()
                if remaining <= 0 or stop.is_set():
                    break
                msg = recv_polling(self.bus, min(remaining, 0.05), self.poll_s)
                if msg is None:
                    continue
                cob = msg.arbitration_id
                if msg.is_extended_id or cob in seen:
                    continue
                if wall_stamps and msg.timestamp < t_sync_wall:  # sent before this SYNC
                    self._watch(msg)  # an EMCY among them is still logged
                    continue
                if cob in drive_cob:
                    i = drive_cob[cob]
                    fb: Feedback = self.drives[i].decode_tpdo(msg)
                    j = act[i]
                    counts[j] = fb.position_actual if fb.position_actual is not None else counts[j]
                    tpm[i] = fb.torque_actual if fb.torque_actual is not None else tpm[i]
                    states[i] = fb.statusword or 0
                elif cob in enc_cob:
                    e = enc_cob[cob]
                    fe = self.encoders[e].decode_tpdo(msg)
                    raw = int(fe.position_value or 0)
                    _, span = self.encoder_units[e]
                    prev = enc_raw[e]
                    if prev is None:
                        enc_turns[e] = -span if raw > span // 2 else 0
                    else:
                        d = raw - prev
                        if d > span // 2:
                            enc_turns[e] -= span
                        elif d < -span // 2:
                            enc_turns[e] += span
                    enc_raw[e] = raw
                    counts[pas[e]] = raw + enc_turns[e]
                else:
                    self._watch(msg)  # heartbeats and the rest pass; an EMCY is logged
                    continue
                seen.add(cob)
                got += 1
                t_last = time.monotonic()
            if stop.is_set():
                break
            if got < expected and not realtime:
                missing = sorted((set(drive_cob) | set(enc_cob)) - seen)
                raise BusTimeoutError(
                    f"cycle {k}: no TPDO from COB-ID(s) {', '.join(hex(c) for c in missing)} "
                    f"within the {self.watchdog_s} s lockstep watchdog"
                )
            for i, sw in enumerate(states):
                if (sw & 0x4F) == 0x08:
                    raise ProtocolError(
                        f"cycle {k}: drive node {self.ids.drives[i]} reports FAULT "
                        f"(statusword 0x{sw:04X})"
                    )
            dt = t_sync - prev_sync if realtime and prev_sync is not None else self.period
            prev_sync = t_sync
            out = cycle.step(k * self.period, counts if got == expected else None, tpm, dt)
            for i, c in enumerate(self.drives):
                pm = round(out.torque[i] / nm_pm[i])
                pm = max(-limits[i], min(limits[i], pm))
                self.bus.send(c.encode_rpdo(Setpoint(controlword=enable_cw, target_torque=pm)))
            t_rpdo = time.monotonic()
            rec.t.append(k * self.period)
            # the cycle's estimates are arrays of their own each cycle: kept as they are; the
            # command is copied (a user's law may hand back an array it keeps)
            rec.position.append(out.position)
            rec.velocity.append(out.velocity)
            rec.velocity_fd.append(out.velocity_fd)
            rec.torque_cmd.append(np.array(out.torque, dtype=float))
            rec.torque_meas.append(out.measured_torque)
            rec.states.append(list(states))
            rec.sync_lateness_us.append((t_sync - ideal) * 1e6 if realtime else 0.0)
            rec.tpdo_latency_us.append((t_last - t_sync) * 1e6)
            rec.compute_us.append(out.compute_s * 1e6)
            rec.rpdo_latency_us.append((t_rpdo - t_sync) * 1e6)
            rec.deadline_miss.append(realtime and t_rpdo > ideal + self.period)
            rec.missing.append(expected - got)
            self.cycles_done = k + 1
            if self.progress is not None and k % progress_every == 0:
                self._write_progress()
            self.loop_wall_s = time.monotonic() - t_loop0
        self._write_progress()

    def _write_progress(self) -> None:
        """``cycles_done cycles_planned`` into the progress file (for the supervisor's bar)."""
        if self.progress is not None:
            tmp = self.progress.with_suffix(".tmp")
            tmp.write_text(f"{self.cycles_done} {self.cycles}\n")
            tmp.replace(self.progress)

    def _baseline(self, cycles: int, stop: threading.Event) -> list[float]:
        """The machine's own noise: a bare fixed-rate loop, same settings, as many cycles."""
        clock = FixedRateClock(self.period)
        clock.start()
        late = []
        for _ in range(cycles):
            if stop.is_set():
                break
            ideal = clock.wait_next()
            late.append((time.monotonic() - ideal) * 1e6)
        return late

    def _watch(self, msg: can.Message) -> None:
        if 0x80 < msg.arbitration_id < 0x100 and len(msg.data) >= 3:
            code = int.from_bytes(bytes(msg.data[:2]), "little")
            if code:
                log.warning("EMCY from node %d: code 0x%04X", msg.arbitration_id - 0x80, code)

    # -- shutdown ---------------------------------------------------------------------------
    def _safe_stop(self, timeout_s: float = 2.0) -> None:
        """Quick stop, then disable, over the cyclic path (so a lockstep plant keeps moving while
        the drives brake), then NMT stop to all nodes."""
        if not self.drives:
            return
        try:
            self._cyclic_command(
                COMMAND_CONTROLWORD[Command.QUICK_STOP], timeout_s, until_stopped=True
            )
            self._cyclic_command(
                COMMAND_CONTROLWORD[Command.DISABLE_VOLTAGE], 5 * self.period, until_stopped=False
            )
        except (can.CanError, OSError) as err:
            log.warning("safe stop: %s", err)
        finally:
            try:
                self.bus.send(
                    can.Message(arbitration_id=0x000, data=b"\x02\x00", is_extended_id=False)
                )
            except (can.CanError, OSError) as err:
                log.warning("NMT stop: %s", err)
            if self.network.notifier is not None:
                self.network.notifier.stop(1.0)
                self.network.notifier = None

    def _cyclic_command(self, controlword: int, timeout_s: float, *, until_stopped: bool) -> None:
        drive_cob = {0x180 + nid: k for k, nid in enumerate(self.ids.drives)}
        enc_cob = {0x180 + nid for nid in self.ids.encoders}
        done = [False] * len(self.drives)
        cycles = max(1, math.ceil(timeout_s / self.period))
        silent = 0
        hb_every = max(1, round(HEARTBEAT_MS * 1e-3 / self.period))
        for k in range(cycles):
            # a cycle as in the loop: SYNC, the TPDOs, then the RPDOs (one set per SYNC cycle)
            self.bus.send(SYNC)
            if k % hb_every == 0:  # the drives still watch the master's heartbeat
                self.bus.send(self._heartbeat)
            wait = self.period if self.mode == "realtime" else (0.2 if silent == 0 else 0.05)
            t_end = time.monotonic() + wait
            seen = 0
            others = 0  # the encoders' TPDOs: waited for too, so the next SYNC never races them
            while (seen < len(self.drives) or others < len(enc_cob)) and time.monotonic() < t_end:
                msg = self.bus.recv(timeout=max(0.0, t_end - time.monotonic()))
                if msg is not None and msg.arbitration_id in enc_cob:
                    others += 1
                if msg is None or msg.arbitration_id not in drive_cob:
                    continue
                seen += 1
                fb = self.drives[drive_cob[msg.arbitration_id]].decode_tpdo(msg)
                st = fb.state
                done[drive_cob[msg.arbitration_id]] = st in (
                    Cia402State.SWITCH_ON_DISABLED,
                    Cia402State.FAULT,
                    Cia402State.NOT_READY_TO_SWITCH_ON,
                ) or (st is Cia402State.QUICK_STOP_ACTIVE and bool((fb.statusword or 0) & 0x0400))
            for c in self.drives:
                self.bus.send(c.encode_rpdo(Setpoint(controlword=controlword)))
            if self.mode == "realtime":
                time.sleep(max(0.0, t_end - time.monotonic()))
            silent = silent + 1 if seen == 0 else 0
            if silent >= 3:
                log.warning("safe stop: the drives send no TPDO any more (not operational?)")
                return
            if until_stopped and all(done):
                return

    # -- results ----------------------------------------------------------------------------
    def write(self, path: Path) -> None:
        """Write the per-cycle records (``.npz``) and a summary (``.json`` beside it)."""
        r = self.records
        n = self.design.n
        n_act = len(self.design.drives)

        def arr(v: list[Any], width: int) -> np.ndarray:
            return np.array(v, dtype=float) if v else np.zeros((0, width))

        np.savez_compressed(
            path,
            t=np.array(r.t),
            position=arr(r.position, n),
            velocity=arr(r.velocity, n),
            velocity_fd=arr(r.velocity_fd, n),
            torque_cmd=arr(r.torque_cmd, n_act),
            torque_meas=arr(r.torque_meas, n_act),
            statusword=np.array(r.states, dtype=int).reshape(-1, n_act),
            sync_lateness_us=np.array(r.sync_lateness_us),
            tpdo_latency_us=np.array(r.tpdo_latency_us),
            compute_us=np.array(r.compute_us),
            rpdo_latency_us=np.array(r.rpdo_latency_us),
            deadline_miss=np.array(r.deadline_miss, dtype=bool),
            baseline_lateness_us=np.array(self.baseline_lateness_us),
            missing=np.array(r.missing, dtype=int),
        )
        summary = {
            "mode": self.mode,
            "cycles": self.cycles_done,
            "cycles_planned": self.cycles,
            "period_s": self.period,
            "error": self.error,
            "loop_wall_s": self.loop_wall_s,
            "realtime_factor": (self.cycles_done * self.period / self.loop_wall_s)
            if self.loop_wall_s
            else None,
            "realtime_settings": self.settings.as_dict(),
            "scaling": [vars(s) for s in self.scaling],
            "nodes": vars(self.ids),
        }
        path.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
