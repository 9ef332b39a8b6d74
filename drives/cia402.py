"""The CiA 402 drive state machine, shared by the emulated drive and the master-side client.

One transition table and one pure function :func:`next_state` decide every state change; the
device applies it to the controlword it receives, the client uses it (and
:func:`controlword_toward`, a shortest path over the same table) to decide which controlword to
send next. States are read
back from the statusword with the masks of CiA 402 (the same masks as ``canopen.profiles.p402``)::

    statusword bit   0 ready to switch on      6 switch on disabled
                     1 switched on             7 warning
                     2 operation enabled       9 remote (controlword processed from the bus)
                     3 fault                  10 target reached
                     4 voltage enabled        11 internal limit active (a target was clamped)
                     5 quick stop (active low) 12, 13 operation mode specific

    controlword bit  0 switch on    1 enable voltage   2 quick stop (active low)
                     3 enable operation   7 fault reset (rising edge)   8 halt

The numbered transitions are those of the CiA 402 state diagram::

    START -0-> NOT READY TO SWITCH ON -1-> SWITCH ON DISABLED <-7,9,10,12- ... <-15- FAULT
    SWITCH ON DISABLED -2-> READY TO SWITCH ON -3-> SWITCHED ON -4-> OPERATION ENABLED
    OPERATION ENABLED -5-> SWITCHED ON -6-> READY TO SWITCH ON, OPERATION ENABLED -8-> READY ...
    OPERATION ENABLED -11-> QUICK STOP ACTIVE -16-> OPERATION ENABLED (quick stop option 5..8)
    any -13-> FAULT REACTION ACTIVE -14-> FAULT
"""

from __future__ import annotations

import functools
from collections import deque
from enum import IntEnum
from typing import NamedTuple

from hil.core.errors import ConfigError, ProtocolError

__all__ = [
    "COMMAND_CONTROLWORD",
    "CW_ENABLE_OPERATION",
    "CW_ENABLE_VOLTAGE",
    "CW_FAULT_RESET",
    "CW_HALT",
    "CW_QUICK_STOP",
    "CW_SWITCH_ON",
    "HOLD_CONTROLWORD",
    "MODE_SUPPORT_BITS",
    "STATE_MASKS",
    "STATE_STATUSWORD",
    "SW_FAULT",
    "SW_FOLLOWING_ERROR",
    "SW_FOLLOWS_COMMAND",
    "SW_INTERNAL_LIMIT",
    "SW_OPERATION_ENABLED",
    "SW_QUICK_STOP",
    "SW_READY_TO_SWITCH_ON",
    "SW_REMOTE",
    "SW_SWITCHED_ON",
    "SW_SWITCH_ON_DISABLED",
    "SW_TARGET_REACHED",
    "SW_VOLTAGE_ENABLED",
    "SW_WARNING",
    "TRANSITIONS",
    "Cia402State",
    "Command",
    "OperationMode",
    "Transition",
    "controlword_toward",
    "decode_command",
    "is_fault",
    "next_state",
    "quick_stop_done",
    "quick_stop_stays",
    "settle",
    "settled",
    "state_from_statusword",
    "supported_modes",
]

# statusword 0x6041 bits
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
#: bit 12 in the cyclic synchronous modes: the drive follows the command value.
SW_FOLLOWS_COMMAND = 1 << 12
#: bit 13 in cyclic synchronous position mode: following error.
SW_FOLLOWING_ERROR = 1 << 13

# controlword 0x6040 bits
CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2
CW_ENABLE_OPERATION = 1 << 3
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8


