"""Master side of the drive protocol: start-up over SDO and the cyclic PDO codecs.

A client talks to one node through canopen's ``RemoteNode`` (SDO client, NMT, EMCY consumer) on a
caller-owned ``canopen.Network``. It assumes nothing of the emulator: every object it touches is a
standard CiA 301 / 402 / 406 object, accessed by raw SDO with its standard data type, so the same
client runs a physical drive whose EDS it has never seen. Start-up (:meth:`NodeClient.start_up`):

1. NMT reset communication (or reset node, or enter pre-operational), wait for the boot-up;
2. read 0x1000 and check the device profile (402 for a drive, 406 for an encoder), read 0x1018
   and compare it with the expected identity if one is given; a serial number (0x1018 sub 4)
   answered twice with different values is a duplicate node id (:class:`DuplicateNodeError`: two
   devices with one id; on a physical bus their identical frames merge, their serials do not);
3. configure every PDO the node has, by the CiA 301 procedure: set bit 31 of the COB-ID, write the
   transmission type (and event timer, inhibit time), mapping sub 0 = 0, the entries, sub 0 = n,
   then the COB-ID without bit 31; PDOs the configuration does not list are disabled, so a
   physical drive's own default PDOs do not load the bus;
4. heartbeat producer time 0x1017, consumer heartbeat 0x1016 sub 1 for the master, SYNC period
   0x1006, error behaviour 0x1029 and (drives) the option codes 0x6007 / 0x605A / 0x605E;
5. (drives) mode of operation 0x6060, checked against 0x6502, confirmed on 0x6061;
6. NMT start (confirmed by the node's heartbeat when it produces one).

The state machine is walked with the shared logic of :mod:`drives.cia402`
(:meth:`DriveClient.walk_to` over SDO; a controller that walks it in its cycle over PDOs uses
:func:`drives.cia402.controlword_toward` on the statusword of each TPDO).

Cyclic path: :meth:`NodeClient.encode_rpdo` (a :class:`Setpoint` -> ``can.Message``) and
:meth:`NodeClient.decode_tpdo` (``can.Message`` -> :class:`Feedback`) use precompiled
:class:`~drives.codec.PdoCodec` objects, the same codec class as the device side; the frame
layout of a configured PDO is ``client.rpdo_codec(n).layout()``. The defaults (the emulated
drive's power-on mapping too), little endian, synchronous (transmission type 1)::

    RPDO1 0x200+id  | byte 0..1 controlword 0x6040 U16 | byte 2..3 target torque 0x6071 I16 |
    TPDO1 0x180+id  | byte 0..1 statusword 0x6041 U16 | byte 2..5 position actual 0x6064 I32 |
                    | byte 6..7 torque actual 0x6077 I16 |
    encoder TPDO1   | byte 0..3 position value 0x6004 U32 |
"""

from __future__ import annotations

import math
import operator
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, NamedTuple, cast

import can
import canopen
from canopen.objectdictionary import ObjectDictionary
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drives import cob_ids
from drives.cia402 import (
    COMMAND_CONTROLWORD,
    Cia402State,
    Command,
    OperationMode,
    controlword_toward,
    next_state,
    quick_stop_done,
    state_from_statusword,
    supported_modes,
)
from drives.codec import MAX_PDO_BITS, PdoCodec, PdoEntry
from drives.nmt import BOOTUP_STATE, NmtCommand, NmtState, heartbeat_cob_id
from drives.objects import DATA_TYPES
from hil.core.errors import BusTimeoutError, ConfigError, ProtocolError

#: how long after its SDO answer a second answer of 0x1018 sub 4 is awaited (s): another device
#: with the same node id answers the same request within its own SDO response time
DUPLICATE_WINDOW_S = 0.02


class DuplicateNodeError(ProtocolError):
    """Two devices answer one node id (0x1018's serial number answered twice, differently)."""

    def __init__(self, node_id: int, serials: Sequence[int]) -> None:
        self.node_id = node_id
        self.serials = tuple(serials)
        shown = " and ".join(f"0x{v:08X}" for v in self.serials)
        super().__init__(
            f"node {node_id}: duplicate node id: 0x1018 serial number answered {len(serials)} "
            f"times ({shown}): two devices answer node id {node_id}"
        )


__all__ = [
    "DEFAULT_DRIVE_RPDOS",
    "DEFAULT_DRIVE_TPDOS",
    "DEFAULT_ENCODER_TPDOS",
    "DriveClient",
    "DriveLimits",
    "DriveScaling",
    "DriveStartup",
    "EncoderClient",
    "EncoderStartup",
    "Feedback",
    "Identity",
    "NodeClient",
    "NodeStartup",
    "PdoConfig",
    "Setpoint",
    "reenable_controlword",
]

_U8, _U16, _U32, _I8, _I16, _I32 = 0x0005, 0x0006, 0x0007, 0x0002, 0x0003, 0x0004
_NMT_TARGET = {
    NmtCommand.START: NmtState.OPERATIONAL,
    NmtCommand.STOP: NmtState.STOPPED,
    NmtCommand.ENTER_PRE_OPERATIONAL: NmtState.PRE_OPERATIONAL,
}
_COB_INVALID = 1 << 31
_COB_NO_RTR = 1 << 30
_ABORT_NOT_IN_OD = 0x06020000
_ABORT_NO_SUBINDEX = 0x06090011


class Setpoint(NamedTuple):
    """What a controller sends a drive each cycle (the RPDO signals; CiA 402 units).

    Setpoint and Feedback are NamedTuples (immutable, compared by value): a controller builds
    several per cycle, and a frozen dataclass cost twice as much to build (1.3 µs against 0.55).

    Attributes
    ----------
    controlword : int
        0x6040.
    target_torque : int
        0x6071, per mille of the motor rated torque 0x6076.
    target_velocity : int
        0x60FF, increments/s.
    target_position : int
        0x607A, increments.
    modes_of_operation : int or None
        0x6060; must be given when an RPDO maps it.
    max_torque : int or None
        0x6072, per mille; must be given when an RPDO maps it.
    """

    controlword: int
    target_torque: int = 0
    target_velocity: int = 0
    target_position: int = 0
    modes_of_operation: int | None = None
    max_torque: int | None = None


