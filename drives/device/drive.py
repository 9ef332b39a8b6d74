"""The emulated CiA 402 servo drive: CiA 301 node plus the drive profile.

Cycle at each SYNC (PRE-OPERATIONAL or OPERATIONAL): RPDO data received after the previous SYNC is
latched (OPERATIONAL), the plant is sampled (``sample() -> Actuals``), the state machine runs on the
controlword in force (:func:`drives.cia402.settle`), the targets are clamped, the statusword and
:attr:`Cia402Drive.command` are recomputed, then the TPDOs go out. So a target received after SYNC
k governs the physics from SYNC k+1, and the TPDO at SYNC k+1 reports the state it produced.
The same processing (sample included) runs at once on an SDO write of a process object
(controlword, targets, limits, options), on a loss of connection, and at every ``tick`` while the
drive brakes.

Profile behaviour (CiA 402):

* controlword 0x6040 / statusword 0x6041 as in :mod:`drives.cia402`; fault reset on the rising edge
  of bit 7 only, refused while a fault cause is present (plant fault, lost connection);
* modes 0x6060 / 0x6061: 10 CST, 9 CSV, 8 CSP (0x6502 = 0x380), and 0 (no mode: enabled, no
  torque); another value is refused (0x06090030);
* targets beyond their limits are clamped and bit 11 set while in OPERATION ENABLED: 0x6071 to
  +-0x6072, 0x60FF to +-0x607F, 0x607A to the software limits 0x607D; in CST, as common drives
  do, no torque outward at or beyond a software limit 0x607D (position actual 0x6064 at or past
  it, torque toward it) nor beyond 0x607F (velocity actual 0x606C past it, torque along it):
  the target torque is cut to 0 and bit 11 set;
* bit 10 target reached: CSP |0x607A - 0x6064| <= 0x6067, CSV |0x60FF - 0x606C| <= 0x606D, CST
  not defined (0); while stopping (halt, quick stop, fault reaction): at standstill
  (|0x606C| <= 0x606F);
* bit 12 (CSx): the drive follows the command value; bit 13 (CSP): following error beyond 0x6065
  (0xFFFFFFFF: off); bit 7 warning while an error is active outside FAULT;
* quick stop 0x605A (0 disable drive function, 1/5 slow down ramp 0x6084, 2/6 quick stop ramp
  0x6085, 3/4/7/8 at the torque limit; 1..4 end in SWITCH ON DISABLED, 5..8 stay in QUICK STOP
  ACTIVE), fault reaction 0x605E (0 free wheel, 1 0x6084, 2 0x6085, 3/4 torque limit), halt 0x605D
  (bit 8: 1 0x6084, 2 0x6085, 3/4 torque limit; stays in OPERATION ENABLED);
* abort connection 0x6007 (0 no action, 1 fault, 2 disable voltage, 3 quick stop), applied when the
  heartbeat, the SYNC or an RPDO deadline is lost, when NMT STOPPED is entered and on reset
  communication, if the power stage is on at the time (in the other states there is nothing to
  stop). 0x605C "disable operation option" is not offered: transitions 5, 8 and 9 switch the power
  stage off at once (option 0);
* a stop that has not reached standstill after ``stop_timeout_s`` ends as if it had (the power
  stage goes off), so a drive never holds a braking torque forever when no sample shows rest;
* scaling objects (0x6075, 0x6076, 0x608F, 0x6091) are refused (0x08000022) while the power stage
  is on;
* 0x2001 fault injection (manufacturer specific, write-only): a non-zero CiA 402 error code is a
  fault cause as if the power stage had detected it, 0 removes the cause (the master still has
  to reset the fault). It lets a master or a test exercise the fault path over the bus;
* 0x2002 clock mode (manufacturer specific, UNSIGNED8, read-only;
  :data:`drives.objects.CLOCK_MODES`): 0 the drive runs on the wall clock, 1 on simulated time
  advanced by SYNC (lockstep). A power-on parameter (the emulator sets it), so that a master can
  refuse a partner on the other clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import ClassVar

import can
from canopen.sdo import SdoAbortedError
from canopen.sdo.constants import (
    ABORT_APPLICATION_DEVICE_STATE,
    ABORT_INVALID_VALUE,
    ABORT_LENGTH_TOO_HIGH,
    ABORT_MAXIMUM_LESS_THAN_MINIMUM,
)

from drives.cia402 import (
    CW_HALT,
    STATE_STATUSWORD,
    SW_FOLLOWING_ERROR,
    SW_FOLLOWS_COMMAND,
    SW_INTERNAL_LIMIT,
    SW_REMOTE,
    SW_TARGET_REACHED,
    SW_WARNING,
    Cia402State,
    OperationMode,
    settled,
)
from drives.device._store import Key, Value
from drives.device.node import CanopenNode
from drives.process_image import Actuals, DriveCommand
from hil.core.errors import ConfigError

__all__ = ["APPLICATION_TAG_MAX", "SUPPORTED_MODES", "Cia402Drive"]

S = Cia402State
M = OperationMode

#: modes 0x6060 accepts.
SUPPORTED_MODES = frozenset(
    {
        M.NO_MODE,
        M.CYCLIC_SYNCHRONOUS_POSITION,
        M.CYCLIC_SYNCHRONOUS_VELOCITY,
        M.CYCLIC_SYNCHRONOUS_TORQUE,
    }
)
_MODE_VALUES = frozenset(int(m) for m in SUPPORTED_MODES)
_MODE_OF = {int(m): m for m in M}  # a dict lookup: M(value) costs 0.6 µs per SYNC
#: longest application tag 0x2000 (characters).
APPLICATION_TAG_MAX = 32

_AT_REST = Actuals()
_SCALING = frozenset({0x6075, 0x6076, 0x608F, 0x6091})
_PROCESS = frozenset(
    {0x6040, 0x6060, 0x6071, 0x6072, 0x607A, 0x607D, 0x607F, 0x60FF, 0x605A, 0x605D, 0x605E}
    | {0x6065, 0x6067, 0x606D, 0x606F, 0x6084, 0x6085}
)
_ACTUALS = frozenset({0x6064, 0x606C, 0x6077, 0x6078})
_FAULT_CAUSE = "fault"


def _wrap(value: int, bits: int) -> int:
    """Two's complement wrap into a signed ``bits``-bit integer (what a drive's counter does)."""
    half = 1 << (bits - 1)
    return ((value + half) % (1 << bits)) - half


def _saturate16(value: int) -> int:
    return -32768 if value < -32768 else 32767 if value > 32767 else value


class Cia402Drive(CanopenNode):
    """An emulated CiA 402 servo drive on an injected clock.

    Parameters
    ----------
    node_id : int
        1..127.
    clock : callable ``() -> float``
        Injected clock, seconds (see :class:`~drives.device.node.CanopenNode`).
    send : callable ``(can.Message) -> None``
        Transmits one frame.
    sample : callable ``() -> Actuals``, optional
        The plant (see :mod:`drives.process_image`); a motor at rest by default.
    eds : str or Path, optional
        EDS to build the object dictionary from (default: :func:`drives.eds_path` ``("drive")``).
    parameters : mapping, optional
        Power-on values, e.g. ``{0x6076: 2300, 0x6072: 2500, (0x608F, 1): 65536}``.
    stop_timeout_s : float
        Longest stop (quick stop, fault reaction) before the power stage goes off regardless.

    Raises
    ------
    ConfigError
        Bad argument or parameter (names the field).
    """

    EDS_KIND: ClassVar[str] = "drive"

    def __init__(
        self,
        node_id: int,
        *,
        clock: Callable[[], float],
        send: Callable[[can.Message], None],
        sample: Callable[[], Actuals] | None = None,
        eds: str | Path | None = None,
        parameters: Mapping[int | Key, Value] | None = None,
        stop_timeout_s: float = 10.0,
    ) -> None:
        if not (isinstance(stop_timeout_s, (int, float)) and 0 < stop_timeout_s < math.inf):
            raise ConfigError(f"stop_timeout_s (={stop_timeout_s!r}) must be a finite number > 0")
        if sample is not None and not callable(sample):
            raise ConfigError("sample must be a callable returning Actuals")
        self._sample: Callable[[], Actuals] = sample if sample is not None else (lambda: _AT_REST)
        self._stop_timeout = float(stop_timeout_s)
        self._state = S.NOT_READY_TO_SWITCH_ON
        self._prev_cw = 0
        self._plant_fault = 0
        self._injected_fault = 0
        self._fault_code = 0
        self._connection_cause: str | None = None
        self._stop_since: float | None = None
        self._command = DriveCommand()
        super().__init__(node_id, clock=clock, send=send, eds=eds, parameters=parameters)

    # ------------------------------------------------------------------ public
    @property
    def state(self) -> Cia402State:
        """CiA 402 state."""
        return self._state

    @property
    def command(self) -> DriveCommand:
        """What the physics must apply until the next update (see :class:`DriveCommand`)."""
        return self._command

    @property
    def statusword(self) -> int:
        """0x6041 as last computed."""
        return int(self._values[(0x6041, 0)])

    def inject_fault(self, code: int, now: float) -> None:
        """What a write of ``code`` to 0x2001 does, from the drive's own side (a fault plan's
        ``drive_fault``): a non-zero CiA 402 error code is a fault cause (EMCY, 0x603F, FAULT by
        0x605E), 0 removes the cause (the fault stays until reset)."""
        self._app_written(0x2001, 0, int(code), now)

    # ------------------------------------------------------------ profile hooks
    def _app_reset(self) -> None:
        self._state = S.NOT_READY_TO_SWITCH_ON
        self._prev_cw = 0
        self._plant_fault = 0
        self._injected_fault = 0
        self._fault_code = 0
        self._connection_cause = None
        self._stop_since = None

    def _app_boot(self, now: float) -> None:
        self._process(now)

    def _app_sync(self, now: float) -> None:
        self._process(now)

    def _app_rpdo_applied(self, now: float) -> None:
        self._process(now)

    def _app_tick(self, now: float) -> None:
        if self._stop_since is not None:
            self._process(now)

    def _app_connection_lost(self, code: int, cause: str | None, now: float) -> None:
        if not self._state.power_enabled or self._state is S.FAULT_REACTION_ACTIVE:
            return
        option = self._values[(0x6007, 0)]
        if option == 1:
            self._connection_cause = cause
            self._enter_fault(code, now)
        elif option == 2:
            self._state = S.SWITCH_ON_DISABLED
        elif option == 3 and self._state is S.OPERATION_ENABLED:
            self._state = S.QUICK_STOP_ACTIVE
        self._process(now)

    def _app_validate(self, index: int, subindex: int, value: Value) -> None:
        if index == 0x6060 and value not in SUPPORTED_MODES:
            raise SdoAbortedError(ABORT_INVALID_VALUE)
        if index in _SCALING and self._state.power_enabled:
            raise SdoAbortedError(ABORT_APPLICATION_DEVICE_STATE)
        if index == 0x607D:
            low = value if subindex == 1 else self._values[(0x607D, 1)]
            high = value if subindex == 2 else self._values[(0x607D, 2)]
            if low > high:
                raise SdoAbortedError(ABORT_MAXIMUM_LESS_THAN_MINIMUM)
        if index == 0x2000 and len(value) > APPLICATION_TAG_MAX:
            raise SdoAbortedError(ABORT_LENGTH_TOO_HIGH)

    def _app_written(self, index: int, subindex: int, value: Value, now: float) -> None:
        if index == 0x2001:
            self._injected_fault = int(value)
            self._process(now)
        elif index in _PROCESS:
            self._process(now)

    def _app_reading(self, index: int, subindex: int) -> None:
        if index in _ACTUALS:
            self._sample_actuals()

    # ---------------------------------------------------------------- cycle
    def _sample_actuals(self) -> None:
        actuals = self._sample()
        v = self._values
        v[(0x6064, 0)] = _wrap(actuals.position_inc, 32)
        v[(0x606C, 0)] = _wrap(actuals.velocity_inc_s, 32)
        v[(0x6077, 0)] = _saturate16(actuals.torque_permille)
        v[(0x6078, 0)] = _saturate16(actuals.current_permille)
        self._plant_fault = actuals.fault_code

    def _enter_fault(self, code: int, now: float) -> None:
        if self._state is S.FAULT_REACTION_ACTIVE or self._state is S.FAULT:
            return
        self._fault_code = code
        self._values[(0x603F, 0)] = code
        self._state = S.FAULT_REACTION_ACTIVE  # transition 13
        self._stop_since = now

    def _fault_present(self) -> bool:
        if self._plant_fault or self._injected_fault:
            return True
        cause = self._connection_cause
        return cause is not None and self._error_active(cause)

    def _process(self, now: float) -> None:
        """Sample the plant, run the state machine, recompute statusword and command."""
        self._sample_actuals()
        v = self._values
        detected = self._plant_fault or self._injected_fault
        if detected:
            self._raise_application_error(_FAULT_CAUSE, detected)
            self._enter_fault(detected, now)
        cw = v[(0x6040, 0)]
        stop_expired = self._stop_since is not None and now - self._stop_since >= self._stop_timeout
        standstill = abs(v[(0x606C, 0)]) <= v[(0x606F, 0)] or stop_expired
        old = self._state
        qs_option, fault_option = v[(0x605A, 0)], v[(0x605E, 0)]
        new = settled(
            old, cw, self._prev_cw, self._fault_present(), standstill, qs_option, fault_option
        )
        self._prev_cw = cw
        if old is S.FAULT and new is not S.FAULT:  # 15: fault reset accepted
            v[(0x603F, 0)] = 0
            self._fault_code = 0
            self._connection_cause = None
            self._clear_application_error(_FAULT_CAUSE)
        self._state = new
        self._update_outputs(cw, standstill, now)

    def _update_outputs(self, cw: int, standstill: bool, now: float) -> None:
        v = self._values
        state = self._state
        if v[(0x6060, 0)] in _MODE_VALUES:  # an RPDO may carry any value: keep the last valid one
            v[(0x6061, 0)] = v[(0x6060, 0)]
        display = v[(0x6061, 0)]
        mode = _MODE_OF[display] if display in _MODE_OF else M(display)
        max_torque = v[(0x6072, 0)]
        torque = max(-max_torque, min(max_torque, v[(0x6071, 0)]))
        max_velocity = v[(0x607F, 0)]
        velocity = max(-max_velocity, min(max_velocity, v[(0x60FF, 0)]))
        low, high = v[(0x607D, 1)], v[(0x607D, 2)]
        position = max(low, min(high, v[(0x607A, 0)]))
        if mode is M.CYCLIC_SYNCHRONOUS_TORQUE and torque:
            # CST at a software limit (0x607D) or beyond 0x607F: no torque outward
            at = v[(0x6064, 0)]
            speed = v[(0x606C, 0)]
            if (torque > 0 and (at >= high or speed > max_velocity)) or (
                torque < 0 and (at <= low or speed < -max_velocity)
            ):
                torque = 0
        operating = state is S.OPERATION_ENABLED
        halted = operating and bool(cw & CW_HALT)
        stopping = halted or state is S.QUICK_STOP_ACTIVE or state is S.FAULT_REACTION_ACTIVE
        if stopping:
            if self._stop_since is None:
                self._stop_since = now
        else:
            self._stop_since = None
        if state is S.QUICK_STOP_ACTIVE:
            option = v[(0x605A, 0)]
            ramp = (0, 1, 2, 3, 3, 1, 2, 3, 3)[option]
        elif state is S.FAULT_REACTION_ACTIVE:
            ramp = (0, 1, 2, 3, 3)[v[(0x605E, 0)]]
        elif halted:
            ramp = (0, 1, 2, 3, 3)[v[(0x605D, 0)]]
        else:
            ramp = 0
        deceleration = (0.0, float(v[(0x6084, 0)]), float(v[(0x6085, 0)]), math.inf)[ramp]

        actual_position = v[(0x6064, 0)]
        sw = STATE_STATUSWORD[state] | SW_REMOTE
        if self._errors.active and state is not S.FAULT and state is not S.FAULT_REACTION_ACTIVE:
            sw |= SW_WARNING
        if operating:
            if mode is M.CYCLIC_SYNCHRONOUS_TORQUE:
                limited = torque != v[(0x6071, 0)]
            elif mode is M.CYCLIC_SYNCHRONOUS_VELOCITY:
                limited = velocity != v[(0x60FF, 0)]
            elif mode is M.CYCLIC_SYNCHRONOUS_POSITION:
                limited = position != v[(0x607A, 0)]
            else:
                limited = False
            if limited:
                sw |= SW_INTERNAL_LIMIT
        if stopping:
            if standstill:
                sw |= SW_TARGET_REACHED
        elif operating:
            if mode is M.CYCLIC_SYNCHRONOUS_POSITION:
                error = abs(position - actual_position)
                if error <= v[(0x6067, 0)]:
                    sw |= SW_TARGET_REACHED
                window = v[(0x6065, 0)]
                if window != 0xFFFFFFFF and error > window:
                    sw |= SW_FOLLOWING_ERROR
            elif (
                mode is M.CYCLIC_SYNCHRONOUS_VELOCITY
                and abs(velocity - v[(0x606C, 0)]) <= v[(0x606D, 0)]
            ):
                sw |= SW_TARGET_REACHED
            if mode in (
                M.CYCLIC_SYNCHRONOUS_POSITION,
                M.CYCLIC_SYNCHRONOUS_VELOCITY,
                M.CYCLIC_SYNCHRONOUS_TORQUE,
            ):
                sw |= SW_FOLLOWS_COMMAND
        v[(0x6041, 0)] = sw
        self._command = DriveCommand(
            enabled=state.power_enabled,
            mode=mode,
            torque_permille=torque,
            velocity_inc_s=velocity,
            position_inc=position,
            max_torque_permille=max_torque,
            stopping=stopping,
            deceleration_inc_s2=deceleration,
        )
