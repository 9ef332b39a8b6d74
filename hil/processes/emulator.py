"""The plant emulator process: every node of a plant on one bus, coupled by one integrator.

One process hosts the CiA 402 drives of the actuated joints (node ids 1..n_act in the order of
``mechanism.actuated``) and a CiA 406 encoder for each passive joint (the next ids). Frames are
read from the bus in one loop; the physics is advanced, the nodes are served, and nothing else
runs in between, so the order of events is that of the frames. Every frame queued at the socket
is served before the time-based services run, so a late wake-up of this process is never taken
for a late frame of the master.

Clocks
------
``lockstep``: simulated time, in whole periods. Each SYNC first advances the physics by exactly one
period, then sets the nodes' clock to the new time and runs their services (heartbeats, timeouts,
event timers), then delivers the SYNC; no wall clock is read, so the same frames in give the same
frames out. Simulated time advances with every SYNC, also before the plant is released, so the
heartbeats and timeouts of a SYNC-driven start-up run too. Only when the master has gone silent
(no SYNC for ``sync_watchdog_s`` of wall time while a drive's power stage is on) does simulated
time run on by itself, one period per step, never ahead of the wall time since the last SYNC:
the drives then see the SYNC (and the master's heartbeat) stop, take their configured reactions
(0x1029, 0x6007, 0x605E) at the configured simulated times, and brake; the run stops again once no
power stage is on, or goes back to lockstep at the next SYNC.
``realtime``: the monotonic clock. Before a SYNC is served the physics is integrated up to its
arrival, so the SYNC samples the plant as it is at that instant; before any other frame, when
more than ``plant.max_step`` has passed since the last integration (an RPDO acts at the next SYNC
anyway; an SDO write or an event-driven RPDO takes effect within ``max_step``: a step per frame
would cost the loop more than the physics itself). The nodes' services and the physics run every
millisecond in between.

In both, the plant is held at its initial position until every drive is in OPERATION ENABLED; the
first SYNC after that is t = 0 (as a real rig is held by a fixture until its drives hold it). A
master that resets the nodes after that (NMT reset node or communication: a new master, or the
same one again) has the plant held again at its initial state, and the truth rows start again
from t = 0; the lost-master watchdog waits for that master's first SYNC.
While held, the drives see it at rest (velocity and torque 0, so a stop completes at once); the
scenario's initial velocity is the state at t = 0.

Between SYNCs the drives apply their :class:`~drives.process_image.DriveCommand`: CST torques as
they are, CSV/CSP through the drive's own loops (:mod:`plant_emulator.drive_loops`, tuned to the
inertia each drive sees at the initial pose), evaluated at every physics sub-step, braking ramps
likewise; a drive whose power stage is off applies nothing.

A fault plan (``[[faults]]``, ``--faults``; :mod:`hil.processes.faults`) acts here and nowhere
else: at each SYNC after the release, before the nodes serve it, its faults start and end (a drive
fault through the drive's 0x2001 path, encoder faults in what the nodes sample, a reboot, a crash:
the node then neither hears, sends nor ticks; a bus-off node likewise), and a load torque enters
every integrated interval that starts in its window; the wire faults lose (drop), corrupt and
delay frames to and from the nodes. Without a plan the hooks cost an attribute test per SYNC.

Lockstep timing (:mod:`hil.processes.lockstep_wire`): each SYNC's burst (the frames of the
services due at its time, then the nodes' answers) goes out in the order and the cycle the wire
model gives (arrival = send time + wire time at the bus file's bitrate + injected delay; after the
master's TPDO deadline: late), ended by the end-of-cycle frame
(:mod:`hil.transport.end_of_cycle`) with the late frames after it; the master's RPDOs leave
``[control] compute_us`` (plus the plan's ``overrun`` of the cycle) after its read, and one that
arrives after the next SYNC is heard after that SYNC has been served (it governs one SYNC later).

Ground truth (true q, q̇, currents, joint torques) never goes on the bus: it is written beside the
run (``truth.npz``) for scoring estimators and for recordings. It has one row per SYNC from t = 0
(row k: SYNC k after the release, as the controller's cycle k sees it), then, while a power stage
is on with no SYNC coming (lockstep: the watchdog runs time on; realtime: a drive has declared
the SYNC lost), one row per period with ``synced`` False, so that the drives' reaction to a lost
master is on record. Row k holds the state at its sample time, the
joint torques that acted over the period before it, and ``powered``: which power stages are on
for the period after it. The frames of each cycle are kept (identifier and
data only) and, at the end, measured against the bus timing model: a warning names every cycle
that would not have fitted its period on a real wire.
"""

from __future__ import annotations

import array
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Literal, TypeVar

import can
import numpy as np

from drives.cia402 import Cia402State, OperationMode
from drives.cob_ids import NMT as NMT_COB_ID
from drives.cob_ids import SYNC as SYNC_COB_ID
from drives.device import Cia402Drive, Cia406Encoder
from drives.device.node import CanopenNode
from drives.emcy import ERR_MECHANISM_JAMMED
from drives.nmt import ALL_NODES, NmtCommand, sync_accepted
from drives.objects import CLOCK_MODE_INDEX, CLOCK_MODES
from drives.process_image import Actuals, DriveCommand, EncoderActuals
from hil.core.config import BusConfig, Variant
from hil.core.errors import ConfigError, SingularityError
from hil.core.faults import LOCKSTEP_ONLY_KINDS
from hil.processes.bus_plan import NodeIds
from hil.processes.clock import (
    RealtimeSettings,
    SimClock,
    freeze_collector,
    realtime_settings,
    restore_settings,
)
from hil.processes.drive_data import ENCODER_RANGE_REVS, drive_parameters, encoder_parameters
from hil.processes.faults import FaultInjector, frame_class
from hil.processes.lockstep_wire import LockstepWire
from hil.processes.pacing import PaceFlag
from hil.results.fault_log import write_fault_log
from hil.results.rundir import CompactedRows, RowsWriter, rows_path, save_records
from hil.transport.bus import LOCKSTEP_POLL_US, recv_polling, send_burst
from hil.transport.bus_load import CycleLoad, cycle_bits, cycle_load, wire_bits
from hil.transport.end_of_cycle import end_of_cycle
from plant_emulator.build import build_plant, initial_state
from plant_emulator.drive import IdealTorqueDrive, ServoDrive
from plant_emulator.drive_loops import (
    LoopGains,
    LoopState,
    brake_target,
    position_loop,
    tuned_gains,
    velocity_loop,
)
from plant_emulator.mechanisms.base import FloatArray