class Cia402State(IntEnum):
    """The states of the CiA 402 power drive state machine."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7

    @property
    def label(self) -> str:
        """The CiA 402 name, e.g. ``"OPERATION ENABLED"`` (as ``canopen.BaseNode402.state``)."""
        return self.name.replace("_", " ")

    @property
    def power_enabled(self) -> bool:
        """True where the power stage may apply torque."""
        return self in _POWERED


_POWERED = frozenset(
    {
        Cia402State.OPERATION_ENABLED,
        Cia402State.QUICK_STOP_ACTIVE,
        Cia402State.FAULT_REACTION_ACTIVE,
    }
)

S = Cia402State

#: state -> (mask, value) of the statusword (CiA 402 table 30, as canopen's ``SW_MASK``).
STATE_MASKS: dict[Cia402State, tuple[int, int]] = {
    S.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    S.SWITCH_ON_DISABLED: (0x4F, 0x40),
    S.READY_TO_SWITCH_ON: (0x6F, 0x21),
    S.SWITCHED_ON: (0x6F, 0x23),
    S.OPERATION_ENABLED: (0x6F, 0x27),
    S.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    S.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    S.FAULT: (0x4F, 0x08),
}

#: state -> the state bits 0..6 the emulated drive reports (voltage enabled once initialised,
#: quick stop bit high where it is not active).
STATE_STATUSWORD: dict[Cia402State, int] = {
    S.NOT_READY_TO_SWITCH_ON: 0x0000,
    S.SWITCH_ON_DISABLED: SW_SWITCH_ON_DISABLED | SW_VOLTAGE_ENABLED,
    S.READY_TO_SWITCH_ON: SW_READY_TO_SWITCH_ON | SW_QUICK_STOP | SW_VOLTAGE_ENABLED,
    S.SWITCHED_ON: SW_READY_TO_SWITCH_ON | SW_SWITCHED_ON | SW_QUICK_STOP | SW_VOLTAGE_ENABLED,
    S.OPERATION_ENABLED: 0x07 | SW_QUICK_STOP | SW_VOLTAGE_ENABLED,
    S.QUICK_STOP_ACTIVE: 0x07 | SW_VOLTAGE_ENABLED,
    S.FAULT_REACTION_ACTIVE: 0x0F | SW_VOLTAGE_ENABLED,
    S.FAULT: SW_FAULT | SW_VOLTAGE_ENABLED,
}


_FAULT_MASK, _FAULT_VALUE = STATE_MASKS[S.FAULT]
_QUICK_STOP_MASK, _QUICK_STOP_VALUE = STATE_MASKS[S.QUICK_STOP_ACTIVE]


def is_fault(statusword: int) -> bool:
    """True where the statusword reports FAULT (bits 0..3 and 6 under the mask 0x4F are 0x08).

    FAULT REACTION ACTIVE (0x0F under the same mask) is not FAULT: the drive is still braking.
    """
    return statusword & _FAULT_MASK == _FAULT_VALUE


def quick_stop_done(statusword: int) -> bool:
    """True where the statusword reports QUICK STOP ACTIVE with bit 10 (target reached) set.

    A drive whose quick stop option code (0x605A) is 5..8 stays in QUICK STOP ACTIVE after its
    braking ramp and sets bit 10 once it is at rest: the stop is done. (With the options 1..4 the
    drive leaves for SWITCH ON DISABLED instead; a master tests that state itself.)
    """
    return (
        statusword & _QUICK_STOP_MASK == _QUICK_STOP_VALUE and statusword & SW_TARGET_REACHED != 0
    )


def state_from_statusword(statusword: int) -> Cia402State:
    """The state a statusword reports.

    Raises
    ------
    ProtocolError
        The state bits match no CiA 402 state.
    """
    for state, (mask, value) in STATE_MASKS.items():
        if statusword & mask == value:
            return state
    raise ProtocolError(f"statusword 0x{statusword:04X} matches no CiA 402 state")


class Command(IntEnum):
    """Device control commands encoded in the controlword (CiA 402 table 27)."""

    DISABLE_VOLTAGE = 0
    QUICK_STOP = 1
    SHUTDOWN = 2
    SWITCH_ON = 3
    ENABLE_OPERATION = 4
    FAULT_RESET = 5
    #: bit 7 held high (no edge) with the bits of shutdown / switch on / enable operation: CiA 402
    #: defines those commands with bit 7 = 0, so nothing happens until the master clears bit 7.
    NONE = 6


#: The canonical controlword of each command (what a master sends).
COMMAND_CONTROLWORD: dict[Command, int] = {
    Command.DISABLE_VOLTAGE: 0x0000,
    Command.QUICK_STOP: 0x0002,
    Command.SHUTDOWN: 0x0006,
    Command.SWITCH_ON: 0x0007,
    Command.ENABLE_OPERATION: 0x000F,
    Command.FAULT_RESET: 0x0080,
}

#: The controlword that keeps a state (what a master sends while it waits).
HOLD_CONTROLWORD: dict[Cia402State, int] = {
    S.NOT_READY_TO_SWITCH_ON: 0x0000,
    S.SWITCH_ON_DISABLED: 0x0000,
    S.READY_TO_SWITCH_ON: 0x0006,
    S.SWITCHED_ON: 0x0007,
    S.OPERATION_ENABLED: 0x000F,
    S.QUICK_STOP_ACTIVE: 0x0002,
    S.FAULT_REACTION_ACTIVE: 0x0000,
    S.FAULT: 0x0000,
}


def decode_command(controlword: int, previous_controlword: int = 0) -> Command:
    """The command a controlword gives, bit 7 counting only on its rising edge.

    Priority as in CiA 402 table 27: fault reset (edge) > disable voltage (bit 1 low) > quick stop
    (bit 2 low) > shutdown (bit 0 low) > switch on (bit 3 low) > enable operation. The commands that
    take power away (disable voltage, quick stop) act whatever bit 7 is; those that give power need
    bit 7 low (:attr:`Command.NONE` while it is held high after a fault reset).
    """
    if controlword & CW_FAULT_RESET and not previous_controlword & CW_FAULT_RESET:
        return Command.FAULT_RESET
    if not controlword & CW_ENABLE_VOLTAGE:
        return Command.DISABLE_VOLTAGE
    if not controlword & CW_QUICK_STOP:
        return Command.QUICK_STOP
    if controlword & CW_FAULT_RESET:
        return Command.NONE
    if not controlword & CW_SWITCH_ON:
        return Command.SHUTDOWN
    if not controlword & CW_ENABLE_OPERATION:
        return Command.SWITCH_ON
    return Command.ENABLE_OPERATION


class Transition(NamedTuple):
    """One commanded edge of the state diagram."""

    number: int
    target: Cia402State
    #: True where the edge depends on a parameter (16: quick stop option 5..8); planners skip it.
    conditional: bool = False


C = Command

#: (state, command) -> transition, for the transitions a controlword command triggers.
TRANSITIONS: dict[tuple[Cia402State, Command], Transition] = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): Transition(2, S.READY_TO_SWITCH_ON),
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): Transition(3, S.SWITCHED_ON),
    # "switch on + enable operation" from READY TO SWITCH ON: 3, then 4 at once (see settle()).
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): Transition(3, S.SWITCHED_ON),
    (S.SWITCHED_ON, C.ENABLE_OPERATION): Transition(4, S.OPERATION_ENABLED),
    (S.OPERATION_ENABLED, C.SWITCH_ON): Transition(5, S.SWITCHED_ON),
    (S.SWITCHED_ON, C.SHUTDOWN): Transition(6, S.READY_TO_SWITCH_ON),
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): Transition(7, S.SWITCH_ON_DISABLED),
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): Transition(7, S.SWITCH_ON_DISABLED),
    (S.OPERATION_ENABLED, C.SHUTDOWN): Transition(8, S.READY_TO_SWITCH_ON),
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): Transition(9, S.SWITCH_ON_DISABLED),
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): Transition(10, S.SWITCH_ON_DISABLED),
    (S.SWITCHED_ON, C.QUICK_STOP): Transition(10, S.SWITCH_ON_DISABLED),
    (S.OPERATION_ENABLED, C.QUICK_STOP): Transition(11, S.QUICK_STOP_ACTIVE),
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): Transition(12, S.SWITCH_ON_DISABLED),
    (S.FAULT, C.FAULT_RESET): Transition(15, S.SWITCH_ON_DISABLED),
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION): Transition(16, S.OPERATION_ENABLED, True),
}


def quick_stop_stays(quick_stop_option: int) -> bool:
    """True for quick stop option codes 5..8 (0x605A): stay in QUICK STOP ACTIVE after the stop."""
    return 5 <= quick_stop_option <= 8


def next_state(
    state: Cia402State,
    controlword: int,
    *,
    previous_controlword: int = 0,
    fault: bool = False,
    standstill: bool = False,
    quick_stop_option: int = 2,
    fault_reaction_option: int = 2,
) -> Cia402State:
    """One step of the state machine (pure).

    Parameters
    ----------
    state : Cia402State
        Current state.
    controlword : int
        Controlword now in force (0x6040).
    previous_controlword : int
        Controlword before it; fault reset acts on the rising edge of bit 7 only.
    fault : bool
        A fault cause is present: from any state but FAULT REACTION ACTIVE and FAULT the drive
        enters FAULT REACTION ACTIVE (13), and FAULT is not left while it stays (15 is refused).
    standstill : bool
        The motor has come to rest: ends a fault reaction (14) and a quick stop with option 1..4
        (12).
    quick_stop_option : int
        0x605A. 0: the drive function is disabled at once (QUICK STOP ACTIVE -> SWITCH ON
        DISABLED without waiting), 1..4 ramp down then SWITCH ON DISABLED, 5..8 ramp down and stay
        (16 allowed).
    fault_reaction_option : int
        0x605E. 0: disable the drive function at once (FAULT REACTION ACTIVE -> FAULT without
        waiting for standstill); otherwise brake to standstill first.

    Returns
    -------
    Cia402State
        The next state (``state`` itself when nothing applies).
    """
    if state is S.NOT_READY_TO_SWITCH_ON:
        return S.SWITCH_ON_DISABLED  # 1: initialisation done
    if fault and state is not S.FAULT_REACTION_ACTIVE and state is not S.FAULT:
        return S.FAULT_REACTION_ACTIVE  # 13
    if state is S.FAULT_REACTION_ACTIVE:
        return S.FAULT if standstill or fault_reaction_option == 0 else state  # 14
    command = decode_command(controlword, previous_controlword)
    if state is S.FAULT:
        if command is C.FAULT_RESET and not fault:
            return S.SWITCH_ON_DISABLED  # 15
        return state
    if state is S.QUICK_STOP_ACTIVE:
        if command is C.DISABLE_VOLTAGE:
            return S.SWITCH_ON_DISABLED  # 12 (commanded)
        if not quick_stop_stays(quick_stop_option):
            return S.SWITCH_ON_DISABLED if standstill or quick_stop_option == 0 else state  # 12
        if command is C.ENABLE_OPERATION:
            return S.OPERATION_ENABLED  # 16
        return state
    transition = TRANSITIONS.get((state, command))
    return state if transition is None else transition.target


def settle(
    state: Cia402State,
    controlword: int,
    *,
    previous_controlword: int = 0,
    fault: bool = False,
    standstill: bool = False,
    quick_stop_option: int = 2,
    fault_reaction_option: int = 2,
) -> Cia402State:
    """Apply :func:`next_state` until the state no longer changes (pure).

    A drive processes a controlword to the end within one cycle: "switch on + enable operation"
    (0x000F) in READY TO SWITCH ON gives OPERATION ENABLED (transitions 3 and 4). The rising edge
    of bit 7 counts once.
    """
    previous = previous_controlword
    for _ in range(len(S)):
        new = next_state(
            state,
            controlword,
            previous_controlword=previous,
            fault=fault,
            standstill=standstill,
            quick_stop_option=quick_stop_option,
            fault_reaction_option=fault_reaction_option,
        )
        previous = controlword
        if new is state:
            return state
        state = new
    return state


@functools.lru_cache(maxsize=4096, typed=True)  # typed: a state and its int are two keys
def settled(
    state: Cia402State,
    controlword: int,
    previous_controlword: int,
    fault: bool,
    standstill: bool,
    quick_stop_option: int,
    fault_reaction_option: int,
) -> Cia402State:
    """:func:`settle`, its arguments positional, memoised (it is pure): an emulated drive calls
    it at every SYNC, nearly always with the arguments of the SYNC before (1.2 -> 0.2 us, timeit;
    the arguments are a handful of small integers, so the cache stays small)."""
    return settle(
        state,
        controlword,
        previous_controlword=previous_controlword,
        fault=fault,
        standstill=standstill,
        quick_stop_option=quick_stop_option,
        fault_reaction_option=fault_reaction_option,
    )


def _plan() -> dict[tuple[Cia402State, Cia402State], Command]:
    """Breadth-first search over the unconditional commanded transitions."""
    edges: dict[Cia402State, list[tuple[Command, Cia402State]]] = {s: [] for s in S}
    for (source, command), transition in TRANSITIONS.items():
        if not transition.conditional and command is not C.FAULT_RESET:
            edges[source].append((command, transition.target))
    plan: dict[tuple[Cia402State, Cia402State], Command] = {}
    for source in S:
        seen = {source}
        queue: deque[tuple[Cia402State, Command]] = deque(
            (target, command) for command, target in edges[source]
        )
        while queue:
            here, first = queue.popleft()
            if here in seen:
                continue
            seen.add(here)
            plan[(source, here)] = first
            queue.extend((target, first) for _, target in edges[here])
    return plan


_PLAN = _plan()
_COMMANDABLE = frozenset(
    {
        S.SWITCH_ON_DISABLED,
        S.READY_TO_SWITCH_ON,
        S.SWITCHED_ON,
        S.OPERATION_ENABLED,
        S.QUICK_STOP_ACTIVE,
    }
)


def controlword_toward(
    state: Cia402State, target: Cia402State, previous_controlword: int = 0
) -> int:
    """The controlword to send now to move from ``state`` toward ``target`` (pure).

    The first command of the shortest path over :data:`TRANSITIONS` (conditional edges left out,
    so QUICK STOP ACTIVE goes through SWITCH ON DISABLED). In FAULT it gives the fault reset edge:
    0x0080, or 0x0000 first when ``previous_controlword`` still has bit 7 set. In states a master
    cannot leave by command (NOT READY TO SWITCH ON, FAULT REACTION ACTIVE) and in ``target``
    itself it gives :data:`HOLD_CONTROLWORD`.

    Raises
    ------
    ConfigError
        ``target`` cannot be reached by commands (FAULT, FAULT REACTION ACTIVE, NOT READY TO
        SWITCH ON).
    """
    if target not in _COMMANDABLE:
        raise ConfigError(f"CiA 402 state {target.label} cannot be reached by a controlword")
    if state is target:
        return HOLD_CONTROLWORD[state]
    if state is S.FAULT:
        return 0x0000 if previous_controlword & CW_FAULT_RESET else CW_FAULT_RESET
    command = _PLAN.get((state, target))
    if command is None:
        return HOLD_CONTROLWORD[state]
    return COMMAND_CONTROLWORD[command]


class OperationMode(IntEnum):
    """Modes of operation (0x6060 / 0x6061)."""

    NO_MODE = 0
    PROFILE_POSITION = 1
    VELOCITY = 2
    PROFILE_VELOCITY = 3
    PROFILE_TORQUE = 4
    HOMING = 6
    INTERPOLATED_POSITION = 7
    CYCLIC_SYNCHRONOUS_POSITION = 8
    CYCLIC_SYNCHRONOUS_VELOCITY = 9
    CYCLIC_SYNCHRONOUS_TORQUE = 10

    @property
    def label(self) -> str:
        """The name ``canopen.BaseNode402.op_mode`` uses, e.g. ``"CYCLIC SYNCHRONOUS TORQUE"``."""
        return self.name.replace("_", " ").replace("PROFILE ", "PROFILED ")


#: mode -> its bit in 0x6502 "supported drive modes".
MODE_SUPPORT_BITS: dict[OperationMode, int] = {
    OperationMode.PROFILE_POSITION: 1 << 0,
    OperationMode.VELOCITY: 1 << 1,
    OperationMode.PROFILE_VELOCITY: 1 << 2,
    OperationMode.PROFILE_TORQUE: 1 << 3,
    OperationMode.HOMING: 1 << 5,
    OperationMode.INTERPOLATED_POSITION: 1 << 6,
    OperationMode.CYCLIC_SYNCHRONOUS_POSITION: 1 << 7,
    OperationMode.CYCLIC_SYNCHRONOUS_VELOCITY: 1 << 8,
    OperationMode.CYCLIC_SYNCHRONOUS_TORQUE: 1 << 9,
}


def supported_modes(word: int) -> frozenset[OperationMode]:
    """The modes a 0x6502 value advertises."""
    return frozenset(mode for mode, bit in MODE_SUPPORT_BITS.items() if word & bit)
