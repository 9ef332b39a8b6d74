"""The lockstep wire model: when each frame of a SYNC cycle arrives, in simulated time.

In lockstep no wall clock decides anything; the emulator gives each frame the arrival realtime
would give it and decides from it what the master receives in which cycle (the controller
process knows nothing of this: it reads a cycle's frames up to the end-of-cycle frame,
:mod:`hil.transport.end_of_cycle`, and the frames after it as late).

For SYNC ``k`` at simulated time ``T`` (the nodes' clock):

* the SYNC holds the wire from ``max(T, busy)`` (the wire may still carry the frames of the cycle
  before) for its wire time (:func:`hil.transport.bus_load.wire_bits` at the bus's bitrate);
* each frame the nodes send for it (heartbeats and timers due at ``T``, then the answers to the
  SYNC, in the nodes' order) is ready when the SYNC has arrived, plus its injected delay
  (:meth:`hil.processes.faults.FaultInjector.delay_s`; a frame is never ready before its
  sender's previous one, across cycles too); whenever the wire is free, the frame with the lowest
  identifier among those ready wins the arbitration (ISO 11898-1; ties: in the order sent; a
  drive's stack sends its pending frames by priority, as CANopenNode does), each arriving at the
  end of its wire time: the TPDOs before the heartbeats due at the same SYNC;
* a frame that arrives by the master's TPDO deadline ``T + LOCKSTEP_TPDO_DEADLINE·period`` (the
  realtime master's default, 0.6 of the period) is in the cycle; one that arrives after it and by
  the next SYNC follows the end-of-cycle frame (late: missing from the cycle, as a realtime master
  finds it queued before its next SYNC); one that arrives later still is held and counts in the
  cycle in which it arrives;
* the master's read ends at its last TPDO, or at the deadline where a TPDO is missing (lost, late,
  or a node is down); its compute takes ``[control] compute_us``, plus the cycle's overrun (the
  fault plan's ``overrun``: ``extra_compute_s`` of :meth:`LockstepWire.burst`); then its RPDOs go
  on the wire one after the other (after whatever is still on it) and arrive at the end of their
  wire time plus their injected delay. An RPDO that arrives by the next SYNC is heard at once (it
  governs from that SYNC on, CiA 301 synchronous); one that arrives after it is heard after that
  SYNC has been served, so it governs one SYNC later (one whose compute ends more than a period
  after the next SYNC, that many SYNCs later). An RPDO that starts on the wire before the next
  SYNC holds the wire (the SYNC waits for it: CAN does not preempt a frame); one whose compute
  ends after the next SYNC is queued behind it, out of the contention model (as a frame delayed
  past the next SYNC). Each cycle's compute starts at its own read end: an overrun makes each
  cycle's output late, it does not queue one cycle's compute behind the one before.

With no fault and a cycle that fits its deadline (every shipped scenario at 1 Mbit/s), every frame
is on time: the frames are those of a model-free lockstep run, in the order of their identifiers,
plus the end-of-cycle frame. A babbling node (``babble``, :attr:`LockstepWire.babble`) sends a frame
of its identifier every ``1/rate_hz`` from the SYNC's time: whenever the wire is free, a babble
frame that is ready wins over any frame (the SYNC and the RPDOs included) with a higher identifier;
a frame that has not won the wire by the next SYNC is lost (the next cycle's overwrites it), and a
SYNC that never wins it loses the cycle's answers (the nodes, which served it, are not undone). The
babble is on the wire model only (its frames do not reach the master's process).

Approximations: the master's own heartbeat, a frame delayed past the next SYNC and an RPDO
computed after it are not in the arbitration; under a babbling node, the frames of the cycle
among themselves go in the order they are ready, not by identifier.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable

import can

from hil.transport.bus_load import wire_bits

__all__ = ["LOCKSTEP_TPDO_DEADLINE", "LockstepWire"]

#: the realtime master's TPDO deadline, as a fraction of the period after its SYNC
LOCKSTEP_TPDO_DEADLINE = 0.6

_TPDO_FUNCTIONS = frozenset({3, 5, 7, 9})
_SYNC_BITS = wire_bits(0x080, b"", False)
#: an error frame: 6 flag bits, 8 delimiter bits, 3 of interframe space
_ERROR_FRAME_BITS = 17
#: what a babbling node's frames carry (8 bytes: the longest)
_BABBLE_DATA = bytes(8)

#: the injected delay of a frame, s: ``(node id, COB-ID, from the node)``
DelayOf = Callable[[int, int, bool], float]


def _is_tpdo(msg: can.Message) -> bool:
    return not msg.is_extended_id and (msg.arbitration_id >> 7) in _TPDO_FUNCTIONS


def _priority(msg: can.Message) -> tuple[int, int, int]:
    """The frame's arbitration rank (ISO 11898-1; lower wins): the 11 base identifier bits, then
    a standard data frame before a standard remote frame before an extended frame of the same base
    (RTR, then SRR and IDE are recessive), then the extended frame's 18 low bits."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        return (can_id >> 18, 2, can_id & 0x3FFFF)
    return (can_id, int(msg.is_remote_frame), 0)