__all__ = [
    "ENCODER_RANGE_REVS",
    "SYNC_WATCHDOG_S",
    "Emulator",
    "drive_loop_gains",
]

log = logging.getLogger("hil.emulate")

Mode = Literal["realtime", "lockstep"]
_S = TypeVar("_S", Actuals, EncoderActuals)

#: the truth goes from lists into arrays every this many rows where no rows file sets it
_COMPACT_EVERY = 1024
#: the NMT commands with which a master starts: after the release, a new master
_RESETS = frozenset({int(NmtCommand.RESET_NODE), int(NmtCommand.RESET_COMMUNICATION)})
#: lockstep: wall seconds without a SYNC, a power stage on, before simulated time runs by itself
SYNC_WATCHDOG_S = 2.0
#: realtime: how often the nodes' time-based services run (s)
TICK_S = 1e-3
#: lockstep, at stop: the most simulated time run on for the drives' reaction to a lost master (s)
LOST_MASTER_LIMIT_S = 5.0


def drive_loop_gains(
    drive: ServoDrive | IdealTorqueDrive, joint_inertia: float, *, ideal_bandwidth: float = 100.0
) -> LoopGains:
    """The gains of a drive's own loops, as its auto-tuning would set them for its load.

    Parameters
    ----------
    drive : ServoDrive or IdealTorqueDrive
    joint_inertia : float
        Inertia of the mechanism at the drive's joint at the initial pose, ``M_jj(q0)`` (kg·m²).
    ideal_bandwidth : float
        Velocity-loop crossover of an ideal torque drive (rad/s), which has no current loop.

    Returns
    -------
    LoopGains
        Motor side: the inertia is ``J + M_jj / N²`` (kg·m²); a servo drive's velocity loop
        crosses over at a quarter of its current loop's pole ``(R_s + K_pi K_i) / L``.
    """
    if isinstance(drive, ServoDrive):
        m = drive.motor
        inertia = m.J + joint_inertia / drive.gear_ratio**2
        bandwidth = 0.25 * m.loop_resistance / m.L
    else:
        inertia = joint_inertia
        bandwidth = ideal_bandwidth
    return tuned_gains(inertia, bandwidth)


@dataclass
class _Truth:
    t: list[float] = field(default_factory=list)
    x: list[FloatArray] = field(default_factory=list)
    tau: list[FloatArray] = field(default_factory=list)
    synced: list[bool] = field(default_factory=list)
    powered: list[list[bool]] = field(default_factory=list)