class Feedback(NamedTuple):
    """What one TPDO brought; signals the PDO does not map are None.

    Attributes
    ----------
    node_id, pdo : int
        Sender and TPDO number.
    timestamp : float
        The frame's receive timestamp (as the bus gives it).
    statusword, modes_of_operation_display, error_code, error_register : int or None
        0x6041, 0x6061, 0x603F, 0x1001.
    position_actual : int or None
        0x6064, increments.
    velocity_actual : int or None
        0x606C, increments/s.
    torque_actual : int or None
        0x6077, per mille of 0x6076.
    current_actual : int or None
        0x6078, per mille of 0x6075.
    position_value : int or None
        CiA 406 0x6004, measuring units.
    """

    node_id: int
    pdo: int
    timestamp: float
    statusword: int | None = None
    modes_of_operation_display: int | None = None
    position_actual: int | None = None
    velocity_actual: int | None = None
    torque_actual: int | None = None
    current_actual: int | None = None
    error_code: int | None = None
    error_register: int | None = None
    position_value: int | None = None

    @property
    def state(self) -> Cia402State | None:
        """The CiA 402 state the statusword reports (None when the PDO has no statusword)."""
        return None if self.statusword is None else state_from_statusword(self.statusword)


_RPDO_SIGNALS = frozenset(Setpoint._fields)
_TPDO_SIGNALS = frozenset(Feedback._fields) - {"node_id", "pdo", "timestamp"}


@dataclass(frozen=True, slots=True)
class PdoConfig:
    """One PDO as the master wants it (mapping given as data).

    Attributes
    ----------
    signals : tuple of str
        Signal names of :data:`drives.objects.SIGNALS`, in frame order (at most 64 bits).
    transmission_type : int
        0..240 synchronous (every n-th SYNC for a TPDO), 254/255 event driven.
    event_timer_ms : int
        TPDO: period of an event-driven PDO; RPDO: deadline (0: off).
    inhibit_time_100us : int
        TPDO inhibit time (0: none).
    cob_id : int or None
        11-bit CAN-ID; None: the pre-defined connection set of :mod:`drives.cob_ids` (RPDO n:
        0x100 + 0x100 n + node id, TPDO n: 0x80 + 0x100 n + node id, n <= 4).
    """

    signals: tuple[str, ...]
    transmission_type: int = 1
    event_timer_ms: int = 0
    inhibit_time_100us: int = 0
    cob_id: int | None = None

    def __post_init__(self) -> None:
        if not self.signals:
            raise ConfigError("PdoConfig.signals must name at least one signal")
        entries = [PdoEntry.signal(name) for name in self.signals]  # ConfigError on unknown
        bits = sum(e.bits for e in entries)
        if bits > MAX_PDO_BITS:
            raise ConfigError(
                f"PdoConfig.signals {self.signals} take {bits} bits; a PDO carries {MAX_PDO_BITS}"
            )
        if not (0 <= self.transmission_type <= 240 or self.transmission_type in (254, 255)):
            raise ConfigError(
                f"PdoConfig.transmission_type (={self.transmission_type}) must be in [0, 240] "
                "or 254 or 255"
            )
        for name in ("event_timer_ms", "inhibit_time_100us"):
            value = getattr(self, name)
            if not 0 <= value <= 0xFFFF:
                raise ConfigError(f"PdoConfig.{name} (={value}) must be in [0, 65535]")
        if self.cob_id is not None and not 0x001 <= self.cob_id <= 0x7FF:
            raise ConfigError(f"PdoConfig.cob_id (=0x{self.cob_id:X}) must be in [0x001, 0x7FF]")

    def entries(self) -> list[PdoEntry]:
        """The mapped entries."""
        return [PdoEntry.signal(name) for name in self.signals]

    @property
    def size(self) -> int:
        """Data length of the PDO's frame (bytes): the mapped bits, rounded up to whole bytes."""
        return (sum(e.bits for e in self.entries()) + 7) // 8


#: RPDO1 = controlword + target torque (32 bits), synchronous; the emulated drive's default too.
DEFAULT_DRIVE_RPDOS: tuple[PdoConfig | None, ...] = (PdoConfig(("controlword", "target_torque")),)
#: TPDO1 = statusword + position actual + torque actual (64 bits), synchronous.
DEFAULT_DRIVE_TPDOS: tuple[PdoConfig | None, ...] = (
    PdoConfig(("statusword", "position_actual", "torque_actual")),
)
#: TPDO1 = position value (32 bits), synchronous.
DEFAULT_ENCODER_TPDOS: tuple[PdoConfig | None, ...] = (PdoConfig(("position_value",)),)


@dataclass(frozen=True, slots=True)
class Identity:
    """0x1018: what the master expects (None: not checked)."""

    vendor_id: int
    product_code: int
    revision: int | None = None
    serial: int | None = None


