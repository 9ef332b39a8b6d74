"""The fixed-rate controller process: CANopen master, SYNC producer, control loop.

Start-up (the same against a physical CiA 402 drive; nothing of the emulator is assumed): first the
comparison of the nodes found on the bus with the scenario (:mod:`hil.processes.drive_check`: node
ids, device types, identity, scaling, gear ratio, clock mode; a mismatch refuses the run before
anything is configured; optional objects a drive lacks are taken from the scenario and reported);
then for every node, NMT reset communication and boot-up, device type and identity (0x1000,
0x1018), PDO mappings written over SDO by the standard procedure, heartbeat producer and consumer,
SYNC period, mode of operation (CST), the drives' scaling read back (0x6075, 0x6076, 0x6072,
0x608F, 0x6091; CiA 406 0x6001, 0x6002), NMT start, and each drive walked to OPERATION ENABLED.
What each node is configured with (node ids, PDO mappings, heartbeat periods, SYNC window) is the
run's bus plan (:mod:`hil.processes.bus_plan`), which the emulator and ``hil check`` share. Then
the cyclic loop, one cycle as four named steps (after ros2_control's read / update / write)::

    _read     SYNC (and the master's heartbeat when due) -> the cycle's TPDOs into the sample
              (position counts, torques, statuswords); stale frames told apart, EMCYs logged
    _update   the watch over every node (:class:`drives.watch.NodeWatch`: NMT state and
              heartbeats, EMCYs, statuswords, TPDOs missing for more than ``[control]
              max_missing_cycles``, boot-ups, duplicate ids), then ControlCycle.step:
              estimator -> control law
    _write    the RPDOs: the torque commands quantised to per mille, clamped to 0x6072
    _record   the cycle's records

The steps share one :class:`_LoopState`, built once before the loop: the per-cycle constants and
the sample arrays the TPDOs are decoded into, in place.

``realtime``: SYNC on absolute deadlines of the monotonic clock; TPDOs are awaited until a deadline
inside the period (``tpdo_deadline`` of it), a missing one is counted and the estimator predicts
through the cycle. ``lockstep``: no sleeping; a cycle's frames are read up to the emulator's
end-of-cycle frame (:mod:`hil.transport.end_of_cycle`; a watchdog of seconds where none comes),
the frames it says follow it are late (missing from the cycle, as in realtime), so results do
not depend on the machine's load; the master's heartbeat runs on simulated time.

Per cycle it records, on the monotonic clock: ``sync_lateness_us`` (the SYNC send call against the
ideal schedule), ``tpdo_latency_us`` (SYNC sent to the cycle's last TPDO received), ``compute_us``,
``rpdo_latency_us`` (SYNC sent to the last RPDO sent), deadline misses (RPDOs not sent before the
next SYNC is due) and missing frames.

An incident (see :mod:`drives.watch`) is written at once into the events file
(:func:`hil.results.rundir.events_path`: ``incidents.json``, with every EMCY, the nodes' state
changes and the malformed frames) and, by ``[control] on_fault``: ``"stop"`` ends the loop in the
cycle of detection (that cycle's RPDOs carry quick stop and zero torque, then the safe stop
below) and the run fails with the incident; ``"continue"`` goes on (a node whose TPDOs are lost
is no longer awaited in lockstep); ``"recover"`` goes on and brings the node back (:meth:`_recover`,
:meth:`_reconfigure_due`): a drive in FAULT is reset over its RPDO (rising edge of controlword bit
7, at most every :data:`RECOVERY_RETRY_S`) and walked back to OPERATION ENABLED one command per
SYNC, its torque command zero meanwhile; a node PRE-OPERATIONAL without a boot-up (out of bus off)
is started again (NMT start, at most every :data:`RECOVERY_RETRY_S`); a node that sent a boot-up
(a reboot, a crash it came back from) is configured again between two cycles by the start-up's
own code (:meth:`drives.client.NodeClient.configure`, by SDO, no SYNC meanwhile: no simulated
time in lockstep), then enabled likewise; once it is back its incidents get their ``recovered``
entries and the law is reset on the cycle's states. Nothing of it knows a fault plan: the same
against physical drives. A TPDO of the wrong length is counted and ignored.

On any exit (end, SIGINT/SIGTERM, an error) the drives are brought to a safe state through the
cyclic path (quick stop until the drive reports the stop done, then disable voltage), then NMT stop
is broadcast, and the records are written.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, Literal

import can
import canopen
import numpy as np

from controllers.base import Controller, JointStates, PlantInfo
from controllers.build import build_controller, build_estimator
from controllers.cycle import ControlCycle, CycleOutput
from drives.cia402 import (
    COMMAND_CONTROLWORD,
    CW_FAULT_RESET,
    Cia402State,
    Command,
    quick_stop_done,
)
from drives.client import (
    DriveClient,
    DriveScaling,
    DuplicateNodeError,
    EncoderClient,
    Feedback,
    NodeClient,
    Setpoint,
    reenable_controlword,
)
from drives.nmt import ALL_NODES, NmtCommand, NmtState, heartbeat_message, nmt_message, sync_message
from drives.watch import Incident, NodeWatch
from hil.core.config import BusConfig, Variant
from hil.core.errors import BusTimeoutError, ControlError, HilError, ProtocolError
from hil.processes.bus_plan import BusPlan, NodeIds
from hil.processes.clock import (
    FixedRateClock,
    RealtimeSettings,
    freeze_collector,
    process_settings,
    realtime_settings,
    restore_settings,
)
from hil.processes.drive_check import Row, compare, expected_nodes, mismatches, refusal
from hil.results.background_writes import BackgroundWriter, replace_text, write_bytes_atomic
from hil.results.references import LawReference
from hil.results.rundir import (
    CompactedRows,
    RowsWriter,
    json_bytes,
    reference_path,
    rows_path,
    save_records,
)
from hil.transport.bus import LOCKSTEP_POLL_US, WALL_CLOCK_BUSES, recv_polling, send_burst
from hil.transport.end_of_cycle import is_end_of_cycle, late_count
from plant_emulator.build import build_plant
from plant_emulator.mechanisms.base import FloatArray
from plant_emulator.plant import CoupledPlant

__all__ = ["ControllerProcess"]

log = logging.getLogger("hil.control")

#: at most this many cycles of what the law follows are written before the loop ends (for a run
#: killed before its records are complete)
_PLANNED_REFERENCE_MAX = 1 << 20
#: the records go from lists into arrays every this many cycles where no rows file sets it
_COMPACT_EVERY = 1024

Mode = Literal["realtime", "lockstep"]
#: the progress file is rewritten at most this often (s of wall time; the supervisor reads it)
PROGRESS_EVERY_S = 0.25
#: ``on_fault = "recover"``: the least time between two fault resets of one drive, and between two
#: tries to reconfigure a node (s): a fault whose cause has not cleared is retried at this rate
RECOVERY_RETRY_S = 0.05
#: the statusword bits of OPERATION ENABLED (0x006F masked, CiA 402)
_ENABLED_MASK, _ENABLED_BITS = 0x006F, 0x0027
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
    nis: list[FloatArray] = field(default_factory=list)
    accel_bias: list[FloatArray] = field(default_factory=list)
    torque_cmd: list[FloatArray] = field(default_factory=list)
    torque_meas: list[FloatArray] = field(default_factory=list)
    states: list[list[int]] = field(default_factory=list)
    sync_lateness_us: list[float] = field(default_factory=list)
    tpdo_latency_us: list[float] = field(default_factory=list)
    compute_us: list[float] = field(default_factory=list)
    rpdo_latency_us: list[float] = field(default_factory=list)
    deadline_miss: list[bool] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)


@dataclass(slots=True)
class _Recovery:
    """One node's recovery (``on_fault = "recover"``), from its first incident until it is back."""

    #: index in the watch's incidents of the incident it began with
    first: int
    #: the node rebooted (a boot-up seen): its configuration is to be written again
    reconfigure: bool = False
    #: the controlword its RPDOs carry (drives)
    controlword: int = 0
    #: the cycle of the last fault reset edge, of the last try to reconfigure
    last_reset: int = -(1 << 40)
    last_try: int = -(1 << 40)
    resets: int = 0
    #: the cycle of the last NMT start sent to it (a node back in PRE-OPERATIONAL by itself)
    last_start: int = -(1 << 40)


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
    #: each joint's TPDO COB-IDs (a joint whose TPDOs did not all come is missing in the cycle),
    #: each drive's
    joint_cobs: list[tuple[int, frozenset[int]]]
    drive_cobs: list[frozenset[int]]
    #: joint index of each drive, of each encoder
    act: list[int]
    pas: list[int]
    #: each encoder's position range (0x6002, measuring units)
    spans: list[int]
    #: each drive's zero offset in increments (the bus file's, joint angle at position 0)
    zero: list[float]
    #: joint N·m per per mille of each drive (as Python floats), its 0x6072 (per mille)
    nm_pm: list[float]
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
    #: the controlword the cycle's RPDOs carry (quick stop once an incident stops the run)
    controlword: int = 0
    #: one controlword per drive instead, while a drive recovers (``on_fault = "recover"``)
    controlwords: list[int] | None = None
    #: the TPDO COB-IDs of nodes lost past the tolerance (lockstep waits no more for them)
    lost: frozenset[int] = frozenset()
    # the cycle now
    ideal: float = 0.0
    t_sync: float = 0.0
    t_last: float = 0.0
    #: lockstep: the next cycle's SYNC went with this cycle's RPDOs, at (wall, monotonic) s
    synced: tuple[float, float] | None = None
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
    events : Path, optional
        Where the watch's events go as they happen (``incidents.json`` of the run directory).
    sdo_timeout_s : float, optional
        canopen's wait for each SDO answer (s; default its own, 0.3).
    bus_config : BusConfig, optional
        The bus file (identities, heartbeat period, reactions to a lost master, limits).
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
        events: Path | None = None,
        sdo_timeout_s: float | None = None,
        bus_config: BusConfig | None = None,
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
        self.design = build_plant(variant.design_plant) if design is None else design
        mech = self.design.mechanism
        if len(nodes.drives) != len(mech.actuated) or len(nodes.encoders) != len(mech.passive):
            raise HilError(
                f"node ids {nodes} do not match the plant: {len(mech.actuated)} drives and "
                f"{len(mech.passive)} encoders"
            )
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.02
        #: what every node is configured with (PDO mappings, heartbeats, SYNC window)
        self.bus_config = BusConfig() if bus_config is None else bus_config
        joints = tuple(mech.joint_names[j] for j in (*mech.actuated, *mech.passive))
        self.plan = BusPlan(nodes, self.period, self.bus_config, joints)
        self.drives = [
            DriveClient(self.network, self.plan.drive_startup(k)) for k in range(len(nodes.drives))
        ]
        self.encoders = [
            EncoderClient(self.network, self.plan.encoder_startup(e))
            for e in range(len(nodes.encoders))
        ]
        if sdo_timeout_s is not None:  # canopen's SDO client: the wait for each answer (s)
            if not 0 < sdo_timeout_s <= 60:
                raise HilError(f"sdo_timeout_s (={sdo_timeout_s!r}) must be in (0, 60] s")
            for c in [*self.drives, *self.encoders]:
                c.node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        #: what the nodes must show at start-up (the comparison, hil.processes.drive_check)
        self.expected = expected_nodes(
            self.design,
            variant.plant.passive_encoder_cpr,
            mode,
            [self.plan.identity(i) for i in range(len(nodes.all))],
        )
        #: the comparison's rows, once it ran
        self.check_rows: list[Row] = []
        # TPDO COB-ID -> drive / encoder index: the TPDOs the clients configured (the loop and the
        # safe stop route by these alone)
        self._drive_of = {cob: k for k, c in enumerate(self.drives) for cob in c.tpdo_cob_ids}
        self._encoder_of = {cob: e for e, c in enumerate(self.encoders) for cob in c.tpdo_cob_ids}
        #: the per-cycle records: the loop appends to the lists of ``self._tail``, which go into
        #: arrays every ``_flush_every`` cycles (and to the rows file, where there is one)
        self._tail = _Records()
        self.records = CompactedRows(self._tail, self._tail_columns)
        # the records as they go (record_to): the rows file, how often
        self._rows: RowsWriter | None = None
        self._rows_path: Path | None = None
        self._flush_every = _COMPACT_EVERY
        #: the loop's file writes (progress, events, how it is scheduled), off its thread
        self._files = BackgroundWriter("controller files")
        #: where to write how the OS schedules the loop (at its first cycle), or None
        self.process_file: Path | None = None
        self._heartbeat = heartbeat_message(nodes.master, NmtState.OPERATIONAL)
        self.baseline_lateness_us: list[float] = []
        self.loop_wall_s = 0.0
        self.loop_started_at: float | None = None
        self.settings = RealtimeSettings()
        self.error: str | None = None
        self.cycles_done = 0
        self.scaling: list[DriveScaling] = []
        self.encoder_units: list[tuple[int, int]] = []
        self.controller: Controller | None = None  # the law, once built (for its reference)
        #: the watch over every node in the loop, and where its events go (written as they come)
        self.watch = NodeWatch(
            nodes.drives,
            nodes.encoders,
            self.plan.master_consumer_s,
            variant.control.max_missing_cycles,
            # a node catching up after a TPDO late past the next SYNC (a host's stall in
            # realtime, a delay of the lockstep wire model) also sends two in one cycle: a
            # duplicate id is two per cycle for longer than a node may be missing
            duplicate_cycles=variant.control.max_missing_cycles + 1,
        )
        self.on_fault = variant.control.on_fault
        self.events = events
        self._node_of = {
            cob: c.config.node_id for c in [*self.drives, *self.encoders] for cob in c.tpdo_cob_ids
        }
        self._size_of = {
            cob: c.tpdo_size(cob) for c in [*self.drives, *self.encoders] for cob in c.tpdo_cob_ids
        }
        self._new: list[Incident] = []  # the incidents of the cycle now
        self._k, self._t = 0, 0.0  # the cycle now and its control time (s)
        self._prev_sync_wall: float | None = None  # the previous SYNC's wall-clock stamp
        self._late: set[int] = set()  # nodes whose TPDO came after its deadline
        #: on_fault = "recover": the nodes recovering now, the drive index of each drive node
        self._recovering: dict[int, _Recovery] = {}
        self._drive_index = {c.config.node_id: i for i, c in enumerate(self.drives)}
        self._client_of: dict[int, NodeClient] = {
            c.config.node_id: c for c in [*self.drives, *self.encoders]
        }
        self._node_set = frozenset(self._client_of)
        self._enable_cw = COMMAND_CONTROLWORD[Command.ENABLE_OPERATION]
        self._retry_cycles = max(2, math.ceil(RECOVERY_RETRY_S / self.period - 1e-9))

    # -- start-up ---------------------------------------------------------------------------
    def check(self) -> list[Row]:
        """The dry run: the comparison of the nodes on the bus with the scenario
        (:func:`hil.processes.drive_check.compare`), nothing configured, nothing enabled."""
        self.network.connect()
        try:
            self.check_rows = compare(
                self.network, self.plan, self.drives, self.encoders, self.expected
            )
        finally:
            self.network.disconnect()
        return self.check_rows

    def start_up(self) -> None:
        """The comparison with the scenario (a mismatch refuses the run), then boot, configure
        and enable every node (SDO, with canopen's notifier running)."""
        self.network.connect()
        self.check_rows = rows = compare(
            self.network, self.plan, self.drives, self.encoders, self.expected
        )
        for r in rows:
            if r.status == "absent":
                log.warning("%s: taken from the scenario", r)
        if mismatches(rows):
            raise refusal(rows)
        for c in [*self.drives, *self.encoders]:
            try:
                c.start_up()
            except DuplicateNodeError as err:
                self.watch.at_start_up(err.node_id, "duplicate_id", str(err))
                raise
        self.scaling = [
            c.read_scaling(fallback=want.scaling)
            for c, want in zip(self.drives, self.expected.drives, strict=True)
        ]
        self._write_limits()
        self.encoder_units = [e.read_units() for e in self.encoders]
        etl = self.bus_config.enable_torque_limit
        self.first = [
            c.enable(
                torque_limit_permille=None
                if etl is None
                else max(1, math.floor(etl * s.max_torque_permille))
            )
            for c, s in zip(self.drives, self.scaling, strict=True)
        ]

    def _write_limits(self) -> None:
        """The bus file's limits, written through each drive's scaling and read back; the drive's
        max torque 0x6072 (what the loop clamps to) read again."""
        for k, c in enumerate(self.drives):
            limits = self.plan.drive_limits(k, self.scaling[k])
            if limits is None:
                continue
            c.write_limits(limits)
            log.info("node %d: limits written and read back: %s", c.config.node_id, limits)
            if limits.torque_permille is not None:
                self.scaling[k] = replace(
                    self.scaling[k], max_torque_permille=limits.torque_permille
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
            self._planned_reference()
            self._loop(controller, stop)
        except (HilError, can.CanError, OSError) as err:
            self.error = f"{type(err).__name__}: {err}"
            log.error("controller: %s", self.error)
            raise
        finally:
            try:
                self._safe_stop()
            finally:
                try:  # what the loop handed over, written (a full disk fails the run here)
                    self._files.close()
                finally:
                    self._write_events(now=True)
                    restore_settings(self.settings)

    def _loop(self, controller: Controller, stop: threading.Event) -> None:
        """The cyclic loop: :meth:`_read`, :meth:`_update`, :meth:`_write`, :meth:`_record`."""
        s = self._prepare(controller, stop)
        # the progress file after the first cycle, then about 4 times a second of the wall
        # clock, whatever the mode: the supervisor takes a controller whose progress stands
        # still for seconds of wall time for hung (a lockstep cycle may take far longer than
        # its period: a slow machine, a heavy plant)
        t_loop0 = time.monotonic()
        self.loop_started_at = time.time()
        next_progress = t_loop0
        for k in range(self.cycles):
            if stop.is_set():  # a SYNC sent with the RPDOs (lockstep) is left unread, as a
                break  # stop during a read leaves its cycle
            self._read(s, k, stop)
            if stop.is_set():
                break
            out = self._update(s, k)
            stopping = self._react(s)
            if stopping is not None:
                out = replace(out, torque=np.zeros(len(s.permille)))
            elif self._recovering:
                out = self._recover(s, k, out)
            # lockstep: the next SYNC goes with the RPDOs, so the emulator serves it while this
            # process records the cycle (once the RPDOs are out, the cycle's time belongs to
            # the next SYNC: same frames, in the same order, in one datagram on loopback);
            # not while a drive recovers (its configuration may be written between cycles)
            then_sync = (
                not s.realtime
                and stopping is None
                and not self._recovering
                and k + 1 < self.cycles
                and not stop.is_set()
            )
            t_rpdo = self._write(s, out, then_sync=then_sync, k=k)
            self._record(s, k, out, t_rpdo)
            self.cycles_done = k + 1
            if self._recovering:
                self._reconfigure_due(k)
            if self.watch.changed:
                self._write_events()
            if stopping is not None:
                self._write_progress()
                raise ProtocolError(f"incident: {stopping}")
            now = time.monotonic()
            self.loop_wall_s = now - t_loop0
            if now >= next_progress:
                self._write_progress()
                next_progress = now + PROGRESS_EVERY_S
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
        estimator = build_estimator(self.variant.estimator, res, self.period, self.design)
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
        else:
            self.settings = freeze_collector()
        clock = FixedRateClock(self.period)
        hb_every = self.plan.heartbeat_every
        s = _LoopState(
            cycle=cycle,
            clock=clock,
            realtime=realtime,
            wall_stamps=type(self.bus).__name__ in WALL_CLOCK_BUSES,  # a frame sent before a SYNC
            # is told by its stamp
            # a TPDO's wait: a deadline inside the period (realtime), or the watchdog (lockstep)
            window=self.tpdo_deadline * self.period if realtime else self.watchdog_s,
            hb_every=hb_every,
            hb_phase=hb_every // 2,  # half a period off the nodes' boot-time phase
            expected=len(self._drive_of) + len(self._encoder_of),
            joint_cobs=[(act[k], frozenset(c.tpdo_cob_ids)) for k, c in enumerate(self.drives)]
            + [(pas[e], frozenset(c.tpdo_cob_ids)) for e, c in enumerate(self.encoders)],
            drive_cobs=[frozenset(c.tpdo_cob_ids) for c in self.drives],
            act=act,
            pas=pas,
            spans=[span for _, span in self.encoder_units],
            zero=[self.plan.zero_offset(k) / res[j] for k, j in enumerate(act)],
            nm_pm=nm_pm.tolist(),
            limits=[s.max_torque_permille for s in self.scaling],
            enable_cw=COMMAND_CONTROLWORD[Command.ENABLE_OPERATION],
            counts=np.zeros(n),
            tpm=np.zeros(len(act)),
            states=[0] * len(act),
            enc_raw=[None] * len(pas),
            enc_turns=[0] * len(pas),
            permille=[0] * len(act),
            seen=set(),
            controlword=COMMAND_CONTROLWORD[Command.ENABLE_OPERATION],
        )
        self.watch.start(0.0)
        s.ideal = clock.start()
        return s

    def _read(self, s: _LoopState, k: int, stop: threading.Event) -> None:
        """Cycle ``k``'s SYNC out, then its TPDOs into the sample (``s.counts``, ``s.tpm``,
        ``s.states``); sets ``s.t_sync``, ``s.t_last`` (the last TPDO in) and ``s.got``. Every
        other frame goes to the watch (:meth:`_watch`)."""
        bus, watch = self.bus, self._watch
        realtime, wall_stamps = s.realtime, s.wall_stamps
        self._k, self._t = k, k * self.period
        new = self._new  # the cycle's incidents: from the frames drained before its SYNC on
        new.clear()
        seen = s.seen
        prev_wall = self._prev_sync_wall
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
                self._stale(late, seen, prev_wall)
            if k > 0:
                s.ideal = s.clock.wait_next()
                if not wall_stamps:
                    while (late := bus.recv(timeout=0.0)) is not None:
                        watch(late)
        prev_seen = set(seen)
        if s.synced is not None:  # lockstep: sent with the RPDOs of the cycle before
            (t_sync_wall, t_sync), s.synced = s.synced, None
        else:
            t_sync_wall = time.time()
            t_sync = time.monotonic()
            self._send_sync(k % s.hb_every == s.hb_phase)
        self._prev_sync_wall = t_sync_wall if wall_stamps else None
        drive_of, encoder_of = self._drive_of, self._encoder_of
        size_of, lost = self._size_of, s.lost
        drives, encoders = self.drives, self.encoders
        counts, tpm, states = s.counts, s.tpm, s.states
        act, pas, spans, zero = s.act, s.pas, s.spans, s.zero
        enc_raw, enc_turns = s.enc_raw, s.enc_turns
        # lockstep awaits the TPDOs of the nodes not lost (all of them, normally)
        expected, poll_s = s.expected - len(lost), self.poll_s
        stop_on_fault = self.on_fault == "stop"
        seen.clear()
        got = 0
        t_last = t_sync
        limit = t_sync + s.window
        while got < expected or not realtime:  # lockstep: to the end-of-cycle frame
            remaining = limit - time.monotonic()
            if remaining <= 0 or stop.is_set():
                break
            msg = recv_polling(bus, min(remaining, 0.05), poll_s)
            if msg is None:
                continue
            cob = msg.arbitration_id
            size = size_of.get(cob)
            if size is None or msg.is_extended_id:
                if not realtime and is_end_of_cycle(msg):
                    self._late_frames(late_count(msg), limit, stop)
                    break
                watch(msg)  # heartbeats, EMCYs and the rest
                if new and stop_on_fault:
                    break  # the safe stop begins in this cycle
                continue
            if len(msg.data) != size:  # a malformed TPDO: counted, ignored
                self.watch.malformed_frame(cob, msg.data, k, self._t)
                continue
            if wall_stamps and msg.timestamp < t_sync_wall:  # sent before this SYNC
                self._stale(msg, prev_seen, prev_wall)
                continue
            if cob in seen:  # twice in one cycle: two nodes with one id?
                self.watch.duplicate(self._node_of[cob], cob)
                continue
            i = drive_of.get(cob)
            if i is not None:
                fb: Feedback = drives[i].decode_tpdo(msg)
                j = act[i]
                pos = fb.position_actual
                counts[j] = pos + zero[i] if pos is not None else counts[j]
                tpm[i] = fb.torque_actual if fb.torque_actual is not None else tpm[i]
                states[i] = fb.statusword or 0
            else:
                e = encoder_of[cob]
                raw = int(encoders[e].decode_tpdo(msg).position_value or 0)
                turns = enc_turns[e] = _unwrap(raw, enc_raw[e], enc_turns[e], spans[e])
                enc_raw[e] = raw
                counts[pas[e]] = raw + turns
            seen.add(cob)
            if cob not in lost:
                got += 1
            t_last = time.monotonic()
        if lost and not realtime:  # nobody waits for a lost node: read what it sent anyway
            while (msg := bus.recv(timeout=0.0)) is not None:
                cob = msg.arbitration_id
                if cob in lost and len(msg.data) == size_of[cob] and not msg.is_extended_id:
                    self._late.add(self._node_of[cob])  # back: awaited from the next cycle
                else:
                    watch(msg)
        s.t_sync, s.t_last, s.got = t_sync, t_last, len(seen)

    def _late_frames(self, n: int, limit: float, stop: threading.Event) -> None:
        """Lockstep: the ``n`` frames after the end-of-cycle frame (:mod:`hil.transport.
        end_of_cycle`): they came after the cycle's deadline, before its next SYNC; a TPDO among
        them is missing from the cycle but tells the watch that its node is alive."""
        while n > 0 and not stop.is_set() and time.monotonic() < limit:
            msg = recv_polling(self.bus, min(limit - time.monotonic(), 0.05), self.poll_s)
            if msg is None:
                continue
            n -= 1
            size = self._size_of.get(msg.arbitration_id)
            if size is None or msg.is_extended_id:
                self._watch(msg)
            elif len(msg.data) != size:
                self.watch.malformed_frame(msg.arbitration_id, msg.data, self._k, self._t)
            else:
                self._late.add(self._node_of[msg.arbitration_id])

    def _stale(self, msg: can.Message, prev_seen: set[int], prev_wall: float | None) -> None:
        """A frame sent before this cycle's SYNC: a TPDO of the previous cycle that came a
        second time in it is a duplicate id (where the stamps tell the cycles apart); a late
        TPDO is skipped (its cycle's sample is missing), but tells the watch that its node is
        alive (a master running late does not lose its nodes); the rest goes to the watch."""
        cob = msg.arbitration_id
        size = self._size_of.get(cob)
        if size is None or msg.is_extended_id:
            self._watch(msg)
        elif len(msg.data) != size:
            self.watch.malformed_frame(cob, msg.data, self._k, self._t)
        elif cob in prev_seen and prev_wall is not None and msg.timestamp >= prev_wall:
            self.watch.duplicate(self._node_of[cob], cob)
        elif cob not in prev_seen:  # came after its deadline: late, but the node is alive
            self._late.add(self._node_of[cob])

    def _update(self, s: _LoopState, k: int) -> CycleOutput:
        """The watch's cycle (TPDOs that came, statuswords), then one step of the control
        cycle on the sample (a joint whose node's TPDOs did not all come is NaN in it: the
        estimator predicts that joint)."""
        node_of, seen = self._node_of, s.seen
        received = {node_of[c] for c in seen}
        late, self._late = self._late, set()
        drive_ids = self.ids.drives
        statuswords = {
            drive_ids[i]: sw for i, sw in enumerate(s.states) if drive_ids[i] in received
        }
        self._new += self.watch.cycle_end(k, self._t, received | late, statuswords)
        if self._new or s.lost:
            s.lost = frozenset(c for c, n in node_of.items() if self.watch.lost(n))
        t_sync, prev_sync = s.t_sync, s.prev_sync
        dt = t_sync - prev_sync if s.realtime and prev_sync is not None else self.period
        s.prev_sync = t_sync
        counts, tpm = s.counts, s.tpm
        if s.got != s.expected:
            counts, tpm = counts.copy(), tpm.copy()
            for j, cobs in s.joint_cobs:
                if not cobs <= seen:
                    counts[j] = math.nan
            for i, cobs in enumerate(s.drive_cobs):
                if not cobs <= seen:
                    tpm[i] = math.nan
        return s.cycle.step(k * self.period, counts, tpm, dt)

    def _react(self, s: _LoopState) -> Incident | None:
        """The cycle's incidents, logged; the one that stops the run (``on_fault = "stop"``:
        this cycle's RPDOs carry quick stop), else None."""
        if not self._new:
            return None
        for inc in self._new:
            log.error("%s", inc)
        if self.on_fault == "recover":
            self._begin_recovery()
            return None
        if self.on_fault != "stop":
            return None
        s.controlword = COMMAND_CONTROLWORD[Command.QUICK_STOP]
        return self._new[0]

    def _write(
        self, s: _LoopState, out: CycleOutput, *, then_sync: bool = False, k: int = 0
    ) -> float:
        """The cycle's RPDOs: each torque command (N·m) quantised to per mille of the drive's
        rated torque and clamped to its 0x6072; returns when the last was sent (monotonic s).
        ``then_sync`` (lockstep): cycle ``k + 1``'s SYNC (and the master's heartbeat, where it
        goes with it) right after them, in the same burst (``s.synced``)."""
        # as Python floats: the same IEEE quotient and the same rounding (half to even) as on
        # numpy scalars, at a fifth of the cost (3.0 -> 0.6 us for three drives, timeit)
        torque, nm_pm, limits, permille = (
            np.asarray(out.torque, dtype=float).tolist(),
            s.nm_pm,
            s.limits,
            s.permille,
        )
        for i in range(len(permille)):
            try:  # no check per drive per cycle: round() itself refuses NaN and inf
                pm = round(torque[i] / nm_pm[i])
            except (ValueError, OverflowError, ZeroDivisionError):  # run()'s finally stops
                # the drives (a zero N·m per per mille: numpy gave inf, which round() refused)
                raise ControlError(
                    f"cycle {self.cycles_done}: the law's torque command for drive "
                    f"{self.ids.drives[i]} is {torque[i]} (not finite): the loop diverged"
                ) from None
            permille[i] = max(-limits[i], min(limits[i], pm))
        then: list[can.Message] = []
        if then_sync:
            then = self._sync_frames((k + 1) % s.hb_every == s.hb_phase)
            s.synced = (time.time(), time.monotonic())
        if s.controlwords is None:
            self._send_rpdos(s.controlword, permille, then)
        else:
            self._send_rpdos_each(s.controlwords, permille, then)
        return time.monotonic()

    # -- on_fault = "recover" ------------------------------------------------------------------
    def _begin_recovery(self) -> None:
        """The cycle's incidents: a node not recovering yet begins its recovery with the first;
        a boot-up (a reboot, or a crashed node back) has its configuration written again. A
        duplicate id is not recovered (no master can tell two nodes apart)."""
        incidents = self.watch.incidents
        for inc in self._new:
            if inc.cause == "duplicate_id" or inc.node not in self._node_set:
                continue
            rec = self._recovering.get(inc.node)
            if rec is None:
                first = next(i for i in range(len(incidents) - 1, -1, -1) if incidents[i] is inc)
                rec = self._recovering[inc.node] = _Recovery(first, controlword=self._enable_cw)
            if inc.cause == "bootup":
                rec.reconfigure = True
                rec.controlword = COMMAND_CONTROLWORD[Command.DISABLE_VOLTAGE]

    def _recover(self, s: _LoopState, k: int, out: CycleOutput) -> CycleOutput:
        """The cycle of a loop with recovering nodes: each recovering drive's controlword walks it
        back to OPERATION ENABLED (a fault reset edge at most every :data:`RECOVERY_RETRY_S`) and
        its torque command is zero; a node back (NMT OPERATIONAL, its TPDOs in, a drive OPERATION
        ENABLED) ends its recovery: its incidents get their ``recovered`` entries and the law is
        reset on the cycle's states (the hook it had before its first cycle: no wound-up state
        kicks the drive), its torque from the next cycle on."""
        received = {self._node_of[c] for c in s.seen}
        controlwords = [s.controlword] * len(self.drives)
        torque = np.array(out.torque, dtype=float)
        back = []
        for node, rec in self._recovering.items():
            i = self._drive_index.get(node)
            sw = s.states[i] if i is not None else None
            if (
                not rec.reconfigure
                and self.watch.nmt_state(node) == NmtState.PRE_OPERATIONAL
                and k - rec.last_start >= self._retry_cycles
            ):
                # back in PRE-OPERATIONAL without a boot-up (its configuration kept: a recovery
                # from bus off, CiA 301): no PDO until the master starts it again
                self.bus.send(nmt_message(NmtCommand.START, node))
                rec.last_start = k
                log.info("node %d: PRE-OPERATIONAL without a boot-up: NMT start", node)
            if i is not None:
                if node in received and not rec.reconfigure:
                    allowed = k - rec.last_reset >= self._retry_cycles
                    cw = reenable_controlword(sw or 0, rec.controlword, reset_allowed=allowed)
                    if cw & CW_FAULT_RESET and not rec.controlword & CW_FAULT_RESET:
                        rec.last_reset, rec.resets = k, rec.resets + 1
                        log.info("node %d: fault reset (try %d)", node, rec.resets)
                    rec.controlword = cw
                controlwords[i] = rec.controlword
                torque[i] = 0.0
            if (
                node in received
                and not rec.reconfigure
                and self.watch.nmt_state(node) == NmtState.OPERATIONAL
                and (sw is None or sw & _ENABLED_MASK == _ENABLED_BITS)
            ):
                back.append(node)
        for node in back:
            rec = self._recovering.pop(node)
            done = self.watch.recovered_node(node, rec.first, k, self._t)
            log.warning(
                "node %d: recovered at t = %.6g s, %.6g s after its first incident",
                node,
                self._t,
                max(d["after_s"] for d in done),
            )
        if back and self.controller is not None:
            states = JointStates(
                self._t, out.position, out.velocity, out.measured_torque, out.accel_bias
            )
            self.controller.reset(states)
        s.controlwords = controlwords if self._recovering else None
        return replace(out, torque=torque)

    def _reconfigure_due(self, k: int) -> None:
        """Between two cycles: every rebooted node whose try is due has its start-up
        configuration written again (:meth:`drives.client.NodeClient.configure`: PDO mappings,
        heartbeat, SYNC period, the profile's objects, NMT start; a drive's limits again), by
        SDO with canopen's notifier running, no SYNC sent meanwhile: in lockstep it takes no
        simulated time, as the start-up. A try that fails is logged and tried again
        :data:`RECOVERY_RETRY_S` later."""
        due = [
            n
            for n, r in self._recovering.items()
            if r.reconfigure and k - r.last_try >= self._retry_cycles
        ]
        if not due:
            return
        network = self.network
        network.notifier = can.Notifier(self.bus, network.listeners, network.NOTIFIER_CYCLE)
        try:
            for node in due:
                rec = self._recovering[node]
                rec.last_try = k
                client = self._client_of[node]
                try:
                    client.configure()
                    i = self._drive_index.get(node)
                    if i is not None:
                        limits = self.plan.drive_limits(i, self.scaling[i])
                        if limits is not None:
                            self.drives[i].write_limits(limits)
                except (BusTimeoutError, ProtocolError, can.CanError) as err:
                    log.warning("node %d: reconfiguration failed: %s", node, err)
                    continue
                log.warning("node %d: reconfigured after its reboot, started", node)
                rec.reconfigure = False
                self.watch.confirmed(node, NmtState.OPERATIONAL, self._t)
        finally:
            network.notifier.stop(1.0)
            network.notifier = None

    def _send_rpdos_each(
        self, controlwords: list[int], permille: list[int], then: Sequence[can.Message] = ()
    ) -> None:
        """Every drive's RPDOs: its own controlword and its target torque (per mille); then
        the frames ``then``, in the same burst."""
        self._send_frames(
            [
                *(
                    c.encode_rpdo(Setpoint(controlword=cw, target_torque=pm))
                    for c, cw, pm in zip(self.drives, controlwords, permille, strict=True)
                ),
                *then,
            ]
        )

    def _send_frames(self, frames: list[can.Message]) -> None:
        """The frames the master has ready at once: in lockstep as one burst (one datagram on
        loopback, :func:`hil.transport.bus.send_burst`); in realtime one by one, so that what
        realtime measures is the transport's per frame, as a master's on a real bus."""
        if self.mode == "lockstep":
            send_burst(self.bus, frames)
            return
        send = self.bus.send
        for msg in frames:
            send(msg)

    def _record(self, s: _LoopState, k: int, out: CycleOutput, t_rpdo: float) -> None:
        """Append cycle ``k`` to the records."""
        rec = self._tail
        t_sync, ideal, realtime = s.t_sync, s.ideal, s.realtime
        rec.t.append(k * self.period)
        # the cycle's estimates are arrays of their own each cycle: kept as they are; the
        # command is copied (a user's law may hand back an array it keeps)
        rec.position.append(out.position)
        rec.velocity.append(out.velocity)
        rec.velocity_fd.append(out.velocity_fd)
        rec.nis.append(out.nis if out.nis is not None else np.full(len(out.velocity), np.nan))
        rec.accel_bias.append(
            out.accel_bias if out.accel_bias is not None else np.full(len(out.velocity), np.nan)
        )
        rec.torque_cmd.append(np.array(out.torque, dtype=float))
        rec.torque_meas.append(out.measured_torque)
        rec.states.append(list(s.states))
        rec.sync_lateness_us.append((t_sync - ideal) * 1e6 if realtime else 0.0)
        rec.tpdo_latency_us.append((s.t_last - t_sync) * 1e6)
        rec.compute_us.append(out.compute_s * 1e6)
        rec.rpdo_latency_us.append((t_rpdo - t_sync) * 1e6)
        rec.deadline_miss.append(realtime and t_rpdo > ideal + self.period)
        rec.missing.append(s.expected - s.got)
        if k % self._flush_every == 0:
            if k == 0 and self.process_file is not None:  # scheduled as the loop runs
                data = json_bytes(process_settings())
                self._files.submit(partial(write_bytes_atomic, self.process_file, data))
            self._flush_records()

    # -- the pieces the loop and the safe stop share ------------------------------------------
    def _sync_frames(self, heartbeat: bool) -> list[can.Message]:
        """SYNC, then the master's heartbeat where ``heartbeat``."""
        return [SYNC, self._heartbeat] if heartbeat else [SYNC]

    def _send_sync(self, heartbeat: bool) -> None:
        """SYNC, then the master's heartbeat where ``heartbeat``."""
        self._send_frames(self._sync_frames(heartbeat))

    def _send_rpdos(
        self, controlword: int, permille: list[int], then: Sequence[can.Message] = ()
    ) -> None:
        """Every drive's RPDOs: ``controlword`` and its target torque (per mille of 0x6076);
        then the frames ``then``, in the same burst."""
        self._send_frames(
            [
                *(
                    c.encode_rpdo(Setpoint(controlword=controlword, target_torque=pm))
                    for c, pm in zip(self.drives, permille, strict=True)
                ),
                *then,
            ]
        )

    def _write_progress(self) -> None:
        """``cycles_done cycles_planned`` into the progress file (for the supervisor's bar), by
        the files' thread (:mod:`hil.results.background_writes`)."""
        if self.progress is not None:
            text = f"{self.cycles_done} {self.cycles}\n"
            self._files.submit(partial(replace_text, self.progress, text))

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
        """A frame that is no TPDO of the cycle, to the watch (EMCYs, heartbeats, boot-ups)."""
        if not msg.is_extended_id and not msg.is_remote_frame:
            self._new += self.watch.frame(msg.arbitration_id, msg.data, self._k, self._t)

    def _write_events(self, *, now: bool = False) -> None:
        """The watch's events into the events file (atomically: a crash leaves the last), by the
        files' thread unless ``now``."""
        self.watch.changed = False
        if self.events is not None:
            data = json_bytes(self.watch.as_dict())
            if now:
                write_bytes_atomic(self.events, data)
            else:
                self._files.submit(partial(write_bytes_atomic, self.events, data))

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
    def record_to(self, path: Path) -> None:
        """Write the records as the loop goes: every 0.25 s of run time the new rows go to
        :func:`~hil.results.rundir.rows_path` of ``path`` (one batch, no per-cycle system
        call), so that a killed controller leaves all but the last 0.25 s of them; :meth:`write`
        writes the complete ``path`` at the end and removes the rows."""
        self._rows = RowsWriter(rows_path(path))
        self._rows_path = path
        self._flush_every = max(1, round(0.25 / self.period))

    def _planned_reference(self) -> None:
        """Before the loop, where the records are written as they go: what the law follows over
        the planned cycles (at most 2**20), for a run killed before :meth:`write` rewrites it
        for the cycles that ran."""
        if self._rows_path is not None and self.controller is not None:
            planned = np.arange(min(self.cycles, _PLANNED_REFERENCE_MAX)) * self.period
            LawReference.of(self.controller, planned).save(reference_path(self._rows_path))

    def _flush_records(self) -> None:
        """The rows recorded since the last flush into arrays, and to the rows file."""
        chunk = self.records.compact()
        if self._rows is not None and chunk is not None:
            self._rows.append(chunk)

    def _tail_columns(self, a: int, b: int) -> dict[str, np.ndarray]:
        """Rows ``a`` to ``b`` of the records' tail (:class:`~hil.results.rundir.CompactedRows`),
        as arrays."""
        r = self._tail
        n = self.design.n
        n_act = len(self.design.drives)

        def arr(v: list[Any], width: int) -> np.ndarray:
            return np.array(v[a:b], dtype=float) if b > a else np.zeros((0, width))

        return {
            "t": np.array(r.t[a:b], dtype=float),
            "position": arr(r.position, n),
            "velocity": arr(r.velocity, n),
            "velocity_fd": arr(r.velocity_fd, n),
            "nis": arr(r.nis, n),
            "accel_bias": arr(r.accel_bias, n),
            "torque_cmd": arr(r.torque_cmd, n_act),
            "torque_meas": arr(r.torque_meas, n_act),
            "statusword": np.array(r.states[a:b], dtype=int).reshape(-1, n_act),
            "sync_lateness_us": np.array(r.sync_lateness_us[a:b], dtype=float),
            "tpdo_latency_us": np.array(r.tpdo_latency_us[a:b], dtype=float),
            "compute_us": np.array(r.compute_us[a:b], dtype=float),
            "rpdo_latency_us": np.array(r.rpdo_latency_us[a:b], dtype=float),
            "deadline_miss": np.array(r.deadline_miss[a:b], dtype=bool),
            "missing": np.array(r.missing[a:b], dtype=int),
        }

    def write(self, path: Path) -> None:
        """Write the per-cycle records (``.npz``) and a summary (``.json`` beside it); the rows
        written as the loop went (:meth:`record_to`) are removed once the ``.npz`` is written."""
        with contextlib.suppress(OSError):  # the rows stay complete should the .npz not fit
            self._flush_records()
        columns: dict[str, Any] = self.records.columns()
        rows, self._rows = self._rows, None
        baseline = np.array(self.baseline_lateness_us)
        save_records(path, rows, **columns, baseline_lateness_us=baseline)
        if self.controller is not None:  # what the law followed, at the cycles it ran
            LawReference.of(self.controller, columns["t"]).save(reference_path(path))
        summary = {
            "mode": self.mode,
            "cycles": self.cycles_done,
            "cycles_planned": self.cycles,
            "period_s": self.period,
            "error": self.error,
            "loop_wall_s": self.loop_wall_s,
            "loop_started_at": self.loop_started_at,  # Unix time (s)
            "realtime_factor": (self.cycles_done * self.period / self.loop_wall_s)
            if self.loop_wall_s
            else None,
            "realtime_settings": self.settings.as_dict(),
            "scaling": [vars(s) for s in self.scaling],
            "start_up_check": [vars(r) for r in self.check_rows],
            "nodes": vars(self.ids),
        }
        path.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