class Emulator:
    """Host every node of a scenario variant's plant on ``bus``.

    Parameters
    ----------
    variant : Variant
        The scenario variant (plant, drives, rate).
    bus : can.BusABC
        The bus (the emulator does not receive its own frames).
    mode : {"realtime", "lockstep"}
    sync_watchdog_s : float
        Lockstep only: wall seconds without a SYNC, while a drive's power stage is on, after which
        the master is taken for gone and simulated time runs on by itself (see the module
        docstring).
    poll_us : float
        Lockstep only: how long a wait for the next frame polls the bus before it sleeps (µs;
        0 sleeps at once). Polling spares the wake-up latency of a sleeping process on every
        frame exchange (see :func:`hil.transport.bus.recv_polling`).
    bus_config : BusConfig, optional
        The bus file: the node ids (``[bus.nodes]``, the master's), each node's identity 0x1018,
        each drive's zero offset (its position 0 is at that joint angle, rad).

    Raises
    ------
    ConfigError
        Unknown mode, a watchdog that is not a positive number, or a plant the scenario cannot
        build.
    """

    def __init__(
        self,
        variant: Variant,
        bus: can.BusABC,
        mode: Mode = "lockstep",
        *,
        sync_watchdog_s: float = SYNC_WATCHDOG_S,
        poll_us: float = LOCKSTEP_POLL_US,
        bus_config: BusConfig | None = None,
    ) -> None:
        if mode not in ("realtime", "lockstep"):
            raise ConfigError(f"mode (={mode!r}) must be 'realtime' or 'lockstep'")
        if not (isinstance(sync_watchdog_s, (int, float)) and 0 < sync_watchdog_s < math.inf):
            raise ConfigError(f"sync_watchdog_s (={sync_watchdog_s!r}) must be a number > 0")
        self.variant = variant
        self.bus = bus
        self.mode: Mode = mode
        self.sync_watchdog_s = float(sync_watchdog_s)
        self.plant = build_plant(variant.plant)
        compiled = self.plant.warm_up()  # the compiled step loaded now, not in the first SYNC
        self.x = initial_state(self.plant, variant.plant)
        self.period = variant.control.period_s
        mech = self.plant.mechanism
        #: the node ids it hosts (the bus plan's, :mod:`hil.processes.bus_plan`)
        self.bus_config = BusConfig() if bus_config is None else bus_config
        self.ids = NodeIds.for_mechanism(
            self.bus_config, mech.joint_names, mech.actuated, mech.passive
        )
        self.sim = SimClock()
        self.now: Callable[[], float] = self.sim if mode == "lockstep" else time.monotonic
        self._t_phys = self.now()
        self.released = False
        self.t0: float | None = None
        #: SYNCs served since the release (the cycle of the next truth row)
        self.sync_count = 0
        #: the truth rows: appended to the lists of ``self._truth_tail``, which go into arrays
        #: every ``_flush_every`` rows (and to the rows file, where there is one)
        self._truth_tail = _Truth()
        self.truth = CompactedRows(self._truth_tail, self._truth_columns)
        # the truth as it goes (record_to): the rows file, how often
        self._rows: RowsWriter | None = None
        self._flush_every = _COMPACT_EVERY
        #: the frames of the cycle on the wire now (``(id, data, extended)``: its SYNC first),
        #: and of each cycle before it the frames and their wire bits (the bus load: no frame is
        #: kept past its cycle)
        self._cycle_frames: list[tuple[int, bytes, bool]] = []
        self._cycle_counts = array.array("q")
        self._cycle_bits = array.array("q")
        self._ticks = 0  # lockstep: periods of simulated time so far (node time = ticks·period)
        self._release_tick = 0
        self._last_sync_wall: float | None = None  # monotonic time of the last SYNC served
        self._free_ticks = 0  # lockstep: periods run by the watchdog since the last SYNC
        #: lockstep: simulated time is running by itself (the master went silent)
        self.free_running = False
        self._last_row = 0.0  # realtime: plant time of the last truth row
        #: wall seconds spent integrating, and the physics time they covered (s)
        self.physics_s = 0.0
        self.simulated_s = 0.0
        self._loops = [LoopState() for _ in self.plant.drives]
        inertia = np.diag(self.plant.mechanism.mass_matrix(self.x[: self.plant.n]))
        gains = [
            drive_loop_gains(d, float(inertia[j]))
            for d, j in zip(self.plant.drives, mech.actuated, strict=True)
        ]
        #: the fault plan's injector (None: no plan; :mod:`hil.processes.faults`)
        self.faults = self._fault_injector(variant)
        self.drives: list[Cia402Drive] = []
        # 0x2002: the clock the drives run on, for a master to refuse a partner on the other one
        clock_mode = next(code for code, name in CLOCK_MODES.items() if name == mode)
        for k, (nid, d) in enumerate(zip(self.ids.drives, self.plant.drives, strict=True)):
            self.drives.append(
                Cia402Drive(
                    nid,
                    clock=self.now,
                    send=self._node_send(nid),
                    sample=self._node_sample(nid, partial(self._sample_drive, k)),
                    parameters={
                        **drive_parameters(d),
                        CLOCK_MODE_INDEX: clock_mode,
                        **_identity(self.bus_config, mech.joint_names[mech.actuated[k]]),
                    },
                )
            )
        cpr = variant.plant.passive_encoder_cpr
        self.encoders = [
            Cia406Encoder(
                nid,
                clock=self.now,
                send=self._node_send(nid),
                sample=self._node_sample(nid, partial(self._sample_encoder, j, cpr)),
                parameters={
                    **encoder_parameters(cpr),
                    **_identity(self.bus_config, mech.joint_names[j]),
                },
            )
            for nid, j in zip(self.ids.encoders, mech.passive, strict=True)
        ]
        self.nodes = [*self.drives, *self.encoders]
        #: every node, up or down (self.nodes: those up, which hear and are ticked)
        self.all_nodes = list(self.nodes)
        if self.faults is not None:
            self.faults.attach(self.nodes)
        self._u = np.zeros(len(self.plant.drives))  # torque commands applied in the last sub-step
        #: why the mechanism jammed (its model reached a singularity), None while it moves
        self.jammed: str | None = None
        self._pre: tuple[Any, ...] | None = None
        #: lockstep: what each drive samples at the coming SYNC, computed with the period
        #: (:meth:`_precompute`): (the state, jammed, each drive's power stage, its Actuals)
        self._pre_actuals: tuple[Any, bool, list[bool], list[Actuals]] | None = None
        self._burst: list[can.Message] | None = None
        self._tau_of: FloatArray | None = None  # the state self._tau was computed for
        self._tau = np.zeros(len(self.plant.drives))
        self._tau_list: list[float] = self._tau.tolist()
        self.pipeline = True
        #: lockstep: the recorder's flag (:mod:`hil.processes.pacing`): while it says the
        #: recorder is behind the bus, a SYNC waits for it; how long in all, before how many
        self.pace: PaceFlag | None = None
        self.paced_s = 0.0
        self.paced_syncs = 0
        if not (isinstance(poll_us, (int, float)) and 0 <= poll_us <= 1e6):
            raise ConfigError(f"poll_us (={poll_us!r}) must be in [0, 1e6] µs")
        #: lockstep: poll for the master's next frame before sleeping
        #: (hil.transport.bus.recv_polling)
        self.poll_s = float(poll_us) * 1e-6
        self.settings = RealtimeSettings()
        # per drive, what sampling (_sample_drive) and commanding (_torque_cmd) need, as Python
        # numbers: the joint's index in the state, its velocity's, the gear ratio, rad per motor
        # increment, ...
        n = self.plant.n
        self._sampling: list[tuple[int, int, float, float, float, float, float]] = []
        self._commanding: list[tuple[int, int, float, float, float, LoopGains]] = []
        for k, (d, j) in enumerate(zip(self.plant.drives, mech.actuated, strict=True)):
            gear, rad = float(d.gear_ratio), float(_motor_rad_per_inc(d))
            gear_rated = float(d.gear_ratio * d.rated_torque)  # N·m at 1000 per mille, joint side
            self._sampling.append(
                (
                    j,
                    n + j,
                    gear,
                    rad,
                    float(d.motor.K_T) if isinstance(d, ServoDrive) else 0.0,
                    float(d.rated_current) if isinstance(d, ServoDrive) else 1.0,
                    gear_rated,
                )
            )
            # rated: motor side (N·m), as gear_rated / gear ratio
            self._commanding.append((j, n + j, gear, rad, gear_rated / d.gear_ratio, gains[k]))
        #: each drive's zero offset (rad, the bus file's): the joint angle at its position 0
        self._zero = [
            float(self.bus_config.zero_offset.get(mech.joint_names[j], 0.0)) for j in mech.actuated
        ]
        self._x_list_of: FloatArray | None = None
        self._x_list: list[float] = []
        #: a frame's bits on the wire (the cycles' bus load; the lockstep wire's timing)
        self._bits_of = _frame_bits(compiled)
        #: lockstep: the wire's timing (None in realtime; hil.processes.lockstep_wire)
        self._wire = (
            LockstepWire(
                period_s=self.period,
                bitrate=self.bus_config.bitrate,
                compute_s=variant.control.compute_us * 1e-6,
                delay_of=None if self.faults is None else self.faults.delay_s,
                retries_of=None if self.faults is None else self.faults.retries_of,
                bits_of=self._bits_of,
            )
            if mode == "lockstep"
            else None
        )

    # -- the fault plan (hil.processes.faults): hooks, no cost without a plan -------------------
    def _fault_injector(self, variant: Variant) -> FaultInjector | None:
        if not variant.faults:
            return None
        if self.mode == "realtime":  # no wire model in realtime: refused, not ignored
            wire_only = [f for f in variant.faults if f.kind in LOCKSTEP_ONLY_KINDS]
            if wire_only:
                raise ConfigError(
                    "; ".join(
                        f"{f.where}.kind: {f.kind!r} acts on the lockstep wire model only "
                        "(run with --mode lockstep)"
                        for f in wire_only
                    )
                )
        return FaultInjector(
            variant.faults,
            period_s=self.period,
            drive_ids=self.ids.drives,
            encoder_ids=self.ids.encoders,
            joint_names=self.plant.mechanism.joint_names,
            bitrate=self.bus_config.bitrate,
        )

    def _node_send(self, nid: int) -> Callable[[can.Message], None]:
        return self._send if self.faults is None else self.faults.sender(nid, self._send)

    def _node_sample(self, nid: int, sample: Callable[[], _S]) -> Callable[[], _S]:
        return sample if self.faults is None else self.faults.sampler(nid, sample)

    def _fault_cycle(self) -> None:
        """The plan at this cycle of the plant (a SYNC, or a period the watchdog runs)."""
        if self.faults is None or not self.released:
            return
        cycle = self.sync_count if not self.free_running else self._ticks - self._release_tick
        if self.faults.cycle(cycle, self.now()):
            self.nodes = [n for n in self.all_nodes if n.node_id not in self.faults.silent]

    def _external_torque(self, t_start: float) -> FloatArray | None:
        """The plan's load on the joints over an interval from ``t_start`` (node clock, s)."""
        if self.faults is None or not self.released or self.t0 is None:
            return None
        return self.faults.external_torque(t_start - self.t0)

    # -- the wire (lockstep timing, wire faults; hil.processes.lockstep_wire) --------------------
    def _hearing(self, msg: can.Message) -> list[CanopenNode]:
        """The nodes that hear the SYNC ``msg``: those up, but any a drop fault deafens."""
        if self.faults is None:
            return self.nodes
        return [n for n in self.nodes if not self.faults.lost_to(n.node_id, msg.arbitration_id)]

    def _wire_in(self, msg: can.Message) -> bool:
        """A frame from the master other than the SYNC: whether its node hears it now (a drop
        fault may lose it; lockstep: an RPDO that arrives after the next SYNC is heard after
        that SYNC, :meth:`LockstepWire.due`)."""
        if msg.is_extended_id:
            return True
        cob = msg.arbitration_id
        node = cob & 0x7F
        if self.faults is not None and self.faults.lost_to(node, cob):
            return False
        if self._wire is None or not self.released or frame_class(cob, from_node=False) != "rpdo":
            return True
        heard = self._wire.to_node(msg, node)
        if not heard and self.faults is not None:
            self.faults.rpdo_late()
        return heard

    def _wire_burst(self, burst: list[can.Message]) -> None:
        """A SYNC's burst onto the bus: realtime as it is; lockstep in the order and the cycle
        the wire model gives, with the end-of-cycle frame, then the RPDOs held for this SYNC."""
        send = self.bus.send
        if self._wire is None:
            for m in burst:
                send(m)
            return
        faults = self.faults
        missing = faults is not None and (faults.tpdo_lost > 0 or bool(faults.silent))
        extra_s = 0.0
        if faults is not None:
            self._wire.babble = faults.babbling()
            babbled = self._wire.babbled
            extra_s = faults.overrun_s()
        in_cycle, late = self._wire.burst(
            self.now(), burst, missing=missing, extra_compute_s=extra_s
        )
        if faults is not None and self._wire.babbled != babbled:
            faults.babbled(self._wire.babbled - babbled)
        # the burst in one datagram on loopback (lockstep only: realtime's frames go one by
        # one, as a drive's would, so that what realtime measures is the transport's per frame)
        send_burst(self.bus, [*in_cycle, end_of_cycle(len(late)), *late])
        for m in self._wire.due():
            for node in self.nodes:
                node.handle(m)

    # -- the plant, as the nodes see it ---------------------------------------------------------
    def _sample_drive(self, k: int) -> Actuals:
        pre = self._pre_actuals
        if (
            pre is not None
            and pre[0] is self.x
            and self.released
            and pre[1] == bool(self.jammed)
            and pre[2][k] == self.drives[k].command.enabled
        ):  # lockstep: sampled with the period, off the SYNC's critical path (same numbers)
            return pre[3][k]
        if not self.released:
            return self._actuals(k, self._state_list(), None, False, bool(self.jammed))
        on = self.drives[k].command.enabled
        tau = self._joint_torque_list() if on else None
        return self._actuals(k, self._state_list(), tau, True, bool(self.jammed))

    def _actuals(
        self, k: int, x: list[float], tau_list: list[float] | None, released: bool, jammed: bool
    ) -> Actuals:
        """Drive ``k``'s actuals at the state ``x`` (Python floats) with the joint torques
        ``tau_list`` (None: its power stage is off, no current), before the release (held by
        the fixture) or after it."""
        j, jd, gear, rad, motor_kt, rated_current, gear_rated = self._sampling[k]
        q = x[j]
        if not released:  # held by the fixture: at rest (the initial velocity is t = 0's)
            qd = tau = 0.0
        else:
            qd = x[jd]
            # a power stage that is off passes no current, even before the physics steps again
            tau = tau_list[k] if tau_list is not None else 0.0
        motor_q, motor_qd = gear * (q - self._zero[k]), gear * qd
        current = tau / (gear * motor_kt) if motor_kt else 0.0
        return Actuals(
            position_inc=math.floor(motor_q / rad + 1e-9),
            velocity_inc_s=round(motor_qd / rad),
            torque_permille=_clip16(round(tau / gear_rated * 1000)),
            current_permille=_clip16(round(current / rated_current * 1000)),
            fault_code=ERR_MECHANISM_JAMMED if jammed else 0,
        )

    def _state_list(self) -> list[float]:
        """The state as Python floats, converted once per state: the nodes' scalar arithmetic
        on numpy scalars cost several times more (same IEEE results)."""
        if self._x_list_of is not self.x:
            self._x_list = self.x.tolist()
            self._x_list_of = self.x
        return self._x_list

    def _joint_torque_list(self) -> list[float]:
        """:meth:`_joint_torques` as Python floats."""
        self._joint_torques()
        return self._tau_list

    def _joint_torques(self) -> FloatArray:
        """Every drive's joint torque at the current state, computed once per state (the nodes
        sample one after the other at each SYNC), with its Python floats."""
        if self._tau_of is not self.x:
            self._tau = self.plant.joint_torque(self.x, self._u)
            self._tau_list = self._tau.tolist()
            self._tau_of = self.x
        return self._tau

    def _sample_encoder(self, j: int, cpr: int) -> EncoderActuals:
        return EncoderActuals(
            position_inc=math.floor(self._state_list()[j] * cpr / (2 * math.pi) + 1e-9)
        )

    # -- drives -> physics ----------------------------------------------------------------------
    def _torque_cmd(self, x: FloatArray, loops: list[LoopState], dt: float = 0.0) -> FloatArray:
        """Joint torque command of every drive from its DriveCommand at state ``x`` (the drives'
        loops in ``loops`` advanced by ``dt``)."""
        out = np.zeros(len(self.drives))
        xs = x.tolist()  # Python floats: the same IEEE results as numpy scalars, and faster
        for k, node in enumerate(self.drives):
            cmd: DriveCommand = node.command
            if not cmd.enabled or not self.released:
                loops[k] = LoopState()
                continue
            j, jd, gear, rad, rated, g = self._commanding[k]
            tmax = cmd.max_torque_permille / 1000.0 * rated
            theta = gear * (xs[j] - self._zero[k])
            omega = gear * xs[jd]
            st = loops[k]
            if cmd.stopping:
                decel = cmd.deceleration_inc_s2 * rad
                tau_m = velocity_loop(brake_target(omega, st, decel, dt), omega, st, g, tmax, dt)
            elif cmd.mode == OperationMode.CYCLIC_SYNCHRONOUS_TORQUE:
                st.ramp = None
                tau_m = min(max(cmd.torque_permille / 1000.0 * rated, -tmax), tmax)
            elif cmd.mode == OperationMode.CYCLIC_SYNCHRONOUS_VELOCITY:
                st.ramp = None
                tau_m = velocity_loop(cmd.velocity_inc_s * rad, omega, st, g, tmax, dt)
            elif cmd.mode == OperationMode.CYCLIC_SYNCHRONOUS_POSITION:
                st.ramp = None
                w = position_loop(cmd.position_inc * rad, theta, g)
                tau_m = velocity_loop(w, omega, st, g, tmax, dt)
            else:
                tau_m = 0.0
            out[k] = gear * tau_m
        return out

    def _advance(
        self,
        x: FloatArray,
        loops: list[LoopState],
        dt_total: float,
        external: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray, str | None]:
        """The physics ``dt_total`` seconds on from ``x`` under the drives' commands as they
        are (and the fault plan's ``external`` joint torques, N·m): returns the new state, the
        last sub-step's torques (``loops`` is updated) and why the mechanism jammed in it, if it
        did (:meth:`_jammed_at`)."""
        steps = max(1, math.ceil(dt_total / self.plant.max_step - 1e-9))
        h = dt_total / steps
        u = self._u
        powered = [d.command.enabled for d in self.drives]
        for _ in range(steps):
            u = self._torque_cmd(x, loops, h)
            try:
                x = (
                    self.plant.step(x, u, h, powered)
                    if external is None
                    else self.plant.step(x, u, h, powered, external)
                )
            except SingularityError as err:
                return self._jammed_at(x), u, str(err)
        return x, u, None

    def _jammed_at(self, x: FloatArray) -> FloatArray:
        """The mechanism's model cannot go on from ``x`` (a singular configuration): it stops
        there, at rest, as a physical mechanism would at its end stop; :meth:`_jam` then faults
        every drive. A run ends in a drive fault, never in a crash of the emulator."""
        n = self.plant.n
        x = x.copy()
        x[n : 2 * n] = 0.0
        return x

    def _jam(self, why: str | None) -> None:
        """Every drive faults from now on (EMCY ``ERR_MECHANISM_JAMMED``, sampled with the
        actuals; it cannot be reset) if the period just adopted jammed the mechanism."""
        if why is None:
            return
        if self.jammed is None:
            log.warning(
                "mechanism jammed, every drive faults (EMCY 0x%04X): %s", ERR_MECHANISM_JAMMED, why
            )
        self.jammed = why

    def _integrate_to(self, t: float) -> None:
        """Advance the physics from its time to ``t`` (held at rest until released)."""
        dt_total = t - self._t_phys
        if dt_total <= 0:
            return
        self._t_phys = t
        if not self.released:
            return
        t_cpu = time.perf_counter()
        external = self._external_torque(t - dt_total)
        self.x, self._u, jam = self._advance(self.x, self._loops, dt_total, external)
        self._jam(jam)
        self.physics_s += time.perf_counter() - t_cpu
        self.simulated_s += dt_total

    @property
    def physics_load(self) -> float:
        """Wall time spent integrating per second of physics since the release (realtime needs
        well below 1: the same process serves the bus)."""
        return self.physics_s / self.simulated_s if self.simulated_s > 0 else 0.0

    def _precompute(self, t_next: float) -> None:
        """Lockstep: integrate the coming period now, while the controller computes.

        The drives' commands for the period from SYNC k to SYNC k+1 are fixed once SYNC k has
        been served (RPDOs received after it act from SYNC k+1), so the next period can be
        integrated at once. It is used at ``t_next`` only if every drive's command is still the
        one it was integrated with (an SDO write or a fault in between changes it: then the
        period is integrated again from the state at SYNC k), so the results are those of
        integrating at SYNC k+1, to the bit.
        """
        commands = tuple(d.command for d in self.drives)
        loops = [LoopState(st.integral, st.ramp) for st in self._loops]  # deepcopy costs 30 µs
        external = self._external_torque(self._t_phys)
        x, u, jam = self._advance(self.x, loops, t_next - self._t_phys, external)
        # and what the nodes sample of that state (:meth:`_state_list`, :meth:`_joint_torques`)
        tau = self.plant.joint_torque(x, u)
        x_list, tau_list = x.tolist(), tau.tolist()
        self._pre = (commands, t_next, x, u, loops, jam, (x_list, tau, tau_list))
        # and what each drive will sample of it (used where nothing changed by then)
        jammed = bool(self.jammed if jam is None else jam)  # as _jam(jam) will leave it
        on = [c.enabled for c in commands]
        try:
            actuals = [
                self._actuals(k, x_list, tau_list if on[k] else None, True, jammed)
                for k in range(len(on))
            ]
        except (ValueError, OverflowError):  # a state that is not finite: sampled (and said)
            self._pre_actuals = None  # at the SYNC that adopts it, as without the pipeline
        else:
            self._pre_actuals = (x, jammed, on, actuals)

    def _take_precomputed(self, t: float) -> bool:
        pre, self._pre = self._pre, None
        if pre is None or not self.released:
            return False
        commands, t_pre, x, u, loops, jam, (x_list, tau, tau_list) = pre
        if t_pre != t or commands != tuple(d.command for d in self.drives):
            return False
        self.simulated_s += t - self._t_phys
        self.x, self._u, self._loops, self._t_phys = x, u, loops, t
        self._x_list, self._x_list_of = x_list, x
        self._tau, self._tau_list, self._tau_of = tau, tau_list, x
        self._jam(jam)
        return True

    # -- bus ------------------------------------------------------------------------------------
    def _send(self, msg: can.Message) -> None:
        self._cycle_frames.append((msg.arbitration_id, bytes(msg.data), msg.is_extended_id))
        if self._burst is not None:
            self._burst.append(msg)
        else:
            self.bus.send(msg)

    def _tick_period(self) -> float:
        """Lockstep: advance simulated time by one period: physics, then the nodes' services."""
        self._ticks += 1
        t = self._ticks * self.period
        if not self._take_precomputed(t):
            self._integrate_to(t)
        self.sim.set(t)
        if self.free_running:
            self._fault_cycle()
        for node in self.nodes:
            node.tick(t)
        return t

    def _powered(self) -> bool:
        return any(d.command.enabled for d in self.drives)

    def _record(self, t: float, *, synced: bool) -> None:
        tr = self._truth_tail
        tr.t.append(t)
        tr.x.append(self.x.copy())
        tr.tau.append(self._joint_torques().copy())
        tr.synced.append(synced)
        tr.powered.append([d.command.enabled for d in self.drives])
        if len(tr.powered) >= self._flush_every:
            self._flush_truth()

    def record_to(self, path: Path) -> None:
        """Write the truth as it goes: every 0.25 s of run time the new rows go to
        :func:`~hil.results.rundir.rows_path` of ``path`` in one batch, so that a killed emulator
        leaves all but the last 0.25 s of them; :meth:`write_truth` writes the complete file
        and removes the rows."""
        self._rows = RowsWriter(rows_path(path))
        self._flush_every = max(1, round(0.25 / self.period))

    def _flush_truth(self) -> None:
        """The rows since the last flush into arrays, and to the rows file."""
        chunk = self.truth.compact()
        if self._rows is not None and chunk is not None:
            self._rows.append(chunk)

    def _truth_columns(self, a: int, b: int) -> dict[str, np.ndarray]:
        """Rows ``a`` to ``b`` of the truth's tail as arrays (the names of ``truth.npz``)."""
        n, tr = self.plant.n, self._truth_tail
        xs = np.array(tr.x[a:b]) if b > a else np.zeros((0, self.plant.n_state))
        return {
            "t": np.array(tr.t[a:b], dtype=float),
            "q": xs[:, :n],
            "qd": xs[:, n : 2 * n],
            "current": xs[:, 2 * n :],
            "tau": np.array(tr.tau[a:b]) if b > a else np.zeros((0, len(self.drives))),
            "synced": np.array(tr.synced[a:b], dtype=bool),
            "powered": np.array(tr.powered[a:b], dtype=bool).reshape(-1, len(self.drives)),
        }

    def _on_sync(self, msg: can.Message) -> None:
        if self.pace is not None and self.mode == "lockstep":  # before simulated time moves
            waited = self.pace.wait()
            if waited:
                self.paced_s += waited
                self.paced_syncs += 1
        if not sync_accepted(msg.data):  # the nodes reject it (EMCY 0x8240): time stands still
            self._cycle_frames.append((msg.arbitration_id, bytes(msg.data), msg.is_extended_id))
            for node in self.nodes:
                node.handle(msg)
            return
        # the nodes answer the SYNC in one burst, sent once all are done: the controller then
        # wakes once for the cycle's TPDOs instead of once per node (same frames, same order);
        # in lockstep the frames of the services due at the SYNC's time are in it too
        self._burst = []
        try:
            if self.mode == "lockstep":
                if self.free_running:
                    self.free_running = False
                    log.warning("SYNC again after the watchdog ran: back to lockstep")
                self._tick_period()
            else:
                self._integrate_to(self.now())
            self._last_sync_wall = time.monotonic()
            self._free_ticks = 0
            if not self.released and all(
                d.state == Cia402State.OPERATION_ENABLED for d in self.drives
            ):
                self.released = True
                self.t0 = self.now()
                self._release_tick = self._ticks
                self.sync_count = 0
                log.info("all drives enabled: t = 0 at this SYNC")
            closed = self._cycle_frames  # its bits are counted once the TPDOs are out
            self._cycle_frames = [(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)]
            self._fault_cycle()
            for node in self._hearing(msg):
                node.handle(msg)
        finally:
            burst, self._burst = self._burst, None
            self._wire_burst(burst)
        self._close_cycle(closed)
        if self.released:
            self._record(self._plant_time(), synced=True)
            self.sync_count += 1
            if self.mode == "lockstep" and self.pipeline:
                self._precompute((self._ticks + 1) * self.period)

    def _hold_again(self) -> None:
        """A master resets the nodes after the release: a new master (or the same one starting
        again). The plant is held again at its initial state until every drive is enabled (its
        first SYNC after that is t = 0 again, the truth rows start again from t = 0), and the
        lost-master watchdog waits for its first SYNC (the old master's last one says nothing
        of the new one's start-up)."""
        log.info(
            "NMT reset after the release: a new master; the plant is held again at its initial "
            "state until every drive is enabled"
        )
        self.released = False
        self.t0 = None
        self.sync_count = 0
        self.x = initial_state(self.plant, self.variant.plant)
        self._u = np.zeros(len(self.plant.drives))
        self._loops = [LoopState() for _ in self.plant.drives]
        self._pre = None
        self._tau_of = None
        self.jammed = None
        self._last_sync_wall = None
        self.free_running = False
        self._free_ticks = 0
        self._t_phys = self.now()

    def _plant_time(self) -> float:
        if self.mode == "lockstep":
            return (self._ticks - self._release_tick) * self.period
        assert self.t0 is not None
        self._last_row = self.now() - self.t0
        return self._last_row

    def serve(self, msg: can.Message) -> None:
        """Serve one received frame."""
        if msg.is_error_frame:
            return
        if msg.arbitration_id == SYNC_COB_ID and not msg.is_extended_id and not msg.is_remote_frame:
            self._on_sync(msg)
            return
        if (
            self.released
            and msg.arbitration_id == NMT_COB_ID
            and not msg.is_extended_id
            and len(msg.data) == 2
            and msg.data[0] in _RESETS
            and (msg.data[1] == ALL_NODES or msg.data[1] in self.ids.all)
        ):
            self._hold_again()
        if self.mode == "realtime":
            now = self.now()
            if now - self._t_phys >= self.plant.max_step:  # a step per frame would cost the loop
                self._integrate_to(now)
        self._cycle_frames.append((msg.arbitration_id, bytes(msg.data), msg.is_extended_id))
        if (self.faults is not None or self._wire is not None) and not self._wire_in(msg):
            return
        for node in self.nodes:
            node.handle(msg)

    def watchdog(self, wall: float, *, max_ticks: int = 100) -> bool:
        """Lockstep: run simulated time on while the master is silent and a drive is powered.

        Parameters
        ----------
        wall : float
            ``time.monotonic()`` now.
        max_ticks : int
            At most this many periods per call (the caller serves the bus in between).

        Returns
        -------
        bool
            Whether more periods are due now (call again without waiting).
        """
        if not self.released or self._last_sync_wall is None:
            return False
        elapsed = wall - self._last_sync_wall
        if not self.free_running:
            if elapsed < self.sync_watchdog_s or not self._powered():
                return False
            self.free_running = True
            log.warning(
                "no SYNC for %.3g s with a power stage on: simulated time runs on from the last "
                "SYNC (t = %.6g s) so the drives see the master gone",
                elapsed,
                self._plant_time(),
            )
        due = int(elapsed / self.period) - self._free_ticks
        for _ in range(min(due, max_ticks)):
            self._next_cycle()  # a period of its own on the wire, without a SYNC
            self._tick_period()
            self._free_ticks += 1
            self._record(self._plant_time(), synced=False)
            if not self._powered():
                self.free_running = False
                log.warning(
                    "every power stage off at t = %.6g s: simulated time stops until the next SYNC",
                    self._plant_time(),
                )
                return False
        return due > max_ticks

    def run_out_lost_master(self, limit_s: float = LOST_MASTER_LIMIT_S) -> int:
        """Lockstep, when the emulator is stopped with a power stage still on (the controller
        died, or was killed, without its safe stop): run simulated time on, a period at a time,
        as :meth:`watchdog` would once the master is seen gone, but at once, so that the drives'
        configured reaction to the lost master (0x1016, 0x1029, 0x6007, 0x605E) is emulated and
        recorded (truth rows with ``synced`` False) before the process ends.

        Parameters
        ----------
        limit_s : float
            At most this much simulated time (s) is run on.

        Returns
        -------
        int
            The periods run (0 in realtime, before the release, or with every power stage off).
        """
        if self.mode != "lockstep" or not self.released or not self._powered():
            return 0
        log.warning(
            "stopped with a power stage on and no SYNC since t = %.6g s: running simulated time "
            "on (at most %.3g s) for the drives' reaction to the lost master",
            self._plant_time(),
            limit_s,
        )
        self.free_running = True
        ticks = 0
        while self._powered() and ticks * self.period < limit_s:
            self._next_cycle()
            self._tick_period()
            self._free_ticks += 1
            ticks += 1
            self._record(self._plant_time(), synced=False)
        self.free_running = False
        log.warning(
            "lost master: %s at t = %.6g s",
            "power stages still on" if self._powered() else "every power stage off",
            self._plant_time(),
        )
        return ticks

    def _realtime_tick(self, now: float) -> None:
        self._integrate_to(now)
        powered = self._powered()
        for node in self.nodes:
            node.tick(now)
        if (
            powered
            and self.released
            and self.t0 is not None
            and any("com:sync" in d.active_errors for d in self.drives)
            and (now - self.t0 - self._last_row >= self.period or not self._powered())
        ):  # the drives declared the SYNC lost, a power stage was on: keep the truth of it,
            # one row a period and the row where the last power stage went off
            self._record(self._plant_time(), synced=False)

    def run(self, stop: threading.Event, *, on_ready: Callable[[], None] | None = None) -> None:
        """Serve the bus until ``stop`` is set."""
        for node in self.nodes:
            node.tick(self.now())  # boot-up messages
        if self.mode == "realtime":  # a real drive answers a SYNC within microseconds
            self.settings = realtime_settings(priority=49)
        else:
            self.settings = freeze_collector()
        try:
            if on_ready is not None:
                on_ready()
            lockstep = self.mode == "lockstep"
            last_tick = self.now()
            behind = False
            while not stop.is_set():
                if lockstep:
                    timeout = 0.0 if behind else 0.05
                else:  # wake for the next frame, or for the next tick of the services
                    timeout = max(0.0, last_tick + TICK_S - self.now())
                msg = recv_polling(self.bus, timeout, self.poll_s if lockstep else 0.0)
                while msg is not None:  # everything queued, before any time-based service
                    self.serve(msg)
                    msg = self.bus.recv(timeout=0.0)
                if lockstep:
                    behind = self.watchdog(time.monotonic())
                else:
                    now = self.now()
                    if now - last_tick >= TICK_S:
                        self._realtime_tick(now)
                        last_tick = now
        finally:  # undo realtime_settings or freeze_collector (SCHED_FIFO, the collector)
            restore_settings(self.settings)

    # -- results --------------------------------------------------------------------------------
    def bus_loads(self, bitrate: float = 1e6) -> list[CycleLoad]:
        """Modelled wire time of the frames of each SYNC cycle from the first SYNC on (then of
        each period the lockstep watchdog ran); what came before the first SYNC is start-up."""
        # the last cycle has no SYNC to close it (shutdown): left out, as in hil.transport.bus_load
        return [
            cycle_load(frames, bits, bitrate=bitrate, period=self.period)
            for frames, bits in zip(self._cycle_counts[1:], self._cycle_bits[1:], strict=True)
        ]

    def _close_cycle(self, frames: list[tuple[int, bytes, bool]]) -> None:
        """A cycle's frames, counted and timed on the wire (then let go)."""
        self._cycle_counts.append(len(frames))
        self._cycle_bits.append(cycle_bits(frames, self._bits_of))

    def _next_cycle(self) -> None:
        """A period without a SYNC begins (the lockstep watchdog's)."""
        self._close_cycle(self._cycle_frames)
        self._cycle_frames = []

    def write_faults(self, path: Path) -> None:
        """What the fault plan did (:mod:`hil.results.fault_log`); nothing without a plan."""
        if self.faults is not None:
            write_fault_log(path, self.faults.entries())

    def write_truth(self, path: Path) -> None:
        """The truth (``.npz``); the rows written as it went (:meth:`record_to`) are flushed
        first (they stay complete should the ``.npz`` not fit the disk), then removed."""
        with contextlib.suppress(OSError):
            self._flush_truth()
        columns: dict[str, Any] = self.truth.columns()
        rows, self._rows = self._rows, None
        save_records(path, rows, **columns, joint_names=np.array(self.plant.mechanism.joint_names))


