"""An emulated CiA 301 slave node on an injected clock: NMT, SDO, SYNC, PDO, heartbeat, EMCY.

The node never reads a bus, a wall clock or starts a thread. Whoever hosts it (the plant emulator,
a test) delivers every received frame to :meth:`CanopenNode.handle` and calls
:meth:`CanopenNode.tick` with the time on the injected clock; the node sends through the injected
``send(can.Message)``. The same frames in at the same times give the same frames out.

Services (CiA 301):

* NMT slave: boot-up ``700+id#00`` at the first ``tick`` and after each reset; commands for other
  node ids ignored, node id 0 honoured; PRE-OPERATIONAL, OPERATIONAL, STOPPED; reset node (all
  objects to their power-on values) and reset communication (0x1000..0x1FFF). A heartbeat is sent
  at once on every NMT state change, as CANopenNode does.
* SDO server (canopen's, see :mod:`drives.device._store`), silent in STOPPED; requests whose DLC
  is not 8 are ignored (as CANopenNode does).
* Heartbeat producer 0x1017 and consumer 0x1016: monitoring of a producer starts with its first
  heartbeat; a heartbeat missing for longer than its consumer time is EMCY 0x8130, then the
  error behaviour 0x1029 sub 1 (0: to PRE-OPERATIONAL if OPERATIONAL, 1: no change, 2: to STOPPED)
  and the application's connection-loss reaction (CiA 402: 0x6007).
* SYNC consumer 0x1005 / 0x1006: a SYNC missing for 1.5 communication cycle periods (the margin
  CANopenNode uses) is EMCY 0x8100 with the same reactions; a SYNC carrying data (no SYNC
  counter, 0x1019 absent) is EMCY 0x8240 and not processed.
* EMCY producer 0x1014 with error register 0x1001 and history 0x1003 (sub 0 written 0 clears);
  no EMCY in STOPPED.
* PDOs, only in OPERATIONAL. At a SYNC: (1) synchronous RPDO data received since the previous
  SYNC is latched into the object dictionary, (2) the application runs (samples the plant,
  state machine), (3) synchronous TPDOs are sent (type 0: when their data changed, 1..240: every
  n-th SYNC). RPDOs of type 254/255 apply on reception; TPDOs of type 254/255 go on change of data
  (checked at ``tick``) under their inhibit time, and on their event timer. An RPDO shorter than
  mapped is not applied (EMCY 0x8210); a longer one is applied from its first bytes (EMCY 0x8220).
  An RPDO with an event timer is deadline-monitored from its first reception: none within the
  time is EMCY 0x8250 with the reactions above. PDO configuration is refused in OPERATIONAL
  (0x08000022). RTR frames are not served.
* Frames with 29-bit identifiers, RTR, error and CAN FD frames are never CANopen services here:
  they are ignored and counted in :attr:`CanopenNode.ignored`.
"""

from __future__ import annotations

import struct
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import ClassVar

import can
from canopen.sdo import SdoAbortedError
from canopen.sdo.constants import ABORT_APPLICATION_DEVICE_STATE, ABORT_INVALID_VALUE

from drives import cob_ids
from drives.device._emcy import ErrorManager
from drives.device._pdo import (
    ABORT_INCOMPATIBLE,
    COB_INVALID,
    RPDO_COMM,
    RPDO_MAP,
    TPDO_COMM,
    TPDO_MAP,
    PdoChannel,
    build_channel,
    check_cob_id,
    check_mapping,
    check_mapping_entry,
    check_transmission_type,
)
from drives.device._store import Key, ObjectStore, Value
from drives.emcy import (
    ERR_BUS_OFF_RECOVERED,
    ERR_CAN_PASSIVE,
    ERR_HEARTBEAT,
    ERR_NMT_STOP,
    ERR_RPDO_LENGTH,
    ERR_RPDO_LENGTH_EXCEEDED,
    ERR_RPDO_TIMEOUT,
    ERR_SYNC_LENGTH,
    ERR_SYNC_TIMEOUT,
)
from drives.nmt import (
    BOOTUP_STATE,
    NMT_COB_ID,
    NmtCommand,
    NmtState,
    heartbeat_cob_id,
    sync_accepted,
)
from drives.objects import eds_path, load_object_dictionary
from hil.core.errors import ConfigError

