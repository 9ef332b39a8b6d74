"""The shared CiA 402 state machine: table, next_state, settle, planning, statusword masks."""

from __future__ import annotations

import pytest
from canopen.profiles.p402 import OperationMode as P402Mode
from canopen.profiles.p402 import State402

from drives.cia402 import (
    COMMAND_CONTROLWORD,
    HOLD_CONTROLWORD,
    MODE_SUPPORT_BITS,
    STATE_MASKS,
    STATE_STATUSWORD,
    TRANSITIONS,
    Cia402State,
    Command,
    OperationMode,
    controlword_toward,
    decode_command,
    next_state,
    settle,
    settled,
    state_from_statusword,
    supported_modes,
)
from hil.core.errors import ConfigError, ProtocolError

S = Cia402State


def test_masks_are_canopens() -> None:
    assert {s.label: m for s, m in STATE_MASKS.items()} == State402.SW_MASK


@pytest.mark.parametrize("state", list(S))
def test_statusword_of_each_state_reads_back(state: Cia402State) -> None:
    assert state_from_statusword(STATE_STATUSWORD[state]) is state
    assert state_from_statusword(STATE_STATUSWORD[state] | 0xFF80) is state  # other bits ignored


def test_unknown_statusword_is_an_error() -> None:
    with pytest.raises(ProtocolError, match="0x0001 matches no CiA 402 state"):
        state_from_statusword(0x0001)


@pytest.mark.parametrize(
    ("controlword", "previous", "command"),
    [
        (0x0000, 0, Command.DISABLE_VOLTAGE),
        (0x0001, 0, Command.DISABLE_VOLTAGE),
        (0x0002, 0, Command.QUICK_STOP),
        (0x000B, 0, Command.QUICK_STOP),
        (0x0006, 0, Command.SHUTDOWN),
        (0x000E, 0, Command.SHUTDOWN),
        (0x0007, 0, Command.SWITCH_ON),
        (0x000F, 0, Command.ENABLE_OPERATION),
        (0x010F, 0, Command.ENABLE_OPERATION),
        (0x0080, 0x0000, Command.FAULT_RESET),
        (0x0080, 0x0080, Command.DISABLE_VOLTAGE),  # no edge: bit 7 held high
        (0x008F, 0x008F, Command.NONE),  # bit 7 held high: no power-on command
        (0x0086, 0x0000, Command.FAULT_RESET),
    ],
)
def test_decode_command(controlword: int, previous: int, command: Command) -> None:
    assert decode_command(controlword, previous) is command


@pytest.mark.parametrize(("key", "transition"), list(TRANSITIONS.items()))
def test_each_commanded_transition(key: tuple[Cia402State, Command], transition: object) -> None:
    state, command = key
    word = COMMAND_CONTROLWORD[command]
    got = next_state(state, word, previous_controlword=0, quick_stop_option=6)
    assert got is TRANSITIONS[key].target


def test_transition_16_needs_quick_stop_option_5_to_8() -> None:
    qsa = S.QUICK_STOP_ACTIVE
    assert next_state(qsa, 0x0F, quick_stop_option=2) is qsa
    assert next_state(qsa, 0x0F, quick_stop_option=5) is S.OPERATION_ENABLED


def test_quick_stop_ends_at_standstill_for_options_1_to_4() -> None:
    qsa = S.QUICK_STOP_ACTIVE
    assert next_state(qsa, 0x02, quick_stop_option=2, standstill=False) is qsa
    assert next_state(qsa, 0x02, quick_stop_option=2, standstill=True) is S.SWITCH_ON_DISABLED
    assert next_state(qsa, 0x02, quick_stop_option=6, standstill=True) is qsa
    assert next_state(qsa, 0x02, quick_stop_option=0) is S.SWITCH_ON_DISABLED


