"""The lockstep wire model (:mod:`hil.processes.lockstep_wire`) on its own: arrivals from the bus
timing model, arbitration by identifier, the TPDO deadline, the cycle a delayed frame counts in,
one sender's frames never ready before its previous ones,
and the SYNC from which an RPDO governs as its delay or the master's compute overrun grows (the
staircases)."""

from __future__ import annotations

from typing import Any

import can
import pytest

from hil.processes.lockstep_wire import LOCKSTEP_TPDO_DEADLINE, LockstepWire
from hil.transport.bus_load import wire_bits

PERIOD = 1e-3
BITRATE = 1e6


def _tpdo(node: int, fill: int = 0) -> can.Message:
    return can.Message(arbitration_id=0x180 + node, data=bytes([fill] * 8), is_extended_id=False)


def _rpdo(node: int) -> can.Message:
    return can.Message(arbitration_id=0x200 + node, data=bytes(4), is_extended_id=False)


def _wire(delays: dict[tuple[int, int], float] | None = None, compute_us: float = 100.0) -> Any:
    table = delays or {}

    def delay_of(node: int, cob: int, from_node: bool) -> float:
        return table.get((node, cob), 0.0)

    return LockstepWire(
        period_s=PERIOD, bitrate=BITRATE, compute_s=compute_us * 1e-6, delay_of=delay_of
    )


def _sync_s() -> float:
    return wire_bits(0x080, b"", False) / BITRATE


def _slack_s(frames: list[can.Message]) -> float:
    """Deadline minus the last frame's arrival, the frames back to back after the SYNC."""
    bits = sum(wire_bits(m.arbitration_id, bytes(m.data), False) for m in frames)
    return LOCKSTEP_TPDO_DEADLINE * PERIOD - _sync_s() - bits / BITRATE


def test_no_delay_every_frame_is_in_the_cycle_in_the_order_sent() -> None:
    frames = [_tpdo(1), _tpdo(2), _tpdo(3)]
    in_cycle, late = _wire().burst(0.0, frames, missing=False)
    assert in_cycle == frames
    assert late == []


def _heartbeat(node: int) -> can.Message:
    return can.Message(arbitration_id=0x700 + node, data=bytes([5]), is_extended_id=False)


def test_frames_ready_at_once_win_the_wire_by_identifier() -> None:
    """Heartbeats sent before the TPDOs (as the nodes send the frames due at a SYNC, then their
    answers) go after them: the lowest identifier wins whenever the wire is free; an extended
    frame goes after the standard frames of its base identifier."""
    hb1, hb2 = _heartbeat(1), _heartbeat(2)
    t1, t2, t2b = (
        _tpdo(1),
        _tpdo(2),
        can.Message(arbitration_id=0x281, data=bytes(8), is_extended_id=False),
    )
    ext = can.Message(arbitration_id=(0x182 << 18) | 5, data=bytes(1), is_extended_id=True)
    in_cycle, late = _wire().burst(0.0, [hb1, hb2, ext, t2b, t2, t1], missing=False)
    assert in_cycle + late == [t1, t2, ext, t2b, hb1, hb2]


def test_a_tpdo_behind_a_queue_of_lower_priority_frames_still_makes_the_deadline() -> None:
    """Five 8-byte frames of identifiers 0x701-0x705 sent first fill more than the deadline;
    the TPDO sent after them wins the wire at once and is in the cycle; the frames that no longer
    fit before the deadline come late, and the master does not wait for them."""
    queue = [
        can.Message(arbitration_id=0x700 + n, data=bytes(8), is_extended_id=False)
        for n in range(1, 6)
    ]
    tpdo = _tpdo(1)
    assert _slack_s([*queue, tpdo]) < 0  # in the order sent, the TPDO would be late
    in_cycle, late = _wire().burst(0.0, [*queue, tpdo], missing=False)
    assert in_cycle[0] is tpdo
    assert late
    assert all(m in queue for m in late)
    assert len(in_cycle) + len(late) == 6


def test_a_frame_ready_while_the_wire_is_busy_waits_for_it() -> None:
    """CAN does not preempt: a TPDO ready 10 µs after a heartbeat took the wire goes after it."""
    hb, tpdo = _heartbeat(2), _tpdo(1)
    in_cycle, _ = _wire({(1, 0x181): 10e-6}).burst(0.0, [hb, tpdo], missing=False)
    assert in_cycle == [hb, tpdo]