@dataclass(frozen=True, slots=True)
class NodeStartup:
    """Start-up configuration of one node, common to drives and encoders.

    Attributes
    ----------
    node_id : int
        1..127.
    rpdos, tpdos : tuple of PdoConfig or None
        Entry n-1 configures PDO n; None and PDOs past the tuple are disabled.
    producer_heartbeat_ms : int
        0x1017 (0: off).
    master_node_id : int or None
        Node id of the master's heartbeat (needed when ``consumer_heartbeat_ms`` > 0).
    consumer_heartbeat_ms : int
        0x1016 sub 1: the node reacts when the master's heartbeat is missing this long (0: off).
    sync_period_us : int or None
        0x1006, the node's SYNC monitoring (0: off; None: left as the node has it).
    error_behaviour : int or None
        0x1029 sub 1 (0 pre-operational, 1 no change, 2 stopped; None: left as it is).
    identity : Identity or None
        Checked against 0x1018.
    reset : {"communication", "node", "none"}
        NMT command that starts the start-up ("none": enter pre-operational).
    boot_timeout_s, state_timeout_s : float
        How long to wait for the boot-up, and for each confirmation (mode, state).
    """

    node_id: int
    rpdos: tuple[PdoConfig | None, ...] = ()
    tpdos: tuple[PdoConfig | None, ...] = ()
    producer_heartbeat_ms: int = 100
    master_node_id: int | None = None
    consumer_heartbeat_ms: int = 0
    sync_period_us: int | None = None
    error_behaviour: int | None = None
    identity: Identity | None = None
    reset: str = "communication"
    boot_timeout_s: float = 2.0
    state_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ConfigError(f"node_id (={self.node_id}) must be in [1, 127]")
        for name in ("rpdos", "tpdos"):
            for i, cfg in enumerate(getattr(self, name), 1):
                if cfg is None:
                    continue
                allowed = _RPDO_SIGNALS if name == "rpdos" else _TPDO_SIGNALS
                bad = [s for s in cfg.signals if s not in allowed]
                if bad:
                    raise ConfigError(
                        f"{name}[{i - 1}] (PDO {i}) maps {', '.join(bad)}, which "
                        f"{'a master cannot send' if name == 'rpdos' else 'a node does not send'};"
                        f" allowed: {', '.join(sorted(allowed))}"
                    )
                if cfg.cob_id is None and i > 4:
                    raise ConfigError(f"{name}[{i - 1}] (PDO {i}) needs an explicit cob_id")
        if not 0 <= self.producer_heartbeat_ms <= 0xFFFF:
            raise ConfigError(
                f"producer_heartbeat_ms (={self.producer_heartbeat_ms}) must be in [0, 65535]"
            )
        if not 0 <= self.consumer_heartbeat_ms <= 0xFFFF:
            raise ConfigError(
                f"consumer_heartbeat_ms (={self.consumer_heartbeat_ms}) must be in [0, 65535]"
            )
        if self.consumer_heartbeat_ms and (
            self.master_node_id is None or not 1 <= self.master_node_id <= 127
        ):
            raise ConfigError(
                f"master_node_id (={self.master_node_id}) must be in [1, 127] when "
                "consumer_heartbeat_ms > 0"
            )
        if self.sync_period_us is not None and not 0 <= self.sync_period_us <= 0xFFFFFFFF:
            raise ConfigError(f"sync_period_us (={self.sync_period_us}) must fit UNSIGNED32")
        if self.error_behaviour not in (None, 0, 1, 2):
            raise ConfigError(f"error_behaviour (={self.error_behaviour}) must be 0, 1, 2 or None")
        if self.reset not in ("communication", "node", "none"):
            raise ConfigError(f"reset (={self.reset!r}) must be 'communication', 'node' or 'none'")
        for name in ("boot_timeout_s", "state_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} (={getattr(self, name)}) must be > 0")


@dataclass(frozen=True, slots=True)
class DriveStartup(NodeStartup):
    """Start-up configuration of a CiA 402 drive.

    Attributes
    ----------
    mode : OperationMode
        Mode set through 0x6060 and confirmed on 0x6061.
    abort_connection_option, quick_stop_option, fault_reaction_option : int or None
        0x6007, 0x605A, 0x605E (None: left as the drive has them).
    """

    rpdos: tuple[PdoConfig | None, ...] = DEFAULT_DRIVE_RPDOS
    tpdos: tuple[PdoConfig | None, ...] = DEFAULT_DRIVE_TPDOS
    mode: OperationMode = OperationMode.CYCLIC_SYNCHRONOUS_TORQUE
    abort_connection_option: int | None = None
    quick_stop_option: int | None = None
    fault_reaction_option: int | None = None

    def __post_init__(self) -> None:
        NodeStartup.__post_init__(self)
        if self.mode not in OperationMode.__members__.values():
            raise ConfigError(f"mode (={self.mode!r}) is not a CiA 402 mode of operation")
        for name, high in (
            ("abort_connection_option", 3),
            ("quick_stop_option", 8),
            ("fault_reaction_option", 4),
        ):
            value = getattr(self, name)
            if value is not None and not 0 <= value <= high:
                raise ConfigError(f"{name} (={value}) must be in [0, {high}] or None")


@dataclass(frozen=True, slots=True)
class EncoderStartup(NodeStartup):
    """Start-up configuration of a CiA 406 encoder."""

    tpdos: tuple[PdoConfig | None, ...] = DEFAULT_ENCODER_TPDOS


@dataclass(frozen=True, slots=True)
class _Rx:
    number: int
    codec: PdoCodec
    names: tuple[str, ...]
    #: the decoded values (None appended) in the order of Feedback's signals: a Feedback made
    #: positionally costs half of one from keywords (a master decodes every TPDO of every
    #: cycle); None where a name is no Feedback signal or comes twice (the keywords then)
    pick: Callable[[tuple[int | None, ...]], tuple[int | None, ...]] | None = None

    @classmethod
    def of(cls, number: int, codec: PdoCodec) -> _Rx:
        names = codec.names
        signals = Feedback._fields[3:]
        pick = None
        if set(names) <= set(signals) and len(set(names)) == len(names):
            pick = operator.itemgetter(
                *(names.index(f) if f in names else len(names) for f in signals)
            )
        return cls(number, codec, names, pick)


@dataclass(frozen=True, slots=True)
class _Tx:
    number: int
    cob_id: int
    codec: PdoCodec
    get: Callable[[Setpoint], tuple[int | None, ...]] = field(repr=False)


