"""The master's watch over its nodes during the cyclic loop: what makes an incident.

Master side, pure (no bus, no clock): the controller process hands it the frames it reads and,
once per cycle, which nodes' TPDOs came and the drives' statuswords; it returns the incidents that
begin. An incident is one of :data:`CAUSES`:

``emcy``          an EMCY with a non-zero error code (0x0000 is "error reset or no error")
``nmt``           a heartbeat reporting a state other than OPERATIONAL, or no heartbeat within
                  the master-side consumer time of that node (CiA 301 heartbeat consumer)
``statusword``    a drive's statusword reports a CiA 402 state other than OPERATION ENABLED
``missing_tpdo``  a node's TPDOs missing for more than ``max_missing`` consecutive cycles
``bootup``        a boot-up message (heartbeat state 0x00) during the loop: the node was reset
``duplicate_id``  a node's TPDO twice in one SYNC cycle, in ``duplicate_cycles`` cycles in a row:
                  two nodes answer to one id (on physical CAN two identical frames merge into
                  one, two different ones do not). A node that answers late and catches up
                  (a stalled host in realtime, a delay past the next SYNC on the lockstep wire
                  model) sends two in one cycle too, but never in several in a row;
                  at start-up (cycle -1, :meth:`NodeWatch.at_start_up`) two different answers of
                  0x1018's serial number (:class:`drives.client.DuplicateNodeError`)

A condition (a state, a silence) is one incident when it begins, and again only after it has
cleared; every EMCY and every boot-up is one of its own. Besides the incidents the watch keeps
every EMCY (``emcy``), each node's NMT and CiA 402 state changes (``node_states``) and the TPDOs
of a wrong length (``malformed``): see :meth:`NodeWatch.as_dict`. A master that recovers its
nodes (``[control] on_fault = "recover"``) tells it when a node is back
(:meth:`NodeWatch.recovered_node`): each incident of that node since its recovery began gets a
``recovered`` entry; the incident stays.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from drives import cob_ids
from drives.cia402 import Cia402State, state_from_statusword
from drives.emcy import describe_emcy
from drives.nmt import BOOTUP_STATE, NmtState
from hil.core.errors import ProtocolError

__all__ = ["CAUSES", "MALFORMED_KEPT", "Incident", "NodeWatch"]

CAUSES = ("emcy", "nmt", "statusword", "missing_tpdo", "bootup", "duplicate_id")
#: how many malformed frames are kept (all are counted)
MALFORMED_KEPT = 10


@dataclass(frozen=True)
class Incident:
    """One incident: cycle and control time (s) of its detection, the node, the cause (one of
    :data:`CAUSES`), a code (EMCY error code, statusword, heartbeat state; None where there is
    none), a text, and the EMCY's error register (0x1001)."""

    cycle: int
    t_s: float
    node: int
    cause: str
    code: int | None
    text: str
    error_register: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def __str__(self) -> str:
        where = f"cycle {self.cycle}, t = {self.t_s:.4g} s"
        return f"node {self.node}: {self.cause}: {self.text} ({where})"


_ENABLED = Cia402State.OPERATION_ENABLED.name


def _nmt_name(state: int) -> str:
    try:
        return NmtState(state).name
    except ValueError:
        return f"0x{state:02X}"


def _cia402_name(statusword: int) -> str:
    try:
        return state_from_statusword(statusword).name
    except ProtocolError:
        return f"statusword 0x{statusword:04X}"


