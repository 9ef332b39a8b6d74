"""The fixed-rate controller process: CANopen master, SYNC producer, control loop.

Start-up (the same against a physical CiA 402 drive; nothing of the emulator is assumed): for every
node, NMT reset communication and boot-up, device type and identity (0x1000, 0x1018), PDO mappings
written over SDO by the standard procedure, heartbeat producer and consumer, SYNC period, mode of
operation (CST), the drives' scaling read back (0x6075, 0x6076, 0x6072, 0x608F, 0x6091; CiA 406
0x6001, 0x6002), NMT start, and each drive walked to OPERATION ENABLED. What each node is
configured with (node ids, PDO mappings, heartbeat periods, SYNC window) is the run's bus plan
(:mod:`hil.processes.bus_plan`), which the emulator and ``hil check`` share. Then the cyclic loop,
one cycle as four named steps (after ros2_control's read / update / write)::

    _read     SYNC (and the master's heartbeat when due) -> the cycle's TPDOs into the sample
              (position counts, torques, statuswords); stale frames told apart, EMCYs logged
    _update   the state checks (a TPDO missing in lockstep, a drive in FAULT), then
              ControlCycle.step: estimator -> control law
    _write    the RPDOs: the torque commands quantised to per mille, clamped to 0x6072
    _record   the cycle's records

The steps share one :class:`_LoopState`, built once before the loop: the per-cycle constants and
the sample arrays the TPDOs are decoded into, in place.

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
from controllers.cycle import ControlCycle, CycleOutput
from drives.cia402 import (
    COMMAND_CONTROLWORD,
    Cia402State,
    Command,
    is_fault,
    quick_stop_done,
)
from drives.client import DriveClient, DriveScaling, EncoderClient, Feedback, Setpoint
from drives.cob_ids import node_of_emcy
from drives.nmt import ALL_NODES, NmtCommand, NmtState, heartbeat_message, nmt_message, sync_message
from hil.core.config import Variant
from hil.core.errors import BusTimeoutError, HilError, ProtocolError
from hil.processes.bus_plan import BusPlan, NodeIds
from hil.processes.clock import (
    FixedRateClock,
    RealtimeSettings,
    realtime_settings,
    restore_settings,
)
from hil.results.references import LawReference
from hil.results.rundir import reference_path
from hil.transport.bus import LOCKSTEP_POLL_US, recv_polling
from plant_emulator.build import build_plant
from plant_emulator.mechanisms.base import FloatArray
from plant_emulator.plant import CoupledPlant

__all__ = ["ControllerProcess"]

#: python-can buses whose receive timestamps are the host's wall clock (``time.time()``): on them
#: a frame sent before a SYNC is told by its stamp
WALL_CLOCK_BUSES = frozenset({"LoopbackBus", "SocketcanBus", "VirtualBus"})

log = logging.getLogger("hil.control")

Mode = Literal["realtime", "lockstep"]
#: the SYNC frame the master produces (one object, sent every cycle)
SYNC = sync_message()
#: CiA 402 states in which a drive's stop is over (with QUICK STOP ACTIVE at rest, see
#: :func:`drives.cia402.quick_stop_done`)
_STOPPED = (
    Cia402State.SWITCH_ON_DISABLED,
    Cia402State.FAULT,
    Cia402State.NOT_READY_TO_SWITCH_ON,
)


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


@dataclass(eq=False, slots=True)
class _LoopState:
    """What the steps of the cyclic loop share, built once before it.

    The constants of the loop, the sample the cycle's TPDOs are decoded into (in place), and the
    stamps of the cycle now (monotonic s).
    """

    cycle: ControlCycle
    clock: FixedRateClock
    realtime: bool
    #: the bus stamps frames with the host's wall clock: a frame sent before a SYNC is told by it
    wall_stamps: bool
    #: how long the TPDOs are awaited after the SYNC (s)
    window: float
    #: the master's heartbeat goes with SYNC k where ``k % hb_every == hb_phase``
    hb_every: int
    hb_phase: int
    #: TPDOs per cycle
    expected: int
    #: joint index of each drive, of each encoder
    act: list[int]
    pas: list[int]
    #: each encoder's position range (0x6002, measuring units)
    spans: list[int]
    #: joint N·m per per mille of each drive, its 0x6072 (per mille)
    nm_pm: FloatArray
    limits: list[int]
    enable_cw: int
    # the sample
    counts: FloatArray
    tpm: FloatArray
    states: list[int]
    enc_raw: list[int | None]
    enc_turns: list[int]
    #: the RPDOs' target torques (per mille)
    permille: list[int]
    #: the COB-IDs of the TPDOs received this cycle
    seen: set[int]
    # the cycle now
    ideal: float = 0.0
    t_sync: float = 0.0
    t_last: float = 0.0
    got: int = 0
    prev_sync: float | None = None


def _unwrap(raw: int, previous: int | None, turns: int, span: int) -> int:
    """The wrap offset of an encoder reading (measuring units, a multiple of ``span``).

    ``raw`` is the reading (0..span-1), ``previous`` the one before (None: the first), ``turns``
    the offset so far. A jump of more than half the range is a wrap; the first reading in the
    upper half of the range is taken for a small negative position.
    """
    if previous is None:
        return -span if raw > span // 2 else 0
    d = raw - previous
    if d > span // 2:
        return turns - span
    if d < -span // 2:
        return turns + span
    return turns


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
        The node ids of the drives (actuated joints, in order) and the encoders (passive joints);
        with the period, the run's :class:`~hil.processes.bus_plan.BusPlan`.
    design : CoupledPlant, optional
        The design model of the variant's plant, where the caller built it already (else built
        here): what the law is designed on and the drives are checked against, never stepped.
    """

    def __init__(
        self,
        variant: Variant,
        bus: can.BusABC,
        mode: Mode,
        nodes: NodeIds,
        *,
        design: CoupledPlant | None = None,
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
        self.design = build_plant(variant.plant) if design is None else design
        mech = self.design.mechanism
        if len(nodes.drives) != len(mech.actuated) or len(nodes.encoders) != len(mech.passive):
            raise HilError(
                f"node ids {nodes} do not match the plant: {len(mech.actuated)} drives and "
                f"{len(mech.passive)} encoders"
            )
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.02
        #: what every node is configured with (PDO mappings, heartbeats, SYNC window)
        self.plan = BusPlan(nodes, self.period)
        self.drives = [
            DriveClient(self.network, self.plan.drive_startup(k)) for k in range(len(nodes.drives))
        ]
        self.encoders = [
            EncoderClient(self.network, self.plan.encoder_startup(e))
            for e in range(len(nodes.encoders))
        ]
        # TPDO COB-ID -> drive / encoder index: the TPDOs the clients configured (the loop and the
        # safe stop route by these alone)
        self._drive_of = {cob: k for k, c in enumerate(self.drives) for cob in c.tpdo_cob_ids}
        self._encoder_of = {cob: e for e, c in enumerate(self.encoders) for cob in c.tpdo_cob_ids}
        self.records = _Records()
        self._heartbeat = heartbeat_message(nodes.master, NmtState.OPERATIONAL)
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
        self.scaling = [c.read_scaling() for c in self.drives]
        self.encoder_units = [e.read_units() for e in self.encoders]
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
        """The cyclic loop: :meth:`_read`, :meth:`_update`, :meth:`_write`, :meth:`_record`."""
        s = self._prepare(controller, stop)
        # the progress file about 4 times a second of the loop's clock
        progress_every = max(1, round(0.25 / self.period))
        t_loop0 = time.monotonic()
        for k in range(self.cycles):
            if stop.is_set():
                break
            self._read(s, k, stop)
            if stop.is_set():
                break
            out = self._update(s, k)
            t_rpdo = self._write(s, out)
            self._record(s, k, out, t_rpdo)
            self.cycles_done = k + 1
            if self.progress is not None and k % progress_every == 0:
                self._write_progress()
            self.loop_wall_s = time.monotonic() - t_loop0
        self._write_progress()

    def _prepare(self, controller: Controller, stop: threading.Event) -> _LoopState:
        """Everything the loop needs, once: the control cycle, the sample, the first RPDOs, the
        bus to the loop alone, realtime settings and the machine's baseline; the clock started."""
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
        hb_every = self.plan.heartbeat_every
        s = _LoopState(
            cycle=cycle,
            clock=clock,
            realtime=realtime,
            wall_stamps=type(self.bus).__name__ in WALL_CLOCK_BUSES,
            # a TPDO's wait: a deadline inside the period (realtime), or the watchdog (lockstep)
            window=self.tpdo_deadline * self.period if realtime else self.watchdog_s,
            hb_every=hb_every,
            hb_phase=hb_every // 2,  # half a period off the nodes' boot-time phase
            expected=len(self._drive_of) + len(self._encoder_of),
            act=act,
            pas=pas,
            spans=[span for _, span in self.encoder_units],
            nm_pm=nm_pm,
            limits=[s.max_torque_permille for s in self.scaling],
            enable_cw=COMMAND_CONTROLWORD[Command.ENABLE_OPERATION],
            counts=np.zeros(n),
            tpm=np.zeros(len(act)),
            states=[0] * len(act),
            enc_raw=[None] * len(pas),
            enc_turns=[0] * len(pas),
            permille=[0] * len(act),
            seen=set(),
        )
        s.ideal = clock.start()
        return s

    def _read(self, s: _LoopState, k: int, stop: threading.Event) -> None:
        """Cycle ``k``'s SYNC out, then its TPDOs into the sample (``s.counts``, ``s.tpm``,
        ``s.states``); sets ``s.t_sync``, ``s.t_last`` (the last TPDO in) and ``s.got``."""
        bus, watch = self.bus, self._watch
        realtime, wall_stamps = s.realtime, s.wall_stamps
        # a TPDO of an earlier cycle that came after its deadline must not pass for this one:
        # what is queued is drained before the wait for the deadline (the own frames' echoes
        # among it would otherwise count in the SYNC's lateness: 20 µs at the median). What
        # comes during the wait is told by its receive stamp where the bus stamps with the
        # host's wall clock (below); on other buses (a PCAN or Kvaser adapter stamps with its
        # own clock) it is drained after the wait, at the cost of a read in the SYNC's time.
        # In lockstep nothing is late (every TPDO is awaited): what is queued, the echoes of
        # the own frames mostly, is read while the TPDOs are awaited, not before the SYNC.
        if realtime:
            while (late := bus.recv(timeout=0.0)) is not None:
                watch(late)
            if k > 0:
                s.ideal = s.clock.wait_next()
                if not wall_stamps:
                    while (late := bus.recv(timeout=0.0)) is not None:
                        watch(late)
        t_sync_wall = time.time()
        t_sync = time.monotonic()
        self._send_sync(k % s.hb_every == s.hb_phase)
        drive_of, encoder_of = self._drive_of, self._encoder_of
        drives, encoders = self.drives, self.encoders
        counts, tpm, states = s.counts, s.tpm, s.states
        act, pas, spans = s.act, s.pas, s.spans
        enc_raw, enc_turns = s.enc_raw, s.enc_turns
        expected, poll_s = s.expected, self.poll_s
        seen = s.seen
        seen.clear()
        got = 0
        t_last = t_sync
        limit = t_sync + s.window
        while got < expected:
            remaining = limit - time.monotonic()
            if remaining <= 0 or stop.is_set():
                break
            msg = recv_polling(bus, min(remaining, 0.05), poll_s)
            if msg is None:
                continue
            cob = msg.arbitration_id
            if msg.is_extended_id or cob in seen:
                continue
            if wall_stamps and msg.timestamp < t_sync_wall:  # sent before this SYNC
                watch(msg)  # an EMCY among them is still logged
                continue
            i = drive_of.get(cob)
            if i is not None:
                fb: Feedback = drives[i].decode_tpdo(msg)
                j = act[i]
                counts[j] = fb.position_actual if fb.position_actual is not None else counts[j]
                tpm[i] = fb.torque_actual if fb.torque_actual is not None else tpm[i]
                states[i] = fb.statusword or 0
            else:
                e = encoder_of.get(cob)
                if e is None:
                    watch(msg)  # heartbeats and the rest pass; an EMCY is logged
                    continue
                raw = int(encoders[e].decode_tpdo(msg).position_value or 0)
                turns = enc_turns[e] = _unwrap(raw, enc_raw[e], enc_turns[e], spans[e])
                enc_raw[e] = raw
                counts[pas[e]] = raw + turns
            seen.add(cob)
            got += 1
            t_last = time.monotonic()
        s.t_sync, s.t_last, s.got = t_sync, t_last, got

    def _update(self, s: _LoopState, k: int) -> CycleOutput:
        """The state checks, then one step of the control cycle on the sample.

        Raises
        ------
        BusTimeoutError
            Lockstep: a TPDO did not come within the watchdog.
        ProtocolError
            A drive reports FAULT.
        """
        if s.got < s.expected and not s.realtime:
            missing = sorted((self._drive_of.keys() | self._encoder_of.keys()) - s.seen)
            raise BusTimeoutError(
                f"cycle {k}: no TPDO from COB-ID(s) {', '.join(hex(c) for c in missing)} "
                f"within the {self.watchdog_s} s lockstep watchdog"
            )
        for i, sw in enumerate(s.states):
            if is_fault(sw):
                raise ProtocolError(
                    f"cycle {k}: drive node {self.ids.drives[i]} reports FAULT "
                    f"(statusword 0x{sw:04X})"
                )
        t_sync, prev_sync = s.t_sync, s.prev_sync
        dt = t_sync - prev_sync if s.realtime and prev_sync is not None else self.period
        s.prev_sync = t_sync
        counts = s.counts if s.got == s.expected else None
        return s.cycle.step(k * self.period, counts, s.tpm, dt)

    def _write(self, s: _LoopState, out: CycleOutput) -> float:
        """The cycle's RPDOs: each torque command (N·m) quantised to per mille of the drive's
        rated torque and clamped to its 0x6072; returns when the last was sent (monotonic s)."""
        torque, nm_pm, limits, permille = out.torque, s.nm_pm, s.limits, s.permille
        for i in range(len(permille)):
            pm = round(torque[i] / nm_pm[i])
            permille[i] = max(-limits[i], min(limits[i], pm))
        self._send_rpdos(s.enable_cw, permille)
        return time.monotonic()

    def _record(self, s: _LoopState, k: int, out: CycleOutput, t_rpdo: float) -> None:
        """Append cycle ``k`` to the records."""
        rec = self.records
        t_sync, ideal, realtime = s.t_sync, s.ideal, s.realtime
        rec.t.append(k * self.period)
        # the cycle's estimates are arrays of their own each cycle: kept as they are; the
        # command is copied (a user's law may hand back an array it keeps)
        rec.position.append(out.position)
        rec.velocity.append(out.velocity)
        rec.velocity_fd.append(out.velocity_fd)
        rec.torque_cmd.append(np.array(out.torque, dtype=float))
        rec.torque_meas.append(out.measured_torque)
        rec.states.append(list(s.states))
        rec.sync_lateness_us.append((t_sync - ideal) * 1e6 if realtime else 0.0)
        rec.tpdo_latency_us.append((s.t_last - t_sync) * 1e6)
        rec.compute_us.append(out.compute_s * 1e6)
        rec.rpdo_latency_us.append((t_rpdo - t_sync) * 1e6)
        rec.deadline_miss.append(realtime and t_rpdo > ideal + self.period)
        rec.missing.append(s.expected - s.got)

    # -- the pieces the loop and the safe stop share ------------------------------------------
    def _send_sync(self, heartbeat: bool) -> None:
        """SYNC, then the master's heartbeat where ``heartbeat``."""
        self.bus.send(SYNC)
        if heartbeat:
            self.bus.send(self._heartbeat)

    def _send_rpdos(self, controlword: int, permille: list[int]) -> None:
        """Every drive's RPDOs: ``controlword`` and its target torque (per mille of 0x6076)."""
        send = self.bus.send
        for c, pm in zip(self.drives, permille, strict=True):
            send(c.encode_rpdo(Setpoint(controlword=controlword, target_torque=pm)))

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
        """Log an EMCY with an error code (code 0 is "error reset or no error")."""
        if len(msg.data) >= 3 and (nid := node_of_emcy(msg.arbitration_id)) is not None:
            code = int.from_bytes(bytes(msg.data[:2]), "little")
            if code:
                log.warning("EMCY from node %d: code 0x%04X", nid, code)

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
                self.bus.send(nmt_message(NmtCommand.STOP, ALL_NODES))
            except (can.CanError, OSError) as err:
                log.warning("NMT stop: %s", err)
            if self.network.notifier is not None:
                self.network.notifier.stop(1.0)
                self.network.notifier = None

    def _cyclic_command(self, controlword: int, timeout_s: float, *, until_stopped: bool) -> None:
        """``controlword`` to every drive, a SYNC cycle at a time, until ``timeout_s`` has passed
        or (``until_stopped``) every drive reports its stop done."""
        drive_of, encoder_of = self._drive_of, self._encoder_of
        done = [False] * len(self.drives)
        zero = [0] * len(self.drives)
        cycles = max(1, math.ceil(timeout_s / self.period))
        silent = 0
        hb_every = self.plan.heartbeat_every
        for k in range(cycles):
            # a cycle as in the loop: SYNC, the TPDOs, then the RPDOs (one set per SYNC cycle);
            # the drives still watch the master's heartbeat
            self._send_sync(k % hb_every == 0)
            wait = self.period if self.mode == "realtime" else (0.2 if silent == 0 else 0.05)
            t_end = time.monotonic() + wait
            seen = 0
            others = 0  # the encoders' TPDOs: waited for too, so the next SYNC never races them
            while (seen < len(drive_of) or others < len(encoder_of)) and time.monotonic() < t_end:
                msg = self.bus.recv(timeout=max(0.0, t_end - time.monotonic()))
                if msg is not None and msg.arbitration_id in encoder_of:
                    others += 1
                if msg is None or msg.arbitration_id not in drive_of:
                    continue
                seen += 1
                i = drive_of[msg.arbitration_id]
                fb = self.drives[i].decode_tpdo(msg)
                done[i] = fb.state in _STOPPED or quick_stop_done(fb.statusword or 0)
            self._send_rpdos(controlword, zero)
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
        if self.controller is not None:  # what the law followed, at the cycles it ran
            LawReference.of(self.controller, np.array(r.t)).save(reference_path(path))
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