def _by_priority(
    items: list[tuple[float, int, can.Message, float]], busy: float
) -> tuple[list[tuple[float, int, can.Message]], float]:
    """Frames ``(ready, seq, frame, wire s)``, in the order they are ready, on a wire free from
    ``busy`` (s): whenever the wire is free, the frame with the highest priority
    (:func:`_priority`) among those ready wins it (ties: in the order sent); a frame that is ready
    while the wire carries another waits (CAN does not preempt). Returns the frames' arrivals
    (the end of their wire time) and when the wire is free again."""
    out: list[tuple[float, int, can.Message]] = []
    ready_now: list[tuple[tuple[int, int, int], int, can.Message, float]] = []
    i, n = 0, len(items)
    while i < n or ready_now:
        if not ready_now and items[i][0] > busy:
            busy = items[i][0]  # the wire idles until the next frame is ready
        while i < n and items[i][0] <= busy:
            _, seq, msg, wire_s = items[i]
            heapq.heappush(ready_now, (_priority(msg), seq, msg, wire_s))
            i += 1
        _, seq, msg, wire_s = heapq.heappop(ready_now)
        busy += wire_s
        out.append((busy, seq, msg))
    return out, busy


class LockstepWire:
    """Arrival times of a lockstep run's frames, cycle by cycle (see the module docstring).

    Parameters
    ----------
    period_s : float
        The SYNC period (s).
    bitrate : float
        The bus's bitrate (bit/s).
    compute_s : float
        The master's compute time per cycle (s, ``[control] compute_us``).
    delay_of : callable, optional
        ``(node id, COB-ID, from_node) -> s``: the injected delay of a frame (the fault plan's).
    retries_of : callable, optional
        ``frame -> n``: its failed attempts (CRC errors, the fault plan's ``corrupt``): each
        holds the wire for the frame and an error frame (17 bits) more.
    """

    def __init__(
        self,
        *,
        period_s: float,
        bitrate: float,
        compute_s: float,
        delay_of: DelayOf | None = None,
        retries_of: Callable[[can.Message], int] | None = None,
        bits_of: Callable[[int, bytes, bool], int] = wire_bits,
    ) -> None:
        self.period = float(period_s)
        self._bits_of = bits_of
        self.bitrate = float(bitrate)
        self.compute_s = float(compute_s)
        self.delay_of = delay_of
        self.retries_of = retries_of
        self._error_frame_s = _ERROR_FRAME_BITS / self.bitrate
        self._sync_s = _SYNC_BITS / self.bitrate
        self._t = 0.0  # the SYNC time of the cycle (s)
        self._busy = 0.0  # the wire is busy until then (s)
        self._rpdo_at = 0.0  # when the master's RPDOs of the cycle are ready (s)
        self._late_busy = 0.0  # the RPDOs computed after the next SYNC: one after the other (s)
        self._seq = 0
        #: frames to the master arriving after the next SYNC: (arrival, seq, frame)
        self._pending: list[tuple[float, int, can.Message]] = []
        #: frames to the nodes heard after the next SYNC: (arrival, seq, frame)
        self._held: list[tuple[float, int, can.Message]] = []
        self._ready_of: dict[int, float] = {}  # per sender: when its last frame was ready (s)
        #: frames that came late (after the deadline, before the next SYNC), held (after it)
        self.late = 0
        self.deferred = 0
        #: the babbling nodes' (identifier, frames per second) this cycle (the fault plan's)
        self.babble: list[tuple[int, float]] = []
        #: babble frames that won the wire
        self.babbled = 0
        self._babble_left: list[tuple[float, int]] = []  # the cycle's babble not yet on the wire
        #: frames that never won the wire in their cycle (a babbling node)
        self.starved = 0
        self._starved_tpdo = False

    def _wire_s(self, msg: can.Message) -> float:
        return self._bits_of(msg.arbitration_id, bytes(msg.data), msg.is_extended_id) / self.bitrate

    def burst(
        self, t: float, frames: list[can.Message], *, missing: bool, extra_compute_s: float = 0.0
    ) -> tuple[list[can.Message], list[can.Message]]:
        """The frames the master receives for the SYNC at ``t`` (s): those in the cycle, and those
        that follow the end-of-cycle frame (late), each in the order they arrive.

        Parameters
        ----------
        t : float
            The SYNC's simulated time (s).
        frames : list of can.Message
            What the nodes sent for it, in the order sent.
        missing : bool
            A TPDO of the cycle is known lost (a drop, a node down): the master waits to its
            deadline.
        extra_compute_s : float
            The master's compute of this cycle takes this much longer than ``compute_s`` (s; the
            fault plan's ``overrun``).
        """
        self._t = t
        deadline = t + LOCKSTEP_TPDO_DEADLINE * self.period
        next_sync = t + self.period
        if self.delay_of is None and self.retries_of is None and not (self.babble or self._pending):
            quick = self._plain_burst(t, frames, missing, extra_compute_s, deadline, next_sync)
            if quick is not None:
                return quick
        babble = self._babble_frames(t, next_sync)
        flooding = bool(babble)
        start = max(t, self._busy)
        if flooding:
            start = self._arbitrate([(start, -1, None, self._sync_s, 0x080)], start, babble)[1]
        else:
            start += self._sync_s
        delay_of, ready_of = self.delay_of, self._ready_of
        timed: list[tuple[float, int, can.Message]] = []
        for msg in frames:
            ready = start
            if not msg.is_extended_id:
                node = msg.arbitration_id & 0x7F
                if delay_of is not None:
                    ready += delay_of(node, msg.arbitration_id, True)
                ready = max(ready, ready_of.get(node, ready))
                ready_of[node] = ready
            timed.append((ready, self._seq, msg))
            self._seq += 1
        timed.sort()  # by (ready, seq): seq is unique, so no frame is ever compared
        busy = start
        arrivals = list(self._pending)
        self._pending = []
        contending: list[tuple[float, int, can.Message | None, float, int]] = []
        on_wire: list[tuple[float, int, can.Message, float]] = []
        if flooding and start >= next_sync:  # the SYNC never won the wire: nothing answers it
            self.starved += len(timed)
            self._starved_tpdo |= any(_is_tpdo(m) for _, _, m in timed)
            timed = []
        for ready, seq, msg in timed:
            if ready >= next_sync:  # on the wire in a later cycle: no contention modelled
                arrivals.append((ready + self._wire_s(msg), seq, msg))
                continue
            wire_s = self._wire_s(msg)
            if self.retries_of is not None and (failed := self.retries_of(msg)):
                wire_s += failed * (wire_s + self._error_frame_s)  # error frame, retransmission
            if flooding:
                contending.append((ready, seq, msg, wire_s, msg.arbitration_id))
                continue
            on_wire.append((ready, seq, msg, wire_s))
        if flooding:
            done, busy = self._arbitrate(contending, busy, babble, next_sync)
            arrivals += done
        elif on_wire:
            done, busy = _by_priority(on_wire, busy)
            arrivals += done
        self._babble_left = babble
        self._busy = busy
        arrivals.sort()  # by (arrival, seq), likewise
        return self._settle(arrivals, start, deadline, next_sync, missing, extra_compute_s)

    def _settle(
        self,
        arrivals: list[tuple[float, int, can.Message]],
        start: float,
        deadline: float,
        next_sync: float,
        missing: bool,
        extra_compute_s: float,
    ) -> tuple[list[can.Message], list[can.Message]]:
        """The end of a burst: the frames by their ``(arrival, seq, frame)``, in that order, into
        those in the cycle, those after its deadline (late) and those of a later cycle (pending);
        the master's RPDOs' time (at the last TPDO's arrival, or at the deadline where a TPDO of
        the cycle is missing), ``start`` where there is no TPDO."""
        missing |= self._starved_tpdo
        self._starved_tpdo = False
        in_cycle: list[can.Message] = []
        late: list[can.Message] = []
        read_end = start
        for arrival, seq, msg in arrivals:
            if arrival <= deadline:
                in_cycle.append(msg)
                if arrival > read_end and _is_tpdo(msg):
                    read_end = arrival
            elif arrival <= next_sync:
                late.append(msg)
                missing |= _is_tpdo(msg)
            else:
                self._pending.append((arrival, seq, msg))
                missing |= _is_tpdo(msg)
        self.late += len(late)
        self._rpdo_at = (deadline if missing else read_end) + self.compute_s + extra_compute_s
        return in_cycle, late

    def _plain_burst(
        self,
        t: float,
        frames: list[can.Message],
        missing: bool,
        extra_compute_s: float,
        deadline: float,
        next_sync: float,
    ) -> tuple[list[can.Message], list[can.Message]] | None:
        """:meth:`burst` where no fault acts on the wire (no delay, no retry, no babble, nothing
        pending from an earlier cycle) and every frame is a standard one, ready at the SYNC's
        arrival: what the general path gives, computed without its queues (it was 45 us of
        the emulator's 245 us a cycle on the critical path). None, and nothing changed, where
        that does not hold: the general path then runs."""
        start = max(t, self._busy) + self._sync_s
        if start >= next_sync:
            return None
        ready_of = self._ready_of
        keyed = []
        for i, msg in enumerate(frames):
            if msg.is_extended_id or ready_of.get(msg.arbitration_id & 0x7F, start) > start:
                return None
            keyed.append((msg.arbitration_id, msg.is_remote_frame, i, msg))
        # all ready at once on a free wire: by priority (_priority: the identifier, a data
        # frame before a remote one), ties in the order sent; each arrives at the end of its
        # wire time, so in that order
        keyed.sort()
        seq0 = self._seq
        busy = start
        arrivals: list[tuple[float, int, can.Message]] = []
        for _, _, i, msg in keyed:
            busy += self._wire_s(msg)
            arrivals.append((busy, seq0 + i, msg))
        for msg in frames:
            ready_of[msg.arbitration_id & 0x7F] = start
        self._seq = seq0 + len(frames)
        self._babble_left = []
        self._busy = busy
        # nothing was pending (a condition of this path): _settle adds this cycle's
        return self._settle(arrivals, start, deadline, next_sync, missing, extra_compute_s)

    def _babble_frames(self, t: float, next_sync: float) -> list[tuple[float, int]]:
        """The babbling nodes' frames ready in the cycle from ``t``: (ready, identifier)."""
        out: list[tuple[float, int]] = []
        for can_id, rate_hz in self.babble:
            n = math.ceil(self.period * rate_hz - 1e-9)
            out += [(t + j / rate_hz, can_id) for j in range(n) if t + j / rate_hz < next_sync]
        out.sort()
        return out

    def _arbitrate(
        self,
        items: list[tuple[float, int, can.Message | None, float, int]],
        busy: float,
        babble: list[tuple[float, int]],
        limit: float | None = None,
    ) -> tuple[list[tuple[float, int, can.Message]], float]:
        """Frames ``(ready, seq, frame, wire s, identifier)``, in the order they are ready, on a
        wire a babbling node floods: whenever the wire is free, a babble frame that is ready and
        has the lower identifier wins the arbitration (those it carried are taken off
        ``babble``). A frame that has not won the wire by ``limit`` (the next SYNC) is lost (a
        PDO's transmit buffer is overwritten by the next cycle's). Returns the frames'
        arrivals and when the wire is free again."""
        out: list[tuple[float, int, can.Message]] = []
        for ready, seq, msg, wire_s, can_id in items:
            free = max(busy, ready)
            while babble and babble[0][0] <= free and babble[0][1] < can_id:
                bt, bid = babble.pop(0)
                busy = max(busy, bt) + wire_bits(bid, _BABBLE_DATA, False) / self.bitrate
                self.babbled += 1
                free = max(busy, ready)
            if msg is not None and limit is not None and free >= limit:
                self.starved += 1  # never won the wire in its cycle: the next one overwrites it
                self._starved_tpdo |= _is_tpdo(msg)
                continue
            busy = free + wire_s
            if msg is not None:
                out.append((busy, seq, msg))
        return out, busy

    def to_node(self, msg: can.Message, node: int) -> bool:
        """An RPDO of the master's cycle goes on the wire: whether it is heard now (it arrives by
        the next SYNC); else it is held for :meth:`due` after that SYNC."""
        if self._rpdo_at >= self._t + self.period:  # computed after the next SYNC: behind it
            done = self._late_busy = max(self._rpdo_at, self._late_busy) + self._wire_s(msg)
        elif self._babble_left:
            item = (self._rpdo_at, -1, None, self._wire_s(msg), msg.arbitration_id)
            done = self._busy = self._arbitrate([item], self._busy, self._babble_left)[1]
        else:
            done = self._busy = max(self._rpdo_at, self._busy) + self._wire_s(msg)
        arrival = done
        if self.delay_of is not None:
            arrival += self.delay_of(node, msg.arbitration_id, False)
        arrival = max(arrival, self._ready_of.get(-1, arrival))  # the master's: in order
        self._ready_of[-1] = arrival
        if arrival <= self._t + self.period and not self._held:
            return True
        heapq.heappush(self._held, (arrival, self._seq, msg))
        self._seq += 1
        self.deferred += 1
        return False

    def due(self) -> list[can.Message]:
        """After the SYNC at the time of the last :meth:`burst` has been served: the held frames
        that arrive by the next SYNC (they govern from that one)."""
        out = []
        limit = self._t + self.period
        while self._held and self._held[0][0] <= limit:
            out.append(heapq.heappop(self._held)[2])
        return out