class NodeWatch:
    """Every node of a run, watched by the master.

    Parameters
    ----------
    drives, encoders : sequence of int
        Node ids of the CiA 402 drives (statusword watched) and of the other nodes.
    consumer_s : mapping of int to float
        Master-side heartbeat consumer time of each node (s): a node silent this long is lost.
    max_missing : int
        Consecutive cycles without a node's TPDO that are tolerated (more is an incident).
    duplicate_cycles : int
        Consecutive cycles with a second TPDO of a node that make a duplicate id (1: the first).
    """

    def __init__(
        self,
        drives: Sequence[int],
        encoders: Sequence[int],
        consumer_s: Mapping[int, float],
        max_missing: int,
        duplicate_cycles: int = 1,
    ) -> None:
        if duplicate_cycles < 1:
            raise ValueError(f"duplicate_cycles (={duplicate_cycles}) must be >= 1")
        self.duplicate_cycles = int(duplicate_cycles)
        if max_missing < 0:
            raise ValueError(f"max_missing (={max_missing}) must be >= 0")
        self.drives = tuple(drives)
        self.nodes = (*self.drives, *encoders)
        missing = [n for n in self.nodes if n not in consumer_s]
        if missing:
            raise ValueError(f"no heartbeat consumer time for node(s) {missing}")
        self.consumer_s = {n: float(consumer_s[n]) for n in self.nodes}
        self.max_missing = int(max_missing)
        self.incidents: list[Incident] = []
        self.emcy: list[dict[str, Any]] = []
        self.node_states: list[dict[str, Any]] = []
        self.malformed = 0
        self.malformed_first: list[dict[str, Any]] = []
        #: one entry per incident a recovery ended (:meth:`recovered_node`)
        self.recovered: list[dict[str, Any]] = []
        #: set whenever something worth writing down happened (the caller clears it)
        self.changed = False
        self._heard: dict[int, float] = {}
        self._nmt: dict[int, int] = {}
        self._cia402: dict[int, str] = {}
        self._missing = dict.fromkeys(self.nodes, 0)
        self._active: set[tuple[int, str]] = set()
        self._twice: set[int] = set()  # nodes with a second TPDO in the cycle now
        self._twice_run = dict.fromkeys(self.nodes, 0)
        self._twice_cob = 0
        self._statusword: dict[int, int] = {}  # the last statusword of each drive
        self._all = frozenset(self.nodes)
        self._any_run = False
        self._hb_due = 0.0  # before this time (s) no heartbeat can be overdue

    # -- the loop's start ---------------------------------------------------------------------
    def start(self, t_s: float, statuswords: Mapping[int, int] | None = None) -> None:
        """The loop begins at ``t_s``: every node was started (OPERATIONAL) and heard now."""
        for n in self.nodes:
            self._heard[n] = t_s
            self._set_nmt(n, NmtState.OPERATIONAL, t_s)
        self._update_due()
        for n, sw in (statuswords or {}).items():
            self._set_cia402(n, sw, t_s)

    # -- frames -------------------------------------------------------------------------------
    def frame(self, cob: int, data: bytes | bytearray, cycle: int, t_s: float) -> list[Incident]:
        """A frame the master read that is no TPDO of the cycle: EMCYs and heartbeats of the
        watched nodes make incidents; everything else passes."""
        node = cob_ids.node_of_emcy(cob)
        if node is not None and node in self._missing:
            if len(data) < 3:
                self.malformed_frame(cob, data, cycle, t_s)
                return []
            code = int.from_bytes(bytes(data[:2]), "little")
            register = data[2]
            self.emcy.append(
                {
                    "t_s": t_s,
                    "cycle": cycle,
                    "node": node,
                    "code": code,
                    "text": describe_emcy(code),
                    "error_register": register,
                }
            )
            self.changed = True
            if code == 0:
                return []
            text = f"EMCY {describe_emcy(code)}, error register 0x{register:02X}"
            return [self._incident(cycle, t_s, node, "emcy", code, text, register)]
        node = cob_ids.node_of_heartbeat(cob)
        if node is None or node not in self._missing:
            return []
        if len(data) != 1:
            self.malformed_frame(cob, data, cycle, t_s)
            return []
        state = data[0] & 0x7F
        self._heard[node] = t_s
        self._update_due()
        self._active.discard((node, "heartbeat"))
        self._set_nmt(node, state, t_s)
        if state == BOOTUP_STATE:
            text = "boot-up: the node was reset"
            return [self._incident(cycle, t_s, node, "bootup", state, text)]
        if state != NmtState.OPERATIONAL:
            return self._begin(cycle, t_s, node, "nmt", state, f"NMT state {_nmt_name(state)}")
        self._active.discard((node, "nmt"))
        return []

    def at_start_up(self, node: int, cause: str, text: str) -> Incident:
        """An incident found before the loop (cycle -1, t_s 0), e.g. a duplicate node id."""
        if cause not in CAUSES:
            raise ValueError(f"cause {cause!r} is not one of {CAUSES}")
        return self._incident(-1, 0.0, node, cause, None, text)

    def malformed_frame(self, cob: int, data: bytes | bytearray, cycle: int, t_s: float) -> None:
        """A frame on a watched COB-ID of the wrong length: counted, the first few kept."""
        self.malformed += 1
        if len(self.malformed_first) < MALFORMED_KEPT:
            self.malformed_first.append(
                {"t_s": t_s, "cycle": cycle, "cob_id": cob, "data": bytes(data).hex().upper()}
            )
            self.changed = True

    def duplicate(self, node: int, cob: int) -> None:
        """Node ``node``'s TPDO ``cob`` came a second time in the cycle now (judged at its end)."""
        self._twice.add(node)
        self._twice_cob = cob

    # -- the cycle ----------------------------------------------------------------------------
    def cycle_end(
        self,
        cycle: int,
        t_s: float,
        received: Iterable[int],
        statuswords: Mapping[int, int],
    ) -> list[Incident]:
        """The end of cycle ``cycle`` at ``t_s``: the nodes whose TPDOs came (``received``), the
        statuswords of the drives among them."""
        out: list[Incident] = []
        got = received if isinstance(received, (set, frozenset)) else set(received)
        twice = self._twice
        if twice:
            self._twice = set()
        missing, heard, consumer = self._missing, self._heard, self.consumer_s
        # the usual cycle: every node's TPDO, no node missing before, no heartbeat due
        quiet = not twice and not self._any_run and t_s <= self._hb_due and got >= self._all
        for n in () if quiet else self.nodes:
            run = self._twice_run[n] = self._twice_run[n] + 1 if n in twice else 0
            if run >= self.duplicate_cycles:
                text = (
                    f"TPDO 0x{self._twice_cob:03X} twice per SYNC cycle ({run} cycles in a row): "
                    f"two nodes with id {n}"
                )
                out += self._begin(cycle, t_s, n, "duplicate_id", None, text)
            if n in got:
                if missing[n]:
                    missing[n] = 0
                    self._active.discard((n, "missing_tpdo"))
            else:
                missing[n] += 1
                if missing[n] > self.max_missing:
                    text = f"no TPDO for {missing[n]} consecutive cycles"
                    out += self._begin(cycle, t_s, n, "missing_tpdo", None, text)
            if t_s - heard[n] > consumer[n]:
                text = f"no heartbeat for {1e3 * consumer[n]:.0f} ms (consumer time)"
                out += self._begin(cycle, t_s, n, "nmt", None, text, key="heartbeat")
        if not quiet:  # a node missing or a second TPDO in a row: judged again next cycle
            self._any_run = any(missing.values()) or any(self._twice_run.values())
        last = self._statusword
        for n, sw in statuswords.items():
            if last.get(n) == sw or n not in got:  # unchanged: judged when it came
                continue
            last[n] = sw
            state = self._set_cia402(n, sw, t_s)
            if state != _ENABLED:
                text = f"statusword 0x{sw:04X}: {state}, not OPERATION_ENABLED"
                out += self._begin(cycle, t_s, n, "statusword", sw, text)
            else:
                self._active.discard((n, "statusword"))
        return out

    def _update_due(self) -> None:
        self._hb_due = min(self._heard[n] + self.consumer_s[n] for n in self.nodes)

    def nmt_state(self, node: int) -> int | None:
        """The NMT state ``node`` last reported (None: none yet)."""
        return self._nmt.get(node)

    def confirmed(self, node: int, state: int, t_s: float) -> None:
        """The master saw ``node`` report NMT ``state`` outside the loop (a heartbeat it awaited
        while it reconfigured the node): the node is heard at ``t_s`` in that state."""
        self._heard[node] = t_s
        self._update_due()
        self._active.discard((node, "heartbeat"))
        self._set_nmt(node, state, t_s)
        if state == NmtState.OPERATIONAL:
            self._active.discard((node, "nmt"))

    def recovered_node(self, node: int, since: int, cycle: int, t_s: float) -> list[dict[str, Any]]:
        """``node`` is back (OPERATIONAL, its TPDOs in, a drive OPERATION ENABLED) in ``cycle`` at
        ``t_s``: a ``recovered`` entry for each of its incidents from index ``since`` of
        :attr:`incidents` on (the incidents its recovery began with and met); returns them."""
        out = [
            {
                "incident": i,
                "node": node,
                "cause": inc.cause,
                "t_s": inc.t_s,
                "recovered_t_s": t_s,
                "cycle": cycle,
                "after_s": t_s - inc.t_s,
            }
            for i, inc in enumerate(self.incidents[since:], since)
            if inc.node == node
        ]
        self.recovered += out
        self.changed = True
        return out

    def lost(self, node: int) -> bool:
        """Whether ``node``'s TPDOs are missing past the tolerance now."""
        return self._missing[node] > self.max_missing

    # -- results ------------------------------------------------------------------------------
    def as_dict(self) -> dict[str, Any]:
        """``incidents``, ``emcy``, ``node_states``, ``malformed_frames`` (count and first few),
        ``recovered`` (one entry per incident a recovery ended)."""
        return {
            "incidents": [i.as_dict() for i in self.incidents],
            "recovered": list(self.recovered),
            "emcy": list(self.emcy),
            "node_states": list(self.node_states),
            "malformed_frames": {"count": self.malformed, "first": list(self.malformed_first)},
        }

    # -- helpers ------------------------------------------------------------------------------
    def _incident(
        self,
        cycle: int,
        t_s: float,
        node: int,
        cause: str,
        code: int | None,
        text: str,
        register: int | None = None,
    ) -> Incident:
        inc = Incident(cycle, t_s, node, cause, code, text, register)
        self.incidents.append(inc)
        self.changed = True
        return inc

    def _begin(
        self,
        cycle: int,
        t_s: float,
        node: int,
        cause: str,
        code: int | None,
        text: str,
        *,
        key: str | None = None,
    ) -> list[Incident]:
        """An incident for a condition, once until it clears."""
        k = (node, key or cause)
        if k in self._active:
            return []
        self._active.add(k)
        return [self._incident(cycle, t_s, node, cause, code, text)]

    def _set_nmt(self, node: int, state: int, t_s: float) -> None:
        if self._nmt.get(node) != state:
            self._nmt[node] = state
            self.node_states.append({"t_s": t_s, "node": node, "nmt": _nmt_name(state)})
            self.changed = True

    def _set_cia402(self, node: int, statusword: int, t_s: float) -> str:
        state = _cia402_name(statusword)
        if self._cia402.get(node) != state:
            self._cia402[node] = state
            self.node_states.append({"t_s": t_s, "node": node, "cia402": state})
            self.changed = True
        return state