@pytest.mark.parametrize("margin_us", [-5.0, 5.0])
def test_a_tpdo_delayed_past_the_deadline_is_late_just_there(margin_us: float) -> None:
    """The slack is computed from the bus timing model; a delay 5 µs short of it keeps the
    TPDO in the cycle, 5 µs past it makes it late (after the end-of-cycle frame)."""
    frames = [_tpdo(1)]
    delay = _slack_s(frames) + margin_us * 1e-6
    in_cycle, late = _wire({(1, 0x181): delay}).burst(0.0, frames, missing=False)
    assert (len(in_cycle), len(late)) == ((1, 0) if margin_us < 0 else (0, 1))


def test_a_tpdo_delayed_past_the_period_counts_in_the_next_cycle() -> None:
    w = _wire({(1, 0x181): 1.1e-3})
    first = _tpdo(1, 1)
    assert w.burst(0.0, [first], missing=False) == ([], [])
    # the next cycle's own TPDO (same delay) stays behind it: never reordered
    second = _tpdo(1, 2)
    in_cycle, late = w.burst(PERIOD, [second], missing=False)
    assert in_cycle == [first]
    assert late == []


def test_one_senders_frames_are_never_reordered() -> None:
    """Node 1's first frame is delayed 300 µs, its second not: the second waits behind the
    first; node 2's frame, undelayed, overtakes both."""
    a, b, c = (
        _tpdo(1, 1),
        can.Message(arbitration_id=0x281, data=bytes(8), is_extended_id=False),
        _tpdo(2),
    )
    w = _wire({(1, 0x181): 300e-6})
    in_cycle, _ = w.burst(0.0, [a, b, c], missing=False)
    assert in_cycle == [c, a, b]


def _governs_from(delay_us: float, *, overrun_us: float = 0.0) -> int:
    """The SYNC (after SYNC 0) from which cycle 0's RPDO governs, for an RPDO delay or a
    compute overrun of cycle 0."""
    w = _wire({(1, 0x201): delay_us * 1e-6})
    w.burst(0.0, [_tpdo(1)], missing=False, extra_compute_s=overrun_us * 1e-6)
    if w.to_node(_rpdo(1), 1):
        return 1
    for k in range(1, 10):
        w.burst(k * PERIOD, [], missing=False)
        if w.due():
            return k + 1
    raise AssertionError("never heard")


def test_rpdo_delay_staircase() -> None:
    """Below the slack to the next SYNC nothing changes; past it, each period of delay costs
    one SYNC (CiA 301: a target received after SYNC k governs from SYNC k+1)."""
    tpdo_bits = wire_bits(0x181, bytes(8), False)
    rpdo_bits = wire_bits(0x201, bytes(4), False)
    arrival = _sync_s() + (tpdo_bits + rpdo_bits) / BITRATE + 100e-6  # compute 100 µs
    slack_us = (PERIOD - arrival) * 1e6
    assert _governs_from(0.0) == 1
    assert _governs_from(slack_us - 1) == 1
    assert _governs_from(slack_us + 1) == 2
    assert _governs_from(slack_us + 1000 - 1) == 2
    assert _governs_from(slack_us + 1000 + 1) == 3


def test_overrun_staircase() -> None:
    """The master's compute overrun (the fault plan's ``overrun``) moves its RPDO as a delay of
    the same size does: below the slack nothing changes, past it each period costs one SYNC."""
    tpdo_bits = wire_bits(0x181, bytes(8), False)
    rpdo_bits = wire_bits(0x201, bytes(4), False)
    slack_us = (PERIOD - _sync_s() - (tpdo_bits + rpdo_bits) / BITRATE - 100e-6) * 1e6
    assert _governs_from(0.0, overrun_us=slack_us - 1) == 1
    assert _governs_from(0.0, overrun_us=slack_us + 1) == 2
    assert _governs_from(0.0, overrun_us=slack_us + 1000 - 1) == 2
    assert _governs_from(0.0, overrun_us=slack_us + 1000 + 1) == 3