def test_fault_path() -> None:
    for state in (S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
        assert next_state(state, 0x0F, fault=True) is S.FAULT_REACTION_ACTIVE
    fra = S.FAULT_REACTION_ACTIVE
    assert next_state(fra, 0, standstill=False) is fra
    assert next_state(fra, 0, standstill=True) is S.FAULT
    assert next_state(fra, 0, fault_reaction_option=0) is S.FAULT


def test_fault_reset_only_on_rising_edge_and_only_without_cause() -> None:
    f = S.FAULT
    assert next_state(f, 0x80, previous_controlword=0x00) is S.SWITCH_ON_DISABLED
    assert next_state(f, 0x80, previous_controlword=0x80) is f  # held high: no edge
    assert next_state(f, 0x80, previous_controlword=0x00, fault=True) is f  # cause present
    assert next_state(f, 0x0F, previous_controlword=0x00) is f


def test_settle_processes_switch_on_and_enable_at_once() -> None:
    assert settle(S.READY_TO_SWITCH_ON, 0x0F) is S.OPERATION_ENABLED
    assert settle(S.NOT_READY_TO_SWITCH_ON, 0x00) is S.SWITCH_ON_DISABLED
    assert settle(S.SWITCH_ON_DISABLED, 0x0F) is S.SWITCH_ON_DISABLED  # needs shutdown first
    # the edge counts once: FAULT -> SWITCH ON DISABLED, not further
    assert settle(S.FAULT, 0x86, previous_controlword=0) is S.SWITCH_ON_DISABLED


def test_settled_is_settle_memoised() -> None:
    """The drive's SYNC calls the memoised twin: every state, controlword edge, fault, standstill
    and option gives what settle() gives, the second time from the cache."""
    settled.cache_clear()
    cases = [
        (state, cw, prev, fault, still, qs, fr)
        for state in S
        for cw in (0x00, 0x06, 0x07, 0x0F, 0x02, 0x80, 0x8F, 0x10F)
        for prev in (0x00, 0x80)
        for fault in (False, True)
        for still in (False, True)
        for qs, fr in ((0, 0), (2, 2), (6, 1))
    ]
    for _ in range(2):
        for state, cw, prev, fault, still, qs, fr in cases:
            want = settle(
                state,
                cw,
                previous_controlword=prev,
                fault=fault,
                standstill=still,
                quick_stop_option=qs,
                fault_reaction_option=fr,
            )
            assert settled(state, cw, prev, fault, still, qs, fr) is want
    info = settled.cache_info()
    assert info.hits == info.misses == len(cases)


COMMANDABLE = [
    S.SWITCH_ON_DISABLED,
    S.READY_TO_SWITCH_ON,
    S.SWITCHED_ON,
    S.OPERATION_ENABLED,
    S.QUICK_STOP_ACTIVE,
]


@pytest.mark.parametrize("target", COMMANDABLE)
@pytest.mark.parametrize("start", [*COMMANDABLE, S.FAULT])
def test_controlword_toward_reaches_every_target(start: Cia402State, target: Cia402State) -> None:
    """A master following controlword_toward on a drive following next_state gets there."""
    state, previous = start, 0x0080
    for _ in range(8):
        if state is target:
            break
        word = controlword_toward(state, target, previous)
        state = next_state(state, word, previous_controlword=previous)
        previous = word
    assert state is target
    assert controlword_toward(target, target) == HOLD_CONTROLWORD[target]


def test_controlword_toward_refuses_unreachable_targets() -> None:
    for target in (S.FAULT, S.FAULT_REACTION_ACTIVE, S.NOT_READY_TO_SWITCH_ON):
        with pytest.raises(ConfigError, match="cannot be reached"):
            controlword_toward(S.SWITCH_ON_DISABLED, target)


def test_modes_match_canopen() -> None:
    for mode, bit in MODE_SUPPORT_BITS.items():
        assert P402Mode.SUPPORTED[mode.label] == bit
        assert P402Mode.NAME2CODE[mode.label] == mode
    assert supported_modes(0x380) == {
        OperationMode.CYCLIC_SYNCHRONOUS_POSITION,
        OperationMode.CYCLIC_SYNCHRONOUS_VELOCITY,
        OperationMode.CYCLIC_SYNCHRONOUS_TORQUE,
    }