def _frame_bits(compiled: bool) -> Callable[[int, bytes, bool], int]:
    """The count of a frame's bits (the lockstep wire's timing, every cycle's bus load):
    compiled (loaded now, not in the first cycle) where ``compiled``, i.e. where numba runs for
    the plant already (its first use in a process costs some 0.3 s: more than a short run of a
    plant on the numpy path gains), else :func:`~hil.transport.bus_load.wire_bits`."""
    if not compiled:
        return wire_bits
    from hil.transport.wire_bits_jit import fast_wire_bits

    fast_wire_bits(SYNC_COB_ID, b"", False)
    return fast_wire_bits


def _identity(bus: BusConfig, joint: str) -> dict[Any, Any]:
    """0x1018 of the node of ``joint`` as the bus file gives it (nothing: the EDS's)."""
    it = bus.identity.get(joint)
    if it is None:
        return {}
    out = {(0x1018, 1): it.vendor_id, (0x1018, 2): it.product_code}
    if it.revision is not None:
        out[(0x1018, 3)] = it.revision
    return out


def _motor_rad_per_inc(d: ServoDrive | IdealTorqueDrive) -> float:
    return 2.0 * math.pi / d.encoder_cpr


def _clip16(v: int) -> int:
    return max(-32768, min(32767, v))