def reenable_controlword(statusword: int, previous: int, *, reset_allowed: bool) -> int:
    """The controlword that moves a drive back toward OPERATION ENABLED over the cyclic path,
    one command per SYNC cycle (pure; :func:`~drives.cia402.controlword_toward`).

    In FAULT it gives the fault reset: bit 7 low, then high (the rising edge); where not
    ``reset_allowed`` it holds ``previous`` (bit 7 stays as it was: no new edge), so that a reset
    that did not clear the fault is retried at the caller's rate. From SWITCH ON DISABLED on it
    gives shutdown, switch on, enable operation. A statusword of no CiA 402 state: ``previous``.
    """
    try:
        state = state_from_statusword(statusword)
    except ProtocolError:
        return previous
    if state is Cia402State.FAULT and not reset_allowed:
        return previous
    return controlword_toward(state, Cia402State.OPERATION_ENABLED, previous)


def _getter(names: Sequence[str]) -> Callable[[Setpoint], tuple[int | None, ...]]:
    """The values of ``names`` from a Setpoint, as a tuple (one C call: operator.attrgetter)."""
    get = operator.attrgetter(*names)
    if len(names) == 1:
        name = names[0]

        def one(setpoint: Setpoint) -> tuple[int | None, ...]:
            return (getattr(setpoint, name),)

        return one
    return cast("Callable[[Setpoint], tuple[int | None, ...]]", get)


@dataclass(frozen=True)
class DriveScaling:
    """What a CiA 402 drive's own objects say about its units (:meth:`DriveClient.read_scaling`).

    Attributes: the rated torque (0x6076, N·m, motor side) and current (0x6075, A), the largest
    torque (0x6072, per mille of the rated torque), the encoder increments per motor revolution
    (0x608F) and the gear ratio (0x6091, motor revolutions per shaft revolution); the optional
    objects the drive does not have (``absent``: their values were taken from the design).
    """

    rated_torque_nm: float  # 0x6076, motor side
    rated_current_a: float  # 0x6075
    max_torque_permille: int  # 0x6072
    increments_per_rev: float  # 0x608F: increments per motor revolution
    gear_ratio: float  # 0x6091: motor revolutions per shaft revolution
    #: the optional objects the drive does not have, whose values were taken from elsewhere
    absent: tuple[str, ...] = ()

    @property
    def joint_rad_per_increment(self) -> float:
        return 2.0 * math.pi / (self.increments_per_rev * self.gear_ratio)

    @property
    def joint_nm_per_permille(self) -> float:
        return self.gear_ratio * self.rated_torque_nm / 1000.0


@dataclass(frozen=True)
class DriveLimits:
    """Limits to write to a drive, in its own units (None: left as the drive has them).

    Attributes: the software position limits 0x607D (min, max; increments), the max profile
    velocity 0x607F (increments/s), the max torque 0x6072 (per mille of 0x6076).
    """

    position_inc: tuple[int, int] | None = None
    velocity_inc_s: int | None = None
    torque_permille: int | None = None