def test_an_rpdo_computed_after_the_next_sync_does_not_hold_it() -> None:
    """Cycle 0's compute overruns past SYNC 1 (1.4 ms): its two RPDOs go behind SYNC 1, one
    after the other, and are heard after it (both arrive before SYNC 2); SYNC 1's burst is on
    the wire as early as without the overrun (the SYNC producer does not wait for a compute
    that has not ended). An RPDO whose compute ends just before SYNC 1 does hold the wire:
    SYNC 1 waits for it."""

    def tpdo_bits(cob: int) -> int:
        return wire_bits(cob, bytes(8), False)

    tpdo_s = tpdo_bits(0x181) / BITRATE
    rpdo_s = wire_bits(0x201, bytes(4), False) / BITRATE
    w = _wire()
    w.burst(0.0, [_tpdo(1), _tpdo(2)], missing=False, extra_compute_s=1.4e-3)
    assert w.to_node(_rpdo(1), 1) is False
    assert w.to_node(_rpdo(2), 2) is False
    read_end = _sync_s() + (tpdo_bits(0x181) + tpdo_bits(0x182)) / BITRATE
    rpdos_s = (wire_bits(0x201, bytes(4), False) + wire_bits(0x202, bytes(4), False)) / BITRATE
    assert w._late_busy == pytest.approx(read_end + 1.5e-3 + rpdos_s)  # one after the other
    next_tpdo = _tpdo(1)
    in_cycle, _ = w.burst(PERIOD, [next_tpdo], missing=False)
    assert in_cycle == [next_tpdo]
    assert w._busy == pytest.approx(PERIOD + _sync_s() + tpdo_s)
    assert [m.arbitration_id for m in w.due()] == [0x201, 0x202]
    # compute ending 10 µs before SYNC 1: the RPDO starts before it and holds the wire
    w = _wire()
    read_end = _sync_s() + tpdo_s
    w.burst(0.0, [_tpdo(1)], missing=False, extra_compute_s=PERIOD - read_end - 100e-6 - 10e-6)
    assert w.to_node(_rpdo(1), 1) is False  # arrives after SYNC 1: governs one SYNC later
    w.burst(PERIOD, [_tpdo(1)], missing=False)
    assert w._busy == pytest.approx(PERIOD - 10e-6 + rpdo_s + _sync_s() + tpdo_s)


def test_a_missing_tpdo_makes_the_master_wait_to_its_deadline() -> None:
    """With a TPDO known lost the master computes from its deadline: an RPDO that would have
    been in time is one SYNC late once compute_us no longer fits after the deadline."""
    compute_us = 0.5 * PERIOD * 1e6
    for missing, heard_now in ((False, True), (True, False)):
        w = _wire(compute_us=compute_us)
        w.burst(0.0, [_tpdo(1)], missing=missing)
        assert w.to_node(_rpdo(1), 1) is heard_now


def test_a_frame_delayed_past_the_period_does_not_hold_the_next_sync() -> None:
    """A TPDO delayed by 1.2 periods arrives in the next cycle, after that cycle's undelayed
    frame, which is as early as without it (the SYNC is not held)."""
    w = _wire({(1, 0x181): 1.2e-3})
    w.burst(0.0, [_tpdo(1, 1)], missing=False)
    in_cycle, late = w.burst(PERIOD, [_tpdo(2)], missing=False)
    assert [m.arbitration_id for m in in_cycle] == [0x182, 0x181]
    assert late == []
    assert w._busy == pytest.approx(PERIOD + _sync_s() + wire_bits(0x182, bytes(8), False) / 1e6)


def test_babble_starves_the_higher_identifiers_only() -> None:
    """A node babbling identifier 0x001 faster than the wire carries it: the TPDOs (0x181, ...)
    never win the wire; babbling 0x700 (above them) at the same rate, they come as without it;
    babbling 0x001 at a rate the wire carries, they come later than without it but in time."""
    frames = [_tpdo(1), _tpdo(2)]
    quiet = _wire()
    base, _ = quiet.burst(0.0, list(frames), missing=False)
    flood = _wire()
    flood.babble = [(0x001, 20_000.0)]
    in_cycle, late = flood.burst(0.0, list(frames), missing=False)
    assert (in_cycle, late) == ([], [])
    assert flood.starved == 2
    assert flood.babbled > 0
    above = _wire()
    above.babble = [(0x700, 20_000.0)]
    assert above.burst(0.0, list(frames), missing=False)[0] == base
    slow = _wire()
    slow.babble = [(0x001, 2_000.0)]
    in_cycle, _ = slow.burst(0.0, list(frames), missing=False)
    assert in_cycle == frames
    assert slow._busy > quiet._busy