__all__ = ["SYNC_TIMEOUT_FACTOR", "CanopenNode"]

#: a SYNC is lost when none came for this many communication cycle periods (0x1006).
SYNC_TIMEOUT_FACTOR = 1.5

_EMCY = struct.Struct("<HB5x")
_REQUIRED = (0x1000, 0x1001, 0x1017, 0x1018)
_ABORT_NO_DATA = 0x08000024
_COMM_AREA = (0x1000, 0x1FFF)
_APP_AREA = (0x2000, 0xFFFF)


def _micros(now: float) -> int:
    """Seconds of the injected clock -> integer microseconds.

    Every deadline is kept in integer microseconds so that float rounding of the caller's clock
    (``0.1 + 0.2``) never moves an event by a tick.
    """
    return round(now * 1_000_000)


@dataclass(slots=True)
class _Monitor:
    """Heartbeat consumer entry: timeout and time of the last heartbeat (µs; None: idle)."""

    timeout: int
    last: int | None = None


class CanopenNode:
    """Base of the emulated nodes: everything of CiA 301, no device profile.

    Parameters
    ----------
    node_id : int
        1..127.
    clock : callable ``() -> float``
        The injected clock (seconds): the time at which :meth:`handle` receives a frame. It must
        agree with the ``now`` given to :meth:`tick`.
    send : callable ``(can.Message) -> None``
        Transmits one frame (the node's only output).
    eds : str or Path, optional
        EDS to build the object dictionary from; the shipped one of the subclass by default.
    parameters : mapping, optional
        Power-on values overriding EDS defaults, keyed ``index`` or ``(index, subindex)`` (e.g.
        ``{0x6076: 2300, (0x608F, 1): 65536}``). What a reset restores.

    Raises
    ------
    ConfigError
        Bad node id, EDS missing or lacking the mandatory objects, bad parameter.
    """

    #: which shipped EDS a subclass loads by default (see :func:`drives.objects.eds_path`).
    EDS_KIND: ClassVar[str] = "drive"

    def __init__(
        self,
        node_id: int,
        *,
        clock: Callable[[], float],
        send: Callable[[can.Message], None],
        eds: str | Path | None = None,
        parameters: Mapping[int | Key, Value] | None = None,
    ) -> None:
        if not isinstance(node_id, int) or not 1 <= node_id <= 127:
            raise ConfigError(f"node_id (={node_id!r}) must be an integer in [1, 127]")
        if not callable(clock) or not callable(send):
            raise ConfigError("clock and send must be callables")
        self._id = node_id
        self._clock = clock
        self._send = send
        path = Path(eds) if eds is not None else eds_path(self.EDS_KIND)
        od = load_object_dictionary(path, node_id)
        missing = [f"0x{i:04X}" for i in _REQUIRED if i not in od]
        if missing:
            raise ConfigError(f"EDS {path} lacks the mandatory objects {', '.join(missing)}")
        self._store = ObjectStore(
            node_id,
            od,
            send=send,
            clock=clock,
            validate=self._validate_write,
            written=self._on_written,
            reading=self._on_reading,
        )
        if parameters:
            self._store.configure(
                {(k, 0) if isinstance(k, int) else k: v for k, v in parameters.items()}
            )
        self._values = self._store.values
        history = od.get(0x1003)
        size = len(history.subindices) - 1 if history is not None else 0
        self._errors = ErrorManager(size, self._emit_emcy)
        self._tec = 0  # the CAN controller's transmit error counter (ISO 11898-1)
        self._nmt = NmtState.INITIALISING
        #: frames not treated as CANopen services, by reason (29-bit, RTR, wrong length ...).
        self.ignored: Counter[str] = Counter()
        self._rpdos: dict[int, PdoChannel] = {}
        self._tpdos: dict[int, PdoChannel] = {}
        self._monitors: dict[int, _Monitor] = {}
        self._dispatch: dict[int, Callable[[bytes | bytearray, float], None]] = {}
        self._hb_next: int | None = None  # µs
        self._sync_last: int | None = None  # µs
        self._configure_communication()

    # ------------------------------------------------------------------ public
    @property
    def node_id(self) -> int:
        """CANopen node id."""
        return self._id

    @property
    def nmt_state(self) -> NmtState:
        """NMT state (INITIALISING until the first :meth:`tick`)."""
        return self._nmt

    @property
    def error_register(self) -> int:
        """0x1001."""
        return self._errors.register

    @property
    def active_errors(self) -> dict[str, int]:
        """Active errors: cause -> EMCY error code (a copy)."""
        return dict(self._errors.active)

    @property
    def error_history(self) -> tuple[int, ...]:
        """0x1003 sub-indices 1.. (newest first)."""
        return tuple(self._errors.history)

    def value(self, index: int, subindex: int = 0) -> Value:
        """The live value of an object (local access, no SDO, no checks)."""
        return self._values[(index, subindex)]

    def power_on_reset(self, now: float) -> None:
        """The node resets as at power-on (a reboot): every object back to its power-on value
        (EDS defaults and ``parameters``, PDO mapping included), the application reset, boot-up
        message, PRE-OPERATIONAL. What an NMT reset node does, without the NMT command."""
        self._tec = 0
        self._reset(True, now)

    # ------------------------------------------------- the CAN controller's error states
    @property
    def transmit_error_counter(self) -> int:
        """The CAN controller's transmit error counter (TEC, ISO 11898-1 fault confinement)."""
        return self._tec

    def transmit_failed(self, now: float) -> bool:
        """One of its frames failed on the wire (a CRC error, an error frame): TEC + 8. At 128
        the controller is error passive (EMCY 0x8120, error register 0x11); above 255 it is bus
        off: returns True (it then sends nothing until :meth:`bus_off_recovered`)."""
        self._tec += 8
        if self._tec > 255:
            return True
        if self._tec >= 128:
            self._errors.raise_error("can:error_passive", ERR_CAN_PASSIVE)
        return False

    def transmit_succeeded(self) -> None:
        """One of its frames went through: TEC - 1; below 128 again, error active (the error
        passive error clears: EMCY 0x0000)."""
        if self._tec > 0:
            self._tec -= 1
        if self._tec < 128:
            self._errors.clear_error("can:error_passive")

    def bus_off_recovered(self, now: float) -> None:
        """Back on the bus after bus off (128 x 11 recessive bits seen, or a bus-off window's
        end): TEC 0, error active; EMCY 0x8140 (error register 0x11), a communication error
        (its 0x1029 reaction: PRE-OPERATIONAL by default, and the drive's 0x6007) that lasts
        until the master starts the node again (NMT start: EMCY 0x0000)."""
        self._tec = 0
        self._errors.active.pop("can:error_passive", None)
        self._errors.active.pop("can:bus_off", None)
        self._communication_error("can:bus_off", ERR_BUS_OFF_RECOVERED, now)

    def handle(self, msg: can.Message) -> None:
        """Process one received frame (at the time the injected clock gives)."""
        if msg.is_extended_id:
            self.ignored["29-bit identifier"] += 1
            return
        if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
            self.ignored["error, RTR or FD frame"] += 1
            return
        if self._nmt is NmtState.INITIALISING:
            self.ignored["not booted"] += 1
            return
        handler = self._dispatch.get(msg.arbitration_id)
        if handler is not None:
            handler(msg.data, self._clock())

    def tick(self, now: float) -> None:
        """Run the time-based services up to ``now`` (seconds on the injected clock).

        The first call boots the node (boot-up message). Heartbeats, heartbeat consumer and SYNC
        timeouts, RPDO deadlines and event-driven TPDOs are evaluated here.
        """
        if self._nmt is NmtState.INITIALISING:
            self._boot(now)
        us = _micros(now)
        if self._hb_next is not None and us >= self._hb_next:
            self._send_heartbeat(now)
            period = self._values[(0x1017, 0)] * 1000
            self._hb_next += period
            if self._hb_next <= us:
                self._hb_next = us + period
        for node, monitor in self._monitors.items():
            if monitor.last is not None and us - monitor.last > monitor.timeout:
                monitor.last = None
                self._communication_error(f"com:heartbeat:{node}", ERR_HEARTBEAT, now)
        period_us = self._values.get((0x1006, 0), 0)
        if (
            period_us
            and self._nmt is not NmtState.STOPPED  # SYNC is not consumed in STOPPED
            and self._sync_last is not None
            and us - self._sync_last > SYNC_TIMEOUT_FACTOR * period_us
        ):
            self._sync_last = None
            self._communication_error("com:sync", ERR_SYNC_TIMEOUT, now)
        if self._nmt is NmtState.OPERATIONAL:
            for ch in self._rpdos.values():
                if (
                    ch.valid
                    and ch.event_timer_ms
                    and ch.last_rx is not None
                    and us - ch.last_rx > ch.event_timer_ms * 1000
                ):
                    ch.last_rx = None
                    self._communication_error(ch.error_timeout, ERR_RPDO_TIMEOUT, now)
            for ch in self._tpdos.values():
                if ch.valid and not ch.synchronous:
                    self._event_tpdo(ch, now)
        self._app_tick(now)

    # ------------------------------------------------------------- NMT, boot
    def _boot(self, now: float) -> None:
        self._nmt = NmtState.PRE_OPERATIONAL
        self._send_frame(heartbeat_cob_id(self._id), bytes((BOOTUP_STATE,)), now)
        period = self._values[(0x1017, 0)]
        self._hb_next = _micros(now) + period * 1000 if period else None
        self._app_boot(now)

    def _on_nmt(self, data: bytes | bytearray, now: float) -> None:
        if len(data) != 2:
            self.ignored["NMT length"] += 1
            return
        command, target = data[0], data[1]
        if target not in (0, self._id):
            return
        if command == NmtCommand.START:
            # the master starting it again ends the recovered bus off's communication error
            # (EMCY 0x0000, error reset); a drive's fault from it (0x6007) can be reset then
            self._errors.clear_error("can:bus_off")
            self._set_nmt(NmtState.OPERATIONAL, now)
        elif command == NmtCommand.STOP:
            self._set_nmt(NmtState.STOPPED, now)
        elif command == NmtCommand.ENTER_PRE_OPERATIONAL:
            self._set_nmt(NmtState.PRE_OPERATIONAL, now)
        elif command == NmtCommand.RESET_NODE:
            self._reset(True, now)
        elif command == NmtCommand.RESET_COMMUNICATION:
            self._reset(False, now)
        else:
            self.ignored["NMT command"] += 1

    def _set_nmt(self, state: NmtState, now: float, *, connection_event: bool = True) -> None:
        old = self._nmt
        if state is old:
            return
        self._nmt = state
        if NmtState.OPERATIONAL in (old, state):
            for ch in (*self._rpdos.values(), *self._tpdos.values()):
                ch.reset_runtime()
        if state is NmtState.STOPPED:
            self._sync_last = None  # SYNC monitoring restarts with the next SYNC
        if self._hb_next is not None:
            self._send_heartbeat(now)
            self._hb_next = _micros(now) + self._values[(0x1017, 0)] * 1000
        if state is NmtState.STOPPED and connection_event:
            self._app_connection_lost(ERR_NMT_STOP, None, now)

    def _reset(self, application: bool, now: float) -> None:
        if not application:
            self._app_connection_lost(ERR_NMT_STOP, None, now)
        self._store.reset(*_COMM_AREA)
        if application:
            self._errors.reset()
        else:  # the application's errors (a drive fault) outlive a communication reset
            self._errors.reset(keep=lambda cause: not cause.startswith("com:"))
        if application:
            self._store.reset(*_APP_AREA)
            self._app_reset()
        self._sync_last = None
        self._configure_communication()
        self._nmt = NmtState.INITIALISING
        self._boot(now)

    def _send_heartbeat(self, now: float) -> None:
        self._send_frame(heartbeat_cob_id(self._id), bytes((self._nmt,)), now)

    # ------------------------------------------------- communication objects
    def _configure_communication(self) -> None:
        self._rpdos.clear()
        self._tpdos.clear()
        for receive, chans in ((True, self._rpdos), (False, self._tpdos)):
            for number in range(1, 513):
                ch = build_channel(self._store, receive, number)
                if ch is None:
                    break
                chans[number] = ch
        self._monitors = {}
        self._configure_monitors()
        self._values[(0x1001, 0)] = self._errors.register

    def _configure_monitors(self) -> None:
        old = self._monitors
        monitors: dict[int, _Monitor] = {}
        sub = 1
        while (0x1016, sub) in self._values:
            word = self._values[(0x1016, sub)]
            node, time_ms = (word >> 16) & 0xFF, word & 0xFFFF
            if node and time_ms:
                previous = old.get(node)
                last = previous.last if previous is not None else None
                monitors[node] = _Monitor(time_ms * 1000, last)
            sub += 1
        self._monitors = monitors
        self._rebuild_dispatch()

    def _rebuild_dispatch(self) -> None:
        dispatch: dict[int, Callable[[bytes | bytearray, float], None]] = {
            NMT_COB_ID: self._on_nmt,
            cob_ids.sdo_request(self._id): self._on_sdo,
        }
        sync_cob = self._values.get((0x1005, 0))
        if sync_cob is not None:
            dispatch[sync_cob & 0x7FF] = self._on_sync
        for node in self._monitors:
            dispatch[heartbeat_cob_id(node)] = partial(self._on_heartbeat, node)
        for ch in self._rpdos.values():
            if ch.valid:
                dispatch[ch.cob_id] = partial(self._on_rpdo, ch)
        self._dispatch = dispatch

    def _validate_write(self, index: int, subindex: int, value: Value) -> None:
        if RPDO_COMM <= index <= 0x1BFF:
            if self._nmt is NmtState.OPERATIONAL:
                raise SdoAbortedError(ABORT_APPLICATION_DEVICE_STATE)
            self._validate_pdo(index, subindex, value)
        elif index == 0x1003:
            if value != 0:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
        elif index == 0x1005:
            if value & 0xFFFFF800:  # bit 30 (produce SYNC) and 29-bit ids are not supported
                raise SdoAbortedError(ABORT_INVALID_VALUE)
        elif index == 0x1014:
            check_cob_id(self._values[(0x1014, 0)], value)
        elif index == 0x1016:
            node, time_ms = (value >> 16) & 0xFF, value & 0xFFFF
            if value >> 24 or node > 127:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            if node and time_ms:
                sub = 1
                while (0x1016, sub) in self._values:
                    other = self._values[(0x1016, sub)]
                    if sub != subindex and (other >> 16) & 0xFF == node and other & 0xFFFF:
                        raise SdoAbortedError(ABORT_INCOMPATIBLE)  # one entry per producer
                    sub += 1
        else:
            self._app_validate(index, subindex, value)

    def _validate_pdo(self, index: int, subindex: int, value: Value) -> None:
        receive = index < TPDO_COMM
        mapping = RPDO_MAP <= index < TPDO_COMM or index >= TPDO_MAP
        comm = index - 0x200 if mapping else index
        cob_word = self._values[(comm, 1)]
        if not mapping:
            if subindex == 1:
                check_cob_id(cob_word, value)
            elif subindex == 2:
                check_transmission_type(value)
            elif subindex == 3 and not cob_word & COB_INVALID:
                raise SdoAbortedError(ABORT_APPLICATION_DEVICE_STATE)
            return
        if not cob_word & COB_INVALID:
            raise SdoAbortedError(ABORT_APPLICATION_DEVICE_STATE)  # mapping of a valid PDO
        if subindex == 0:
            words = [self._values.get((index, sub), 0) for sub in range(1, value + 1)]
            check_mapping(self._store, words, receive)
        else:
            if self._values[(index, 0)] != 0:
                raise SdoAbortedError(ABORT_APPLICATION_DEVICE_STATE)  # sub 0 must be 0 first
            if value:
                check_mapping_entry(self._store, value, receive)

    def _on_written(self, index: int, subindex: int, value: Value) -> None:
        now = self._clock()
        if RPDO_COMM <= index <= 0x1BFF:
            receive = index < TPDO_COMM
            base = {True: (RPDO_COMM, RPDO_MAP), False: (TPDO_COMM, TPDO_MAP)}[receive]
            number = (index - (base[1] if index >= base[1] else base[0])) + 1
            ch = build_channel(self._store, receive, number)
            if ch is not None:
                (self._rpdos if receive else self._tpdos)[number] = ch
            self._rebuild_dispatch()
        elif index == 0x1003:
            self._errors.clear_history()
        elif index == 0x1005:
            self._rebuild_dispatch()
        elif index == 0x1016:
            self._configure_monitors()
        elif index == 0x1017:
            self._hb_next = _micros(now) + value * 1000 if value else None
        else:
            self._app_written(index, subindex, value, now)

    def _on_reading(self, index: int, subindex: int) -> None:
        if index == 0x1001:
            self._values[(0x1001, 0)] = self._errors.register
        elif index == 0x1003:
            history = self._errors.history
            if subindex == 0:
                self._values[(0x1003, 0)] = len(history)
            elif subindex > len(history):
                raise SdoAbortedError(_ABORT_NO_DATA)
            else:
                self._values[(0x1003, subindex)] = history[subindex - 1]
        else:
            self._app_reading(index, subindex)

    # ------------------------------------------------------------- services
    def _on_sdo(self, data: bytes | bytearray, now: float) -> None:
        if self._nmt is NmtState.STOPPED:
            self.ignored["SDO in STOPPED"] += 1
            return
        if len(data) != 8:
            self.ignored["SDO length"] += 1
            return
        self._store.sdo.on_request(cob_ids.sdo_request(self._id), data, now)

    def _on_heartbeat(self, node: int, data: bytes | bytearray, now: float) -> None:
        if len(data) != 1:
            self.ignored["heartbeat length"] += 1
            return
        self._monitors[node].last = _micros(now)
        self._errors.clear_error(f"com:heartbeat:{node}")

    def _on_sync(self, data: bytes | bytearray, now: float) -> None:
        if self._nmt is not NmtState.PRE_OPERATIONAL and self._nmt is not NmtState.OPERATIONAL:
            return
        if not sync_accepted(data):
            self._errors.raise_error("com:sync_length", ERR_SYNC_LENGTH)
            return
        errors = self._errors
        if errors.active:  # a node without an active error has none to clear (the usual SYNC)
            errors.clear_error("com:sync_length")
        self._sync_last = _micros(now)
        if errors.active:
            errors.clear_error("com:sync")
        operational = self._nmt is NmtState.OPERATIONAL
        if operational:
            values = self._values
            for ch in self._rpdos.values():
                if ch.pending is not None:
                    values.update(zip(ch.keys, ch.pending, strict=True))
                    ch.pending = None
        self._app_sync(now)
        if operational:
            for ch in self._tpdos.values():
                if ch.valid and ch.synchronous:
                    if ch.trans_type == 0:
                        data = self._tpdo_data(ch)
                        if data != ch.last_data:
                            self._send_tpdo(ch, data, now)
                    else:
                        ch.sync_count += 1
                        if ch.sync_count >= ch.trans_type:
                            ch.sync_count = 0
                            self._send_tpdo(ch, self._tpdo_data(ch), now)

    def _on_rpdo(self, ch: PdoChannel, data: bytes | bytearray, now: float) -> None:
        if self._nmt is not NmtState.OPERATIONAL:
            self.ignored["RPDO outside OPERATIONAL"] += 1
            return
        errors = self._errors
        size = ch.codec.size
        if len(data) < size:
            errors.raise_error(ch.error_short, ERR_RPDO_LENGTH)
            return
        if errors.active:  # a node without an active error has none to clear (the usual RPDO)
            errors.clear_error(ch.error_short)
        if len(data) > size:
            errors.raise_error(ch.error_long, ERR_RPDO_LENGTH_EXCEEDED)
        elif errors.active:
            errors.clear_error(ch.error_long)
        values = ch.codec.decode(data)
        if ch.event_timer_ms:
            ch.last_rx = _micros(now)
            if errors.active:
                errors.clear_error(ch.error_timeout)
        if ch.synchronous:
            ch.pending = values
        else:
            self._values.update(zip(ch.keys, values, strict=True))
            self._app_rpdo_applied(now)

    def _tpdo_data(self, ch: PdoChannel) -> bytes:
        return ch.codec.encode(tuple(map(self._values.__getitem__, ch.keys)))

    def _send_tpdo(self, ch: PdoChannel, data: bytes, now: float) -> None:
        ch.last_data = data
        self._send_frame(ch.cob_id, data, now)

    def _event_tpdo(self, ch: PdoChannel, now: float) -> None:
        data = self._tpdo_data(ch)
        us = _micros(now)
        due = bool(ch.event_timer_ms) and us >= ch.next_event
        if (due or data != ch.last_data) and us >= ch.inhibit_until:
            self._send_tpdo(ch, data, now)
            ch.inhibit_until = us + ch.inhibit_100us * 100
            if ch.event_timer_ms:
                ch.next_event = us + ch.event_timer_ms * 1000

    def _communication_error(self, cause: str, code: int, now: float) -> None:
        if not self._errors.raise_error(cause, code):
            return
        behaviour = self._values.get((0x1029, 1), 0)
        if behaviour == 0 and self._nmt is NmtState.OPERATIONAL:
            self._set_nmt(NmtState.PRE_OPERATIONAL, now)
        elif behaviour == 2:
            self._set_nmt(NmtState.STOPPED, now, connection_event=False)
        self._app_connection_lost(code, cause, now)

    def _emit_emcy(self, code: int, register: int) -> None:
        self._values[(0x1001, 0)] = register
        if self._nmt is not NmtState.PRE_OPERATIONAL and self._nmt is not NmtState.OPERATIONAL:
            return
        cob = self._values.get((0x1014, 0), cob_ids.emcy(self._id))
        if cob & COB_INVALID:
            return
        self._send_frame(cob & 0x7FF, _EMCY.pack(code, register), self._clock())

    def _send_frame(self, can_id: int, data: bytes, now: float) -> None:
        self._send(
            can.Message(arbitration_id=can_id, data=data, is_extended_id=False, timestamp=now)
        )

    def _raise_application_error(self, cause: str, code: int) -> bool:
        return self._errors.raise_error(cause, code)

    def _clear_application_error(self, cause: str) -> bool:
        return self._errors.clear_error(cause)

    def _error_active(self, cause: str) -> bool:
        return self._errors.is_active(cause)

    # ------------------------------------------------- application (profile)
    def _app_reset(self) -> None:
        """Reset node: the application's own state (objects are already reset)."""

    def _app_boot(self, now: float) -> None:
        """After the boot-up message."""

    def _app_sync(self, now: float) -> None:
        """At a SYNC, after RPDO data is latched and before TPDOs are built."""

    def _app_rpdo_applied(self, now: float) -> None:
        """An event-driven RPDO was written into the object dictionary."""

    def _app_tick(self, now: float) -> None:
        """At every tick, after the communication services."""

    def _app_connection_lost(self, code: int, cause: str | None, now: float) -> None:
        """Heartbeat, SYNC or RPDO deadline lost (``cause`` names the active error), or NMT
        stopped / reset communication (``cause`` None)."""

    def _app_validate(self, index: int, subindex: int, value: Value) -> None:
        """Check an SDO write to a profile object; raise SdoAbortedError to refuse it."""

    def _app_written(self, index: int, subindex: int, value: Value, now: float) -> None:
        """A profile object was written by SDO."""

    def _app_reading(self, index: int, subindex: int) -> None:
        """A profile object is about to be read by SDO."""