class NodeClient:
    """Master-side client of one CANopen node (start-up, NMT, SDO, PDO codecs).

    Parameters
    ----------
    network : canopen.Network
        Connected network the caller owns (its bus, its notifier).
    config : NodeStartup
        What to configure.
    object_dictionary : str, Path or ObjectDictionary, optional
        The node's EDS for canopen's convenience API (``client.node.sdo[...]``); the client
        itself never needs it.
    """

    PROFILE: ClassVar[int] = 0

    def __init__(
        self,
        network: canopen.Network,
        config: NodeStartup,
        *,
        object_dictionary: str | Path | ObjectDictionary | None = None,
    ) -> None:
        od = object_dictionary if object_dictionary is not None else ObjectDictionary()
        self.network = network
        self.config = config
        self.node = canopen.RemoteNode(config.node_id, str(od) if isinstance(od, Path) else od)
        network.add_node(self.node)
        nid = config.node_id
        self._rx: dict[int, _Rx] = {}
        self._tx: dict[int, _Tx] = {}
        for number, cfg in enumerate(config.tpdos, 1):
            if cfg is not None:
                cob = cfg.cob_id if cfg.cob_id is not None else cob_ids.tpdo(nid, number)
                codec = PdoCodec(f"TPDO{number} of node {nid}", cfg.entries())
                self._rx[cob] = _Rx.of(number, codec)
        for number, cfg in enumerate(config.rpdos, 1):
            if cfg is not None:
                cob = cfg.cob_id if cfg.cob_id is not None else cob_ids.rpdo(nid, number)
                codec = PdoCodec(f"RPDO{number} of node {nid}", cfg.entries())
                self._tx[number] = _Tx(number, cob, codec, _getter(codec.names))

    # ------------------------------------------------------------- cyclic
    @property
    def tpdo_cob_ids(self) -> frozenset[int]:
        """COB-IDs of the configured TPDOs (to route received frames)."""
        return frozenset(self._rx)

    def tpdo_size(self, cob_id: int) -> int:
        """Data length (bytes) of the configured TPDO ``cob_id``: a frame on it of any other
        length is malformed."""
        return self._rx[cob_id].codec.size

    def rpdo_codec(self, number: int = 1) -> PdoCodec:
        """Codec of a configured RPDO (``.layout()`` prints its frame)."""
        return self._tx[number].codec

    def tpdo_codec(self, number: int = 1) -> PdoCodec:
        """Codec of a configured TPDO."""
        for rx in self._rx.values():
            if rx.number == number:
                return rx.codec
        raise KeyError(f"TPDO{number} of node {self.config.node_id} is not configured")

    def encode_rpdo(self, setpoint: Setpoint, number: int = 1) -> can.Message:
        """The frame of RPDO ``number`` carrying ``setpoint``.

        Raises
        ------
        ProtocolError
            A mapped signal is None or outside its data type (the message names it).
        KeyError
            RPDO ``number`` is not configured.
        """
        tx = self._tx[number]
        values = tx.get(setpoint)
        if None in values:
            missing = [n for n, v in zip(tx.codec.names, values, strict=True) if v is None]
            raise ProtocolError(f"{tx.codec.name}: setpoint has no {', '.join(missing)}")
        data = tx.codec.encode(values)  # type: ignore[arg-type]
        return can.Message(arbitration_id=tx.cob_id, data=data, is_extended_id=False)

    def encode_rpdos(self, setpoint: Setpoint) -> tuple[can.Message, ...]:
        """The frames of every configured RPDO."""
        return tuple(self.encode_rpdo(setpoint, number) for number in self._tx)

    def decode_tpdo(self, msg: can.Message) -> Feedback:
        """Decode a received TPDO of this node.

        Raises
        ------
        ProtocolError
            Not one of this node's configured TPDOs, or shorter than mapped.
        """
        rx = self._rx.get(msg.arbitration_id)
        if rx is None or msg.is_extended_id:
            raise ProtocolError(
                f"frame 0x{msg.arbitration_id:X} is no configured TPDO of node "
                f"{self.config.node_id}"
            )
        values = rx.codec.decode(msg.data)
        if rx.pick is not None:
            return Feedback(
                self.config.node_id, rx.number, msg.timestamp, *rx.pick((*values, None))
            )
        return Feedback(
            self.config.node_id,
            rx.number,
            msg.timestamp,
            **dict(zip(rx.names, values, strict=True)),
        )

    # ------------------------------------------------------------- start-up
    def start_up(self, *, operational: bool = True) -> None:
        """Boot and configure the node (steps 1-6 of the module docstring).

        Raises
        ------
        BusTimeoutError
            No boot-up, no SDO response, or no confirmation in time.
        ProtocolError
            Wrong device profile or identity, an SDO abort (the message names the object).
        """
        self.reset_and_wait()
        self.configure(operational=operational)

    def configure(self, *, operational: bool = True) -> None:
        """Steps 2-6 of :meth:`start_up` on a node that has booted: identity, PDO mappings,
        heartbeat and SYNC monitoring, the profile's objects, NMT start (with ``operational``).

        What the master does again after a node rebooted on its own (a reset it did not
        command, its object dictionary back at its defaults); no NMT reset is sent.

        Raises
        ------
        BusTimeoutError, ProtocolError
            As :meth:`start_up`.
        """
        self.check_identity()
        self.configure_pdos()
        self.configure_monitoring()
        self._configure_profile()
        if operational:
            self.nmt(NmtCommand.START, confirm=True)

    def nmt(self, command: NmtCommand, *, confirm: bool = False) -> None:
        """Send an NMT command to this node.

        With ``confirm`` (and a heartbeat producer configured), wait until a heartbeat reports the
        commanded state (within ``state_timeout_s`` plus two heartbeat periods).

        Raises
        ------
        BusTimeoutError
            ``confirm`` and no heartbeat with the state came in time.
        """
        cfg = self.config
        wanted = _NMT_TARGET.get(command)
        if not confirm or wanted is None or not cfg.producer_heartbeat_ms:
            self.node.nmt.send_command(int(command))
            return
        seen = threading.Event()

        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) == 1 and data[0] & 0x7F == wanted:
                seen.set()

        cob = heartbeat_cob_id(cfg.node_id)
        self.network.subscribe(cob, on_heartbeat)
        try:
            self.node.nmt.send_command(int(command))
            timeout = cfg.state_timeout_s + 2 * cfg.producer_heartbeat_ms / 1000
            if not seen.wait(timeout):
                raise BusTimeoutError(
                    f"node {cfg.node_id}: no heartbeat with NMT state 0x{wanted:02X} within "
                    f"{timeout} s of NMT {command.name}"
                )
        finally:
            self.network.unsubscribe(cob, on_heartbeat)

    def reset_and_wait(self) -> None:
        """NMT reset (as configured) and wait for the boot-up message."""
        cfg = self.config
        if cfg.reset == "none":
            self.nmt(NmtCommand.ENTER_PRE_OPERATIONAL)
            return
        booted = threading.Event()

        def on_bootup(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) == 1 and data[0] == BOOTUP_STATE:
                booted.set()

        cob = heartbeat_cob_id(cfg.node_id)
        self.network.subscribe(cob, on_bootup)
        try:
            self.nmt(
                NmtCommand.RESET_NODE if cfg.reset == "node" else NmtCommand.RESET_COMMUNICATION
            )
            if not booted.wait(cfg.boot_timeout_s):
                raise BusTimeoutError(
                    f"node {cfg.node_id}: no boot-up message (0x{cob:03X}#00) within "
                    f"{cfg.boot_timeout_s} s after NMT reset {cfg.reset}"
                )
        finally:
            self.network.unsubscribe(cob, on_bootup)

    def check_identity(self) -> Identity:
        """Read 0x1000 and 0x1018; check the profile and the expected identity.

        Raises
        ------
        ProtocolError
            Another device profile, or an identity field that differs.
        """
        nid = self.config.node_id
        device_type = self.read(0x1000, 0, _U32)
        if device_type & 0xFFFF != self.PROFILE:
            raise ProtocolError(
                f"node {nid}: device type 0x{device_type:08X} is CiA {device_type & 0xFFFF}, "
                f"expected CiA {self.PROFILE}"
            )
        entries = self.read(0x1018, 0, _U8)
        got: list[int | None] = [None] * 4
        for sub in range(1, min(entries, 3) + 1):
            got[sub - 1] = self.read(0x1018, sub, _U32)
        if entries >= 4:
            got[3] = self._read_serial()
        identity = Identity(got[0] or 0, got[1] or 0, got[2], got[3])
        want = self.config.identity
        if want is not None:
            for name in ("vendor_id", "product_code", "revision", "serial"):
                expected = getattr(want, name)
                actual = getattr(identity, name)
                if expected is not None and expected != actual:
                    shown = "absent" if actual is None else f"0x{actual:08X}"
                    raise ProtocolError(
                        f"node {nid}: 0x1018 {name} is {shown}, expected 0x{expected:08X}"
                    )
        return identity

    def _read_serial(self) -> int:
        """0x1018 sub 4, watching every expedited answer to it for :data:`DUPLICATE_WINDOW_S`
        after the first (canopen's SDO client keeps the first and drops the rest).

        Raises
        ------
        DuplicateNodeError
            Answers with different serial numbers.
        """
        nid = self.config.node_id
        answers: list[int] = []

        def on_response(can_id: int, data: bytearray, timestamp: float) -> None:
            # expedited upload response (scs 2, e = s = 1) of 0x1018 sub 4 with 4 data bytes
            if len(data) == 8 and data[0] & 0xE3 == 0x43 and data[1:4] == b"\x18\x10\x04":
                answers.append(int.from_bytes(data[4:8], "little"))

        cob = cob_ids.sdo_response(nid)
        self.network.subscribe(cob, on_response)
        try:
            serial = self.read(0x1018, 4, _U32)
            time.sleep(DUPLICATE_WINDOW_S)
        finally:
            self.network.unsubscribe(cob, on_response)
        distinct = list(dict.fromkeys(answers))
        if len(distinct) > 1:
            raise DuplicateNodeError(nid, distinct)
        return serial

    def configure_pdos(self) -> None:
        """Configure (or disable) every RPDO and TPDO the node has, by the CiA 301 procedure."""
        for receive in (True, False):
            wanted = self.config.rpdos if receive else self.config.tpdos
            for number in range(1, 513):
                comm = (0x1400 if receive else 0x1800) + number - 1
                try:
                    cob_word = self.read(comm, 1, _U32, missing_ok=True)
                except _MissingError:
                    break
                cfg = wanted[number - 1] if number <= len(wanted) else None
                self._configure_pdo(receive, number, cob_word, cfg)

    def _configure_pdo(
        self, receive: bool, number: int, cob_word: int, cfg: PdoConfig | None
    ) -> None:
        comm = (0x1400 if receive else 0x1800) + number - 1
        mapping = comm + 0x200
        if not cob_word & _COB_INVALID:
            self.write(comm, 1, cob_word | _COB_INVALID, _U32)
        if cfg is None:
            return
        nid = self.config.node_id
        if cfg.cob_id is not None:
            cob = cfg.cob_id
        else:
            cob = cob_ids.rpdo(nid, number) if receive else cob_ids.tpdo(nid, number)
        self.write(comm, 2, cfg.transmission_type, _U8)
        if not receive:
            self._write_optional(comm, 3, cfg.inhibit_time_100us, "inhibit time")
        self._write_optional(comm, 5, cfg.event_timer_ms, "event timer")
        self.write(mapping, 0, 0, _U8)
        for sub, entry in enumerate(cfg.entries(), 1):
            self.write(mapping, sub, entry.mapping_word, _U32)
        self.write(mapping, 0, len(cfg.signals), _U8)
        self.write(comm, 1, cob | (cob_word & _COB_NO_RTR), _U32)

    def _write_optional(self, index: int, sub: int, value: int, what: str) -> None:
        try:
            self.write(index, sub, value, _U16, missing_ok=True)
        except _MissingError:
            if value:
                raise ProtocolError(
                    f"node {self.config.node_id}: 0x{index:04X}:{sub:02X} ({what}) does not exist,"
                    f" cannot set {value}"
                ) from None

    def configure_monitoring(self) -> None:
        """Heartbeat producer and consumer, SYNC period, error behaviour."""
        cfg = self.config
        self.write(0x1017, 0, cfg.producer_heartbeat_ms, _U16)
        if cfg.consumer_heartbeat_ms:
            entries = self.read(0x1016, 0, _U8)
            if entries < 1:
                raise ProtocolError(f"node {cfg.node_id}: 0x1016 has no consumer heartbeat entry")
            assert cfg.master_node_id is not None  # checked by NodeStartup
            self.write(0x1016, 1, (cfg.master_node_id << 16) | cfg.consumer_heartbeat_ms, _U32)
        if cfg.sync_period_us is not None:
            self.write(0x1006, 0, cfg.sync_period_us, _U32)
        if cfg.error_behaviour is not None:
            self.write(0x1029, 1, cfg.error_behaviour, _U8)

    def _configure_profile(self) -> None:
        """Profile-specific start-up (step 5)."""

    # ------------------------------------------------------------- SDO
    def read(self, index: int, subindex: int, data_type: int, *, missing_ok: bool = False) -> int:
        """SDO upload of an integer object with its standard data type.

        Raises
        ------
        ProtocolError
            SDO abort (names object and code).
        BusTimeoutError
            No response.
        """
        raw = self._sdo(index, subindex, None, missing_ok)
        dtype = DATA_TYPES[data_type]
        if len(raw) != dtype.bits // 8:
            raise ProtocolError(
                f"node {self.config.node_id}: 0x{index:04X}:{subindex:02X} returned {len(raw)} "
                f"bytes, {dtype.name} has {dtype.bits // 8}"
            )
        return int(struct.unpack("<" + dtype.fmt, raw)[0])

    def read_optional(self, index: int, subindex: int, data_type: int) -> int | None:
        """:meth:`read` of an optional object: None where the node does not have it (abort
        0x06020000 or 0x06090011)."""
        try:
            return self.read(index, subindex, data_type, missing_ok=True)
        except _MissingError:
            return None

    def write(
        self, index: int, subindex: int, value: int, data_type: int, *, missing_ok: bool = False
    ) -> None:
        """SDO download of an integer object with its standard data type (errors: :meth:`read`)."""
        dtype = DATA_TYPES[data_type]
        if not dtype.low <= value <= dtype.high:
            raise ProtocolError(
                f"node {self.config.node_id}: 0x{index:04X}:{subindex:02X} = {value} outside "
                f"{dtype.name}"
            )
        self._sdo(index, subindex, struct.pack("<" + dtype.fmt, value), missing_ok)

    def _sdo(self, index: int, subindex: int, data: bytes | None, missing_ok: bool) -> bytes:
        nid = self.config.node_id
        service = "upload" if data is None else "download"
        what = f"node {nid}: SDO {service} 0x{index:04X}:{subindex:02X}"
        try:
            if data is None:
                return bytes(self.node.sdo.upload(index, subindex))
            self.node.sdo.download(index, subindex, data)
            return data
        except SdoAbortedError as err:
            if missing_ok and err.code in (_ABORT_NOT_IN_OD, _ABORT_NO_SUBINDEX):
                raise _MissingError from err
            shown = "" if data is None else f" = {data.hex()}"
            raise ProtocolError(f"{what}{shown} aborted: {err}") from err
        except SdoCommunicationError as err:
            raise BusTimeoutError(f"{what}: {err}") from err