@pytest.mark.parametrize("kind", ["delay", "babble", "overrun"])
def test_a_wire_model_fault_is_refused_in_realtime(kind: str) -> None:
    """``delay``, ``babble`` and ``overrun`` act on the lockstep wire model: a realtime emulator
    refuses them by name rather than run without them (``hil run`` and ``hil check`` refuse
    them before, :func:`hil.core.faults.check_mode`)."""
    import dataclasses
    from pathlib import Path

    from hil.core.config import load_scenario
    from hil.core.errors import ConfigError
    from hil.core.faults import parse_faults
    from hil.processes.emulator import Emulator

    repo = Path(__file__).resolve().parents[3]
    variant = load_scenario(repo / "scenarios" / "motor_step.toml").variants[0]
    own: dict[str, dict[str, Any]] = {
        "delay": {"node": 1, "delay_us": 100},
        "babble": {"node": 1, "can_id": 1, "rate_hz": 1e4},
        "overrun": {"extra_us": 300.0},
    }
    keys = own[kind]
    faults, problems = parse_faults([{"kind": kind, "at_s": 0.0, **keys}], "p.toml", "motor_step")
    assert problems == []
    with can.Bus(interface="virtual", channel="wire-refused") as bus:
        lockstep = Emulator(dataclasses.replace(variant, faults=faults), bus, "lockstep")
        assert lockstep.faults is not None
        with pytest.raises(ConfigError, match=rf"faults\[0\]\.kind: '{kind}' acts on the lockstep"):
            Emulator(dataclasses.replace(variant, faults=faults), bus, "realtime")


def _state(w: LockstepWire) -> tuple[object, ...]:
    """What a wire carries from cycle to cycle (the frames by identity)."""
    return (
        w._busy,
        w._rpdo_at,
        w._late_busy,
        w._seq,
        [(a, s, id(m)) for a, s, m in w._pending],
        [(a, s, id(m)) for a, s, m in w._held],
        dict(w._ready_of),
        w.late,
        w.deferred,
        w._starved_tpdo,
    )


@pytest.mark.parametrize("bitrate", [1e6, 250e3, 125e3])
def test_the_plain_path_is_the_general_path_where_no_fault_acts(bitrate: float) -> None:
    """Without a fault plan the wire takes a short path (no queues): over random cycles (TPDOs,
    heartbeats and remote frames of random lengths, in random order; a compute that may end after
    the next SYNC; slow bitrates where frames come late or in a later cycle) it returns the same
    frames in the same order and carries the same state as the general path, to the bit."""
    import random

    rng = random.Random(17)
    plain = LockstepWire(period_s=PERIOD, bitrate=bitrate, compute_s=300e-6)
    general = LockstepWire(  # a delay of none: the general path, always
        period_s=PERIOD, bitrate=bitrate, compute_s=300e-6, delay_of=lambda *_: 0.0
    )
    took_plain = plain_late = 0
    short = plain._plain_burst

    def counted(*args: Any) -> Any:
        nonlocal took_plain, plain_late
        out = short(*args)
        took_plain += out is not None
        plain_late += out is not None and bool(out[1] or plain._pending)
        return out

    plain._plain_burst = counted  # type: ignore[assignment]
    most = {1e6: 6, 250e3: 3, 125e3: 2}[bitrate]  # frames a cycle: the slow wires often fit
    for k in range(400):
        frames = []
        for node in rng.sample(range(1, 9), rng.randint(0, most)):
            cob = rng.choice((0x180, 0x280, 0x700)) + node
            remote = cob >= 0x700 and rng.random() < 0.2
            data = b"" if remote else bytes(rng.randrange(256) for _ in range(rng.randint(0, 8)))
            frames.append(
                can.Message(
                    arbitration_id=cob, data=data, is_extended_id=False, is_remote_frame=remote
                )
            )
        t = k * PERIOD
        missing = rng.random() < 0.05
        extra = rng.choice((0.0, 0.0, 0.0, 0.8e-3))
        got = plain.burst(t, frames, missing=missing, extra_compute_s=extra)
        want = general.burst(t, frames, missing=missing, extra_compute_s=extra)
        assert [list(map(id, g)) for g in got] == [list(map(id, w)) for w in want], k
        assert _state(plain) == _state(general), k
        for node in range(1, 4 if bitrate == 1e6 else 2):  # the master's RPDOs of the cycle
            rpdo = _rpdo(node)
            assert plain.to_node(rpdo, node) == general.to_node(rpdo, node), k
        assert list(map(id, plain.due())) == list(map(id, general.due())), k
        assert _state(plain) == _state(general), k
    assert took_plain > (300 if bitrate == 1e6 else 25)  # the short path was taken
    if bitrate < 1e6:  # and on the slow wires it had frames late or for a later cycle
        assert plain_late > 0
        assert plain.deferred > 0
