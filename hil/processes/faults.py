"""The fault plan, applied on the emulator's side of the bus (:mod:`hil.core.faults` loads it).

The controller process never sees the plan: every fault acts where the real one would, in the
emulated nodes, drives and plant. The emulator calls :meth:`FaultInjector.cycle` at every SYNC
after the release (cycle k = plant time k·period), before the nodes serve that SYNC, so a fault
starting in cycle k is in the frames the nodes answer SYNC k with; and it asks
:meth:`FaultInjector.external_torque` for the load on the joints over each integrated interval.
Everything is a function of the cycle count and the faults' seeds: the same scenario and plan
give the same frames in lockstep, bit for bit.

Kinds (``docs/faults.md``):

* ``drive_fault``: at the window's start the drive's 0x2001 path (:meth:`Cia402Drive.inject_fault`)
  with ``code``: EMCY with that code, 0x603F, FAULT REACTION ACTIVE by 0x605E, then FAULT; at its
  end the cause clears (the fault stays until the master resets it).
* ``encoder``: the position the node samples (a drive's 0x6064, in motor increments; a CiA 406
  encoder's raw steps before its scaling) is held at its value in the window's first cycle
  (``freeze``), shifted by ``value`` (``offset``), or given a fresh Gaussian draw of std
  ``value`` each cycle (``noise``, rounded to increments; numpy's PCG64 seeded by ``seed``).
* ``load_torque``: ``torque_nm`` on ``joint`` over every integrated interval that starts in the
  window.
* ``reboot``: at ``at_s`` the node resets as at power-on (boot-up, PRE-OPERATIONAL, object
  dictionary back to the EDS defaults, PDO mapping included).
* ``crash``: at the window's start the node loses power: it sends nothing (no heartbeat, no
  answer), hears nothing, its power stage is off; at the window's end it boots again as after a
  reboot.

Wire kinds (the frames to or from the target nodes; what the master receives, and when):

* ``drop``: a frame of the class ``frames`` is lost (not on the wire): each with ``probability``
  (one draw per frame), or every ``every``-th one of the fault's frames, or every one in the
  window. A frame from a node (TPDO, heartbeat, EMCY, SDO answer) is lost where the node sends
  it (:meth:`FaultInjector.sender`); a frame to it (RPDO, SYNC, SDO request) is not heard by it
  (:meth:`FaultInjector.lost_to`).
* ``delay``: a frame of the class reaches the master (TPDO, heartbeat, EMCY of a SYNC's burst)
  or the node (RPDO) ``delay_us`` plus a draw of ``jitter`` late (lockstep only,
  :meth:`FaultInjector.delay_s`); the lockstep wire model (:mod:`hil.processes.lockstep_wire`)
  keeps one sender's frames in order and decides in which cycle they count.
* ``corrupt``: each attempt at sending a frame of the class from the node fails its CRC with
  ``probability``: an error frame and a retransmission (the wire model's time,
  :meth:`FaultInjector.retries_of`), the node's transmit error counter + 8 (- 1 for each frame
  that goes through); at 128 error passive (EMCY 0x8120), above 255 bus off: the frame is lost,
  the node silent for 128 x 11 bit times (whole periods), then back with EMCY 0x8140
  (:meth:`CanopenNode.bus_off_recovered`: a communication error, its 0x1029 reaction). The EMCY
  of error passive, sent in the middle of the retries, is not itself corrupted.
* ``babble``: the node floods the wire with frames of identifier ``can_id`` at ``rate_hz``, on the
  lockstep wire model (:attr:`LockstepWire.babble`): arbitration starves every frame with a
  higher identifier.
* ``bus_off``: the node is off the bus for the window (it neither sends nor hears; its state is
  kept), then recovers: EMCY 0x8140 and its communication-error reaction.

Around the controller process:

* ``overrun``: lockstep, on the wire model's timing only: the master's compute of each cycle in
  the window takes ``extra_us`` longer than its ``[control] compute_us``
  (:meth:`FaultInjector.overrun_s`, the ``extra_compute_s`` of
  :meth:`LockstepWire.burst`), so its RPDOs reach the wire later; one that arrives after the
  next SYNC governs one SYNC later (:meth:`FaultInjector.rpdo_late` counts them). The
  controller process is not touched: the side of the bus that models time makes its output late.
* ``stall``: realtime, the supervisor's (``hil run``): nothing here.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

import can
import numpy as np

from drives import cob_ids
from drives.device import Cia402Drive
from drives.device.node import CanopenNode
from drives.process_image import Actuals, EncoderActuals
from hil.core.errors import ConfigError
from hil.core.faults import Fault, check_targets
from plant_emulator.mechanisms.base import FloatArray

__all__ = ["FaultInjector", "frame_class"]

_EMCY = struct.Struct("<HB")
#: the function code (COB-ID >> 7) of each class of frame a node sends, of each it receives
_FROM_NODE = {1: "emcy", 3: "tpdo", 5: "tpdo", 7: "tpdo", 9: "tpdo", 11: "sdo", 14: "heartbeat"}
_TO_NODE = {4: "rpdo", 6: "rpdo", 8: "rpdo", 10: "rpdo", 12: "sdo"}
_WIRE_KINDS = ("drop", "delay", "corrupt")
#: bus-off recovery: 128 occurrences of 11 recessive bits (ISO 11898-1), in bits
_RECOVERY_BITS = 128 * 11


def frame_class(cob: int, *, from_node: bool) -> str | None:
    """The class of a standard frame (``tpdo``, ``rpdo``, ``sync``, ``heartbeat``, ``emcy``,
    ``sdo``; None for the others: NMT, TIME, LSS) sent by a node (``from_node``) or to one."""
    if cob == 0x080:
        return None if from_node else "sync"
    return (_FROM_NODE if from_node else _TO_NODE).get(cob >> 7)


_A = TypeVar("_A", Actuals, EncoderActuals)


class FaultInjector:
    """A plan's faults, applied to the nodes and the plant of one emulator.

    Parameters
    ----------
    faults : sequence of Fault
        The plan (:attr:`hil.core.config.Variant.faults`), not empty.
    period_s : float
        The control period (s): windows act in whole cycles (:meth:`Fault.window_cycles`).
    drive_ids, encoder_ids : sequence of int
        The node ids the emulator hosts.
    joint_names : sequence of str
        The plant's joint coordinates, in the state's order.

    Raises
    ------
    ConfigError
        A target the plant does not have (a node id, a joint; a drive_fault on an encoder).
    """

    def __init__(
        self,
        faults: Sequence[Fault],
        *,
        period_s: float,
        drive_ids: Sequence[int],
        encoder_ids: Sequence[int],
        joint_names: Sequence[str],
        bitrate: float = 1e6,
    ) -> None:
        problems = check_targets(
            faults, [*drive_ids, *encoder_ids], joint_names, drive_ids=drive_ids
        )
        if problems:
            raise ConfigError("; ".join(problems))
        self.faults = tuple(faults)
        self.period = float(period_s)
        self._joints = list(joint_names)
        self._windows = [f.window_cycles(self.period) for f in self.faults]
        self._started = [False] * len(self.faults)
        self._ended = [False] * len(self.faults)
        self._nodes: dict[int, CanopenNode] = {}
        #: nodes that are down (crash): they send and hear nothing
        self.silent: set[int] = set()
        self._rng = {f.index: np.random.default_rng(f.seed) for f in self.faults}
        self._noise: dict[int, int] = {}
        self._frozen: dict[tuple[int, int], int] = {}
        #: per node, its encoder faults (their place in the plan, the fault)
        self._encoder_faults: dict[int, list[tuple[int, Fault]]] = {}
        for k, f in enumerate(self.faults):
            if f.kind == "encoder":
                for n in f.nodes:
                    self._encoder_faults.setdefault(n, []).append((k, f))
        self._loads = [
            (k, f, self._joints.index(f.joint))
            for k, f in enumerate(self.faults)
            if f.kind == "load_torque" and f.joint is not None
        ]
        self._load_cache: tuple[int, FloatArray | None] | None = None
        self._records: list[dict[str, Any]] = [self._record(k, f) for k, f in enumerate(faults)]
        #: per node: its wire faults (their place in the plan, the fault)
        self._wire: dict[int, list[tuple[int, Fault]]] = {}
        for k, f in enumerate(self.faults):
            if f.kind in _WIRE_KINDS:
                for n in f.nodes:
                    self._wire.setdefault(n, []).append((k, f))
        self._matched = [0] * len(self.faults)  # frames each drop fault has met (``every``)
        #: per node: its corrupt faults; the nodes bus off by them, with the cycle they recover in
        self._corrupt: dict[int, list[tuple[int, Fault]]] = {}
        for k, f in enumerate(self.faults):
            if f.kind == "corrupt":
                for n in f.nodes:
                    self._corrupt.setdefault(n, []).append((k, f))
        self._recover: dict[int, int] = {}
        self._recovery_cycles = max(1, math.ceil(_RECOVERY_BITS / bitrate / self.period - 1e-9))
        self._retries: dict[int, int] = {}  # id(frame) -> its failed attempts (the wire model's)
        self._in_corrupt = False
        self._silent_changed = False
        self._k = 0
        self._now = 0.0
        #: TPDOs lost since the last :meth:`cycle` (the master waits for them to its deadline)
        self.tpdo_lost = 0
        self._last_state: dict[tuple[int, int], tuple[str, str | None]] = {}
        #: the overruns (their place in the plan)
        self._overruns = [k for k, f in enumerate(self.faults) if f.kind == "overrun"]
        self._babblers = [k for k, f in enumerate(self.faults) if f.kind == "babble"]
        #: the cycle of the next window's start or end (:meth:`cycle` has nothing else to do
        #: before it but the noise of a noisy encoder fault acting and the targets' states)
        self._next_change: float = min((w[0] for w in self._windows), default=math.inf)
        self._noisy_faults = {
            k
            for k, f in enumerate(self.faults)
            if f.kind == "encoder" and f.params["mode"] == "noise"
        }
        self._noisy = False
        self._any_started = False

    def _record(self, k: int, f: Fault) -> dict[str, Any]:
        start, end = self._windows[k]
        return {
            "index": f.index,
            "kind": f.kind,
            "target": f.target,
            "nodes": list(f.nodes),
            "joint": f.joint,
            "window": {
                "at_s": f.at_s,
                "duration_s": f.duration_s,
                "start_cycle": start,
                "end_cycle": end,
                "started_s": None,
                "ended_s": None,
            },
            "params": dict(f.params),
            "seed": f.seed,
            "observed": {"emcy": [], "states": []}
            | ({"dropped": 0, "delayed": 0} if f.kind in ("drop", "delay") else {})
            | ({"corrupted": 0, "bus_off": 0} if f.kind == "corrupt" else {})
            | ({"babbled": 0} if f.kind == "babble" else {})
            | ({"cycles": 0, "late_rpdos": 0} if f.kind == "overrun" else {}),
        }

    # -- wiring (at the emulator's construction) -------------------------------------------------
    def sender(
        self, node_id: int, send: Callable[[can.Message], None]
    ) -> Callable[[can.Message], None]:
        """The ``send`` to give node ``node_id``: nothing goes out while it is down; its EMCY
        frames are observed for the faults that target it."""
        emcy_id = cob_ids.emcy(node_id)
        watching = [i for i, r in enumerate(self._records) if node_id in r["nodes"]]
        wire = node_id in self._wire
        corrupting = node_id in self._corrupt

        def node_send(msg: can.Message) -> None:
            if node_id in self.silent:
                return
            if wire and self._lost(node_id, frame_class(msg.arbitration_id, from_node=True)):
                return
            if corrupting and not self._in_corrupt and self._bus_off_by(node_id, msg):
                return
            if watching and msg.arbitration_id == emcy_id and len(msg.data) >= 3:
                code, register = _EMCY.unpack_from(msg.data)
                for i in watching:
                    if self._started[i]:
                        self._records[i]["observed"]["emcy"].append(
                            {"node": node_id, "t": self._t, "code": code, "register": register}
                        )
            send(msg)

        return node_send

    @property
    def _t(self) -> float:
        """Plant time of the cycle being served (s): 0.172, not 0.17200000000000001."""
        return round(self._k * self.period, 9)

    def _active(self, i: int) -> bool:
        return self._started[i] and not self._ended[i]

    def _lost(self, node_id: int, cls: str | None) -> bool:
        """Whether a frame of class ``cls`` to or from ``node_id`` is lost now (a draw of the
        drop faults that target it, in the plan's order)."""
        if cls is None:
            return False
        for i, f in self._wire.get(node_id, ()):
            if f.kind != "drop" or not self._active(i):
                continue
            if f.params["frames"] not in ("all", cls):
                continue
            p, every = f.params.get("probability"), f.params.get("every")
            if p is not None:
                lost = bool(self._rng[f.index].random() < p)
            elif every is not None:
                self._matched[i] += 1
                lost = self._matched[i] % every == 0
            else:
                lost = True
            if lost:
                self._records[i]["observed"]["dropped"] += 1
                if cls == "tpdo":
                    self.tpdo_lost += 1
                return True
        return False

    def _bus_off_by(self, node_id: int, msg: can.Message) -> bool:
        """The corrupt faults on a frame node ``node_id`` sends: each attempt fails its CRC with
        the fault's probability (an error frame, TEC + 8, a retransmission), until one goes
        through (TEC - 1) or the node is bus off (returns True: the frame is lost, the node
        silent until it recovers)."""
        node = self._nodes[node_id]
        cls = frame_class(msg.arbitration_id, from_node=True)
        retries = 0
        self._in_corrupt = True  # the EMCY of error passive is sent as it is
        try:
            for i, f in self._corrupt[node_id]:
                if not self._active(i) or f.params["frames"] not in ("all", cls):
                    continue
                rng, p = self._rng[f.index], f.params["probability"]
                observed = self._records[i]["observed"]
                while rng.random() < p:
                    retries += 1
                    observed["corrupted"] += 1
                    if node.transmit_failed(self._now):
                        observed["bus_off"] += 1
                        self.silent.add(node_id)
                        self._silent_changed = True
                        self._recover[node_id] = self._k + self._recovery_cycles
                        return True
        finally:
            self._in_corrupt = False
        node.transmit_succeeded()
        if retries:
            self._retries[id(msg)] = retries
        return False

    def babbling(self) -> list[tuple[int, float]]:
        """The babble faults acting now: (identifier, frames per second) each."""
        if not self._babblers:
            return []
        return [
            (self.faults[i].params["can_id"], self.faults[i].params["rate_hz"])
            for i in self._babblers
            if self._active(i)
        ]

    def babbled(self, frames: int) -> None:
        """``frames`` babble frames won the wire (the wire model's count), to the first babble
        fault acting."""
        for i, f in enumerate(self.faults):
            if f.kind == "babble" and self._active(i):
                self._records[i]["observed"]["babbled"] += frames
                return

    def overrun_s(self) -> float:
        """How much longer than ``[control] compute_us`` the master's compute of the cycle being
        served takes (s): the sum of the ``extra_us`` of the overruns acting (each counts the
        cycle in ``observed.cycles``); 0 where none does."""
        if not self._overruns:
            return 0.0
        extra_us = 0.0
        for i in self._overruns:
            if self._active(i):
                extra_us += self.faults[i].params["extra_us"]
                self._records[i]["observed"]["cycles"] += 1
        return extra_us * 1e-6

    def rpdo_late(self) -> None:
        """An RPDO of the cycle being served arrives after the next SYNC (it governs one SYNC
        later, the wire model's :meth:`LockstepWire.to_node`): counted in ``observed.late_rpdos``
        of each overrun acting."""
        for i in self._overruns:
            if self._active(i):
                self._records[i]["observed"]["late_rpdos"] += 1

    def retries_of(self, msg: can.Message) -> int:
        """The failed attempts (CRC errors) before frame ``msg`` went through (the wire model
        adds an error frame and a retransmission for each)."""
        return self._retries.pop(id(msg), 0) if self._retries else 0

    def lost_to(self, node_id: int, cob: int) -> bool:
        """Whether the frame ``cob`` from the master (an RPDO, SDO request, the SYNC) is not heard
        by node ``node_id`` (a drop fault)."""
        if node_id not in self._wire:
            return False
        return self._lost(node_id, frame_class(cob, from_node=False))

    def delay_s(self, node_id: int, cob: int, from_node: bool) -> float:
        """The injected delay (s) of the frame ``cob`` to or from ``node_id`` now: the sum of its
        delay faults' ``delay_us`` plus a draw of their ``jitter`` (0 where none acts)."""
        faults = self._wire.get(node_id)
        if not faults:
            return 0.0
        cls = frame_class(cob, from_node=from_node)
        total = 0.0
        for i, f in faults:
            if f.kind != "delay" or not self._active(i) or f.params["frames"] not in ("all", cls):
                continue
            if cls not in ("tpdo", "rpdo", "heartbeat", "emcy"):
                continue
            us = f.params["delay_us"]
            jitter = f.params.get("jitter")
            if jitter is not None:
                rng, spread = self._rng[f.index], f.params["jitter_us"]
                if jitter == "uniform":
                    us += float(rng.uniform(0.0, spread))
                elif jitter == "normal":
                    us += max(0.0, float(rng.normal(0.0, spread)))
                else:
                    us += float(rng.exponential(spread))
            self._records[i]["observed"]["delayed"] += 1
            total += us * 1e-6
        return total

    def sampler(self, node_id: int, sample: Callable[[], _A]) -> Callable[[], _A]:
        """The ``sample`` to give node ``node_id``: its position changed by the encoder faults
        that target it (``sample`` itself where none does)."""
        faults = self._encoder_faults.get(node_id)
        if not faults:
            return sample

        def faulty() -> _A:
            actuals = sample()
            position = actuals.position_inc
            for k, f in faults:
                if not self._started[k] or self._ended[k]:
                    continue
                mode = f.params["mode"]
                if mode == "freeze":
                    position = self._frozen.setdefault((f.index, node_id), position)
                elif mode == "offset":
                    position += round(f.params["value"])
                else:
                    position += self._noise.get(f.index, 0)
            if position == actuals.position_inc:
                return actuals
            return actuals._replace(position_inc=position)

        return faulty

    def attach(self, nodes: Sequence[CanopenNode]) -> None:
        """The nodes it acts on (after they are built with :meth:`sender` and :meth:`sampler`)."""
        self._nodes = {n.node_id: n for n in nodes}

    # -- at each SYNC ----------------------------------------------------------------------------
    def cycle(self, k: int, now: float) -> bool:
        """Cycle ``k`` (plant time k·period) is about to be served: start and end the faults
        whose window does so, draw this cycle's noise, note the targets' states.

        Parameters
        ----------
        k : int
            Control cycles since the release.
        now : float
            The nodes' clock (s).

        Returns
        -------
        bool
            Whether a node went down or came up (the emulator's list of live nodes changes).
        """
        self.tpdo_lost = 0
        self._k, self._now = k, now
        changed, self._silent_changed = self._silent_changed, False
        if self._recover:
            for n, due in list(self._recover.items()):
                if k >= due:  # back on the bus: error active, EMCY 0x8140
                    del self._recover[n]
                    self.silent.discard(n)
                    self._nodes[n].bus_off_recovered(now)
                    changed = True
        if k >= self._next_change or self._noisy:  # else no window starts or ends, no draw
            changed |= self._windows_at(k, now)
        if self._any_started:
            self._observe_states()
        return changed

    def _windows_at(self, k: int, now: float) -> bool:
        """Start and end the faults whose window does so at cycle ``k``, draw the noise of the
        noisy encoder faults acting; then the next cycle at which a window starts or ends."""
        changed = False
        for i, f in enumerate(self.faults):
            start, end = self._windows[i]
            if not self._started[i] and k >= start:
                self._started[i] = True
                self._records[i]["window"]["started_s"] = self._t
                changed |= self._begin(f, now)
            if self._started[i] and not self._ended[i] and end is not None and k >= end:
                self._ended[i] = True
                self._records[i]["window"]["ended_s"] = self._t
                changed |= self._end(f, now)
            noisy = f.kind == "encoder" and f.params["mode"] == "noise"
            if noisy and self._started[i] and not self._ended[i]:
                self._noise[f.index] = round(
                    float(self._rng[f.index].normal(0.0, f.params["value"]))
                )
        self._any_started = any(self._started)
        self._noisy = any(self._active(i) for i in self._noisy_faults)
        pending: list[float] = []
        for i, (start, end) in enumerate(self._windows):
            if not self._started[i]:
                pending.append(start)
            elif not self._ended[i] and end is not None:
                pending.append(end)
        self._next_change = min(pending, default=math.inf)
        return changed

    def _begin(self, f: Fault, now: float) -> bool:
        if f.kind == "drive_fault":
            for n in f.nodes:
                node = self._nodes[n]
                assert isinstance(node, Cia402Drive)
                node.inject_fault(f.params["code"], now)
        elif f.kind == "reboot":
            for n in f.nodes:
                self._nodes[n].power_on_reset(now)
        elif f.kind == "crash":
            for n in f.nodes:  # power lost: the node comes up unpowered, and says nothing
                self.silent.add(n)
                self._nodes[n].power_on_reset(now)
            return True
        elif f.kind == "bus_off":
            self.silent.update(f.nodes)  # off the bus: it neither sends nor hears
            return True
        return False

    def _end(self, f: Fault, now: float) -> bool:
        if f.kind == "drive_fault":
            for n in f.nodes:
                node = self._nodes[n]
                assert isinstance(node, Cia402Drive)
                node.inject_fault(0, now)
        elif f.kind == "encoder":
            for n in f.nodes:
                self._frozen.pop((f.index, n), None)
        elif f.kind == "crash":
            for n in f.nodes:  # power back: boot-up, PRE-OPERATIONAL, the EDS defaults
                self.silent.discard(n)
                self._nodes[n].power_on_reset(now)
            return True
        elif f.kind == "bus_off":
            for n in f.nodes:  # back on the bus: EMCY 0x8140, its communication-error reaction
                self.silent.discard(n)
                self._nodes[n].bus_off_recovered(now)
            return True
        return False

    def _observe_states(self) -> None:
        for i, r in enumerate(self._records):
            if not self._started[i]:
                continue
            for n in r["nodes"]:
                node = self._nodes[n]
                nmt = "SILENT" if n in self.silent else node.nmt_state.name
                cia402 = node.state.name if isinstance(node, Cia402Drive) else None
                key = (i, n)
                if self._last_state.get(key) != (nmt, cia402):
                    self._last_state[key] = (nmt, cia402)
                    entry: dict[str, Any] = {"node": n, "t": self._t, "nmt": nmt}
                    if cia402 is not None:
                        entry["cia402"] = cia402
                    r["observed"]["states"].append(entry)

    # -- the plant -------------------------------------------------------------------------------
    def external_torque(self, t: float) -> FloatArray | None:
        """The external torque on each joint coordinate (N·m) over an interval that starts at
        plant time ``t`` (s), or None where no load acts."""
        if not self._loads:
            return None
        k = math.floor(t / self.period + 1e-6)
        if self._load_cache is not None and self._load_cache[0] == k:
            return self._load_cache[1]
        tau: FloatArray | None = None
        for i, f, j in self._loads:
            start, end = self._windows[i]
            if start <= k and (end is None or k < end):
                if tau is None:
                    tau = np.zeros(len(self._joints))
                tau[j] += f.params["torque_nm"]
        self._load_cache = (k, tau)
        return tau

    # -- results ---------------------------------------------------------------------------------
    def entries(self) -> list[dict[str, Any]]:
        """What was applied and observed, per fault (:mod:`hil.results.fault_log`)."""
        for i, r in enumerate(self._records):
            if r["kind"] == "load_torque":
                r["observed"]["applied_nm"] = r["params"]["torque_nm"] if self._started[i] else 0.0
        return [dict(r) for r in self._records]

    def summary(self) -> Mapping[str, int]:
        """Faults started and ended so far (for the log)."""
        return {"started": sum(self._started), "ended": sum(self._ended)}