class _MissingError(Exception):
    """Internal: an optional object is absent (0x06020000 / 0x06090011)."""


class DriveClient(NodeClient):
    """Master-side client of a CiA 402 drive (see the module docstring)."""

    PROFILE: ClassVar[int] = 402
    config: DriveStartup

    def __init__(
        self,
        network: canopen.Network,
        config: DriveStartup,
        *,
        object_dictionary: str | Path | ObjectDictionary | None = None,
    ) -> None:
        super().__init__(network, config, object_dictionary=object_dictionary)
        self._controlword: int | None = None

    def read_scaling(self, fallback: DriveScaling | None = None) -> DriveScaling:
        """The drive's units by SDO: 0x6076, 0x6075, 0x6072, 0x608F and 0x6091.

        0x608F and 0x6091 are optional in CiA 402: where the drive does not have one (abort
        0x06020000 / 0x06090011) its value is taken from ``fallback`` and its index named in
        :attr:`DriveScaling.absent`.

        Raises
        ------
        ProtocolError
            An optional object is absent and there is no ``fallback``; or another abort.
        """
        absent: list[str] = []
        ratio = self._optional_fraction(0x6091, "gear ratio", absent)
        inc = self._optional_fraction(0x608F, "position encoder resolution", absent)
        if absent:
            if fallback is None:
                raise ProtocolError(
                    f"node {self.config.node_id}: {' and '.join(absent)} absent and nothing to "
                    "take in their place"
                )
            ratio = fallback.gear_ratio if ratio is None else ratio
            inc = fallback.increments_per_rev if inc is None else inc
        assert ratio is not None
        assert inc is not None
        return DriveScaling(
            rated_torque_nm=self.read(0x6076, 0, _U32) / 1000.0,
            rated_current_a=self.read(0x6075, 0, _U32) / 1000.0,
            max_torque_permille=self.read(0x6072, 0, _U16),
            increments_per_rev=inc,
            gear_ratio=ratio,
            absent=tuple(absent),
        )

    def write_limits(self, limits: DriveLimits) -> None:
        """Write the limits that are given (0x607D, 0x607F, 0x6072) and read each back.

        Raises
        ------
        ProtocolError
            An abort, or a value read back that is not the one written (names the object).
        """
        writes: list[tuple[int, int, int, int]] = []
        if limits.position_inc is not None:
            low, high = limits.position_inc
            writes += [(0x607D, 1, low, _I32), (0x607D, 2, high, _I32)]
        if limits.velocity_inc_s is not None:
            writes.append((0x607F, 0, limits.velocity_inc_s, _U32))
        if limits.torque_permille is not None:
            writes.append((0x6072, 0, limits.torque_permille, _U16))
        for index, sub, value, dtype in writes:
            self.write(index, sub, value, dtype)
            back = self.read(index, sub, dtype)
            if back != value:
                raise ProtocolError(
                    f"node {self.config.node_id}: 0x{index:04X}:{sub:02X} reads back {back} after "
                    f"{value} was written"
                )

    def _optional_fraction(self, index: int, name: str, absent: list[str]) -> float | None:
        """sub 1 / sub 2 of ``index``; None (its name appended to ``absent``) where absent."""
        num = self.read_optional(index, 1, _U32)
        den = self.read_optional(index, 2, _U32) if num is not None else None
        if num is None or den is None:
            absent.append(f"0x{index:04X} ({name})")
            return None
        if den == 0:
            raise ProtocolError(f"node {self.config.node_id}: 0x{index:04X}:02 ({name}) is 0")
        return num / den

    def _configure_profile(self) -> None:
        cfg = self.config
        for index, value in (
            (0x6007, cfg.abort_connection_option),
            (0x605A, cfg.quick_stop_option),
            (0x605E, cfg.fault_reaction_option),
        ):
            if value is not None:
                self.write(index, 0, value, _I16)
        self.set_mode(cfg.mode)

    def set_mode(self, mode: OperationMode) -> None:
        """Write 0x6060 and wait until 0x6061 shows it.

        Raises
        ------
        ProtocolError
            0x6502 does not advertise ``mode``.
        BusTimeoutError
            0x6061 did not follow within ``state_timeout_s``.
        """
        nid = self.config.node_id
        if mode is not OperationMode.NO_MODE:
            offered = supported_modes(self.read(0x6502, 0, _U32))
            if mode not in offered:
                names = ", ".join(sorted(m.label for m in offered)) or "none"
                raise ProtocolError(
                    f"node {nid}: mode {mode.label} not supported (0x6502: {names})"
                )
        self.write(0x6060, 0, int(mode), _I8)
        deadline = time.monotonic() + self.config.state_timeout_s
        while (shown := self.read(0x6061, 0, _I8)) != mode:
            if time.monotonic() > deadline:
                raise BusTimeoutError(
                    f"node {nid}: 0x6061 shows mode {shown}, not {int(mode)}, after "
                    f"{self.config.state_timeout_s} s"
                )

    def read_statusword(self) -> int:
        """0x6041 by SDO."""
        return self.read(0x6041, 0, _U16)

    def read_state(self) -> Cia402State:
        """The CiA 402 state, from the statusword read by SDO."""
        return state_from_statusword(self.read_statusword())

    def write_controlword(self, controlword: int) -> None:
        """0x6040 by SDO (a cyclic RPDO that maps the controlword overrides it at its next SYNC)."""
        self.write(0x6040, 0, controlword, _U16)
        self._controlword = controlword

    def walk_to(self, target: Cia402State, timeout_s: float | None = None) -> Cia402State:
        """Walk the state machine to ``target`` by SDO, one commanded transition at a time.

        Each step sends :func:`~drives.cia402.controlword_toward` and waits for the statusword
        to leave the state; :func:`~drives.cia402.next_state` says whether the step is expected to
        move the drive at all (the first half of a fault reset edge is not).

        Raises
        ------
        BusTimeoutError
            The drive did not reach ``target`` in time (the message says where it stuck, and the
            error code 0x603F when it is in FAULT).
        """
        nid = self.config.node_id
        limit = self.config.state_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + limit
        previous = self._controlword
        if previous is None:
            previous = self.read(0x6040, 0, _U16)
        state = self.read_state()
        while state is not target:
            controlword = controlword_toward(state, target, previous)
            expected = next_state(state, controlword, previous_controlword=previous)
            self.write_controlword(controlword)
            previous = controlword
            waiting = state in (
                Cia402State.NOT_READY_TO_SWITCH_ON,
                Cia402State.FAULT_REACTION_ACTIVE,
                Cia402State.QUICK_STOP_ACTIVE,
            )
            while True:
                new = self.read_state()
                if new is not state or (expected is state and not waiting):
                    break
                if time.monotonic() > deadline:
                    detail = ""
                    if state is Cia402State.FAULT:
                        detail = f", error code 0x603F = 0x{self.read(0x603F, 0, _U16):04X}"
                    raise BusTimeoutError(
                        f"node {nid}: still {state.label} {limit} s after controlword "
                        f"0x{controlword:04X}, wanted {target.label}{detail}"
                    )
            state = new
        return state

    def enable(
        self, timeout_s: float | None = None, *, torque_limit_permille: int | None = None
    ) -> Setpoint:
        """Make the targets safe for the mode in force, then walk to OPERATION ENABLED.

        CSP: target position = position actual (no jump); CSV: target velocity 0; CST: target
        torque 0. With ``torque_limit_permille`` the enable runs with 0x6072 at most that (a
        first enable at a reduced torque), and 0x6072 is written back once enabled. Returns the
        :class:`Setpoint` that holds the drive where it is, for the first cyclic RPDO.
        """
        if torque_limit_permille is not None:
            full = self.read(0x6072, 0, _U16)
            self.write(0x6072, 0, min(full, torque_limit_permille), _U16)
            setpoint = self.enable(timeout_s)
            self.write(0x6072, 0, full, _U16)
            return setpoint
        mode = self.read(0x6061, 0, _I8)
        position = 0
        if mode == OperationMode.CYCLIC_SYNCHRONOUS_POSITION:
            position = self.read(0x6064, 0, _I32)
            self.write(0x607A, 0, position, _I32)
        elif mode == OperationMode.CYCLIC_SYNCHRONOUS_VELOCITY:
            self.write(0x60FF, 0, 0, _I32)
        elif mode == OperationMode.CYCLIC_SYNCHRONOUS_TORQUE:
            self.write(0x6071, 0, 0, _I16)
        self.walk_to(Cia402State.OPERATION_ENABLED, timeout_s)
        return Setpoint(
            controlword=COMMAND_CONTROLWORD[Command.ENABLE_OPERATION], target_position=position
        )

    def quick_stop(self, timeout_s: float | None = None) -> Cia402State:
        """Quick stop by SDO and wait for the stop to end (SWITCH ON DISABLED, or QUICK STOP ACTIVE
        at standstill for the options 5..8)."""
        nid = self.config.node_id
        limit = self.config.state_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + limit
        self.write_controlword(COMMAND_CONTROLWORD[Command.QUICK_STOP])
        while True:
            statusword = self.read_statusword()
            state = state_from_statusword(statusword)
            if state is Cia402State.SWITCH_ON_DISABLED or quick_stop_done(statusword):
                return state
            if state is Cia402State.FAULT:
                return state
            if time.monotonic() > deadline:
                raise BusTimeoutError(f"node {nid}: quick stop not done after {limit} s")

    def disable(self, timeout_s: float | None = None) -> Cia402State:
        """Walk to SWITCH ON DISABLED (power stage off)."""
        return self.walk_to(Cia402State.SWITCH_ON_DISABLED, timeout_s)

    def shutdown(self, timeout_s: float | None = None) -> None:
        """Graceful end: quick stop if enabled, power stage off, NMT stop."""
        state = self.read_state()
        if state is Cia402State.OPERATION_ENABLED:
            state = self.quick_stop(timeout_s)
        if state is not Cia402State.FAULT:
            self.disable(timeout_s)
        self.nmt(NmtCommand.STOP, confirm=True)


class EncoderClient(NodeClient):
    """Master-side client of a CiA 406 encoder."""

    PROFILE: ClassVar[int] = 406
    config: EncoderStartup

    def read_position(self) -> int:
        """0x6004 by SDO (measuring units)."""
        return self.read(0x6004, 0, _U32)

    def read_units(self) -> tuple[int, int]:
        """``(resolution, range)`` by SDO: measuring units per revolution (0x6001) and the
        total measuring range (0x6002), after which the position value wraps."""
        return self.read(0x6001, 0, _U32), self.read(0x6002, 0, _U32)
