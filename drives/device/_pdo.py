"""Device-side PDO channels: configuration read from the object dictionary, checked as CiA 301
asks, compiled into a shared :class:`~drives.codec.PdoCodec`.

Communication parameter (0x1400+n-1 RPDO, 0x1800+n-1 TPDO): sub 1 COB-ID (bit 31 = not valid,
bit 30 = no RTR, bit 29 = 29-bit id: refused), sub 2 transmission type (0..240 synchronous, 254/255
event driven; 241..253 refused), sub 3 inhibit time (TPDO, 100 µs), sub 5 event timer (ms; RPDO:
deadline monitoring). Mapping parameter (0x1600+n-1, 0x1A00+n-1): sub 0 number of entries, sub 1..8
``index << 16 | subindex << 8 | bits``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from drives.codec import MAX_PDO_BITS, PdoCodec, PdoEntry
from drives.device._store import Key, ObjectStore
from drives.objects import DATA_TYPES, SIGNALS
from hil.core.errors import ConfigError

__all__ = [
    "COB_EXTENDED",
    "COB_INVALID",
    "COB_NO_RTR",
    "RPDO_COMM",
    "RPDO_MAP",
    "TPDO_COMM",
    "TPDO_MAP",
    "PdoChannel",
    "build_channel",
    "check_cob_id",
    "check_mapping",
    "check_mapping_entry",
    "check_transmission_type",
    "restricted_can_id",
]

RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
COB_INVALID = 1 << 31
COB_NO_RTR = 1 << 30
COB_EXTENDED = 1 << 29
MAX_ENTRIES = 8

ABORT_CANNOT_MAP = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_INCOMPATIBLE = 0x06040043
ABORT_INVALID_VALUE = 0x06090030
ABORT_NOT_IN_OD = 0x06020000

_SIGNAL_NAMES = {(s.index, s.subindex): s.name for s in SIGNALS.values()}

# CiA 301 table 3: CAN-IDs that no PDO, SYNC or EMCY may use.
_RESTRICTED = (
    (0x000, 0x000),
    (0x001, 0x07F),
    (0x101, 0x180),
    (0x581, 0x5FF),
    (0x601, 0x67F),
    (0x6E0, 0x6FF),
    (0x701, 0x77F),
    (0x780, 0x7FF),
)


def restricted_can_id(can_id: int) -> bool:
    """True for the CAN-IDs CiA 301 reserves for NMT, SDO, heartbeat and LSS."""
    return any(low <= can_id <= high for low, high in _RESTRICTED)


@dataclass(eq=False, slots=True)
class PdoChannel:
    """One RPDO or TPDO: its configuration and its run-time state.

    The configuration fields are fixed once built (a write to the PDO's parameters builds a new
    channel), so what the cyclic path asks of them (``valid``, ``synchronous``, the error keys)
    is computed once here rather than per SYNC.
    """

    receive: bool
    number: int
    cob_word: int
    trans_type: int
    event_timer_ms: int
    inhibit_100us: int
    codec: PdoCodec
    keys: tuple[Key, ...]
    pending: tuple[int, ...] | None = None
    #: times in integer microseconds of the injected clock
    last_rx: int | None = None
    sync_count: int = 0
    last_data: bytes | None = None
    next_event: int = 0
    inhibit_until: int = 0
    #: COB-ID bit 31 clear: the PDO exists
    valid: bool = field(init=False)
    #: transmission type 0..240
    synchronous: bool = field(init=False)
    #: the 11-bit CAN-ID
    cob_id: int = field(init=False)
    #: the error manager's keys of a short, a long and a timed-out PDO (``"com:RPDO1:short"``)
    error_short: str = field(init=False)
    error_long: str = field(init=False)
    error_timeout: str = field(init=False)

    def __post_init__(self) -> None:
        self.valid = not self.cob_word & COB_INVALID
        self.synchronous = self.trans_type <= 240
        self.cob_id = self.cob_word & 0x7FF
        cause = f"{'R' if self.receive else 'T'}PDO{self.number}"
        self.error_short = f"com:{cause}:short"
        self.error_long = f"com:{cause}:long"
        self.error_timeout = f"com:{cause}:timeout"

    def reset_runtime(self) -> None:
        """Forget received data, counters and timers (NMT state change, reconfiguration)."""
        self.pending = None
        self.last_rx = None
        self.sync_count = 0
        self.last_data = None
        self.next_event = 0
        self.inhibit_until = 0


def check_mapping_entry(store: ObjectStore, word: int, receive: bool) -> PdoEntry:
    """Check one mapping entry; raise the SDO abort CiA 301 gives for a bad one."""
    index, subindex, bits = word >> 16, (word >> 8) & 0xFF, word & 0xFF
    obj = store.object_dictionary.get(index)
    if obj is None:
        raise SdoAbortedError(ABORT_NOT_IN_OD)
    if index < 0x0008:  # dummy entry: its index is its data type
        if not receive or not isinstance(obj, ODVariable) or subindex != 0:
            raise SdoAbortedError(ABORT_CANNOT_MAP)
        dtype = DATA_TYPES.get(index)
        if dtype is None or dtype.bits != bits:
            raise SdoAbortedError(ABORT_INCOMPATIBLE)
        return PdoEntry(f"dummy{index:04X}", index, 0, index)
    var = store.find(index, subindex)
    if not var.pdo_mappable or var.data_type not in DATA_TYPES:
        raise SdoAbortedError(ABORT_CANNOT_MAP)
    if receive and not var.writable:
        raise SdoAbortedError(ABORT_CANNOT_MAP)
    if not receive and not var.readable:
        raise SdoAbortedError(ABORT_CANNOT_MAP)
    if bits != DATA_TYPES[var.data_type].bits:
        raise SdoAbortedError(ABORT_INCOMPATIBLE)
    name = _SIGNAL_NAMES.get((index, subindex), var.name)
    return PdoEntry(name, index, subindex, var.data_type)


def check_mapping(store: ObjectStore, words: list[int], receive: bool) -> list[PdoEntry]:
    """Check a whole mapping (sub 0 = n written): entries and total length."""
    if len(words) > MAX_ENTRIES:
        raise SdoAbortedError(ABORT_PDO_LENGTH)
    entries = []
    for word in words:
        if word == 0:
            raise SdoAbortedError(ABORT_INCOMPATIBLE)
        entries.append(check_mapping_entry(store, word, receive))
    if sum(e.bits for e in entries) > MAX_PDO_BITS:
        raise SdoAbortedError(ABORT_PDO_LENGTH)
    return entries


def check_cob_id(old: int, new: int) -> None:
    """Check a write of a PDO (or EMCY) COB-ID entry."""
    if new & COB_EXTENDED or new & 0x1FFFF800:
        raise SdoAbortedError(ABORT_INVALID_VALUE)
    if new & COB_INVALID:
        return
    if not old & COB_INVALID and (old & 0x7FF) != (new & 0x7FF):
        raise SdoAbortedError(ABORT_INVALID_VALUE)  # CAN-ID changed while the PDO exists
    if restricted_can_id(new & 0x7FF):
        raise SdoAbortedError(ABORT_INVALID_VALUE)


def check_transmission_type(value: int) -> None:
    """0..240 (synchronous), 254, 255 (event driven); RTR-only and reserved types refused."""
    if 240 < value < 254:
        raise SdoAbortedError(ABORT_INVALID_VALUE)


def build_channel(store: ObjectStore, receive: bool, number: int) -> PdoChannel | None:
    """The channel ``number`` (1-based) as the object dictionary now configures it.

    Returns None when the EDS has no such PDO.

    Raises
    ------
    ConfigError
        The power-on configuration (EDS default or node parameter) maps something unmappable.
    """
    comm = (RPDO_COMM if receive else TPDO_COMM) + number - 1
    mapping = (RPDO_MAP if receive else TPDO_MAP) + number - 1
    values = store.values
    if (comm, 1) not in values or (mapping, 0) not in values:
        return None
    name = f"{'RPDO' if receive else 'TPDO'}{number} of node {store.id}"
    count = values[(mapping, 0)]
    words = [values.get((mapping, sub), 0) for sub in range(1, count + 1)]
    try:
        entries = check_mapping(store, words, receive)
    except SdoAbortedError as err:
        raise ConfigError(f"{name}: mapping 0x{mapping:04X} is invalid: {err}") from err
    codec = PdoCodec(name, entries)
    keys = tuple((e.index, e.subindex) for e in entries if not e.dummy)
    return PdoChannel(
        receive=receive,
        number=number,
        cob_word=values[(comm, 1)],
        trans_type=values.get((comm, 2), 255),
        event_timer_ms=values.get((comm, 5), 0),
        inhibit_100us=values.get((comm, 3), 0),
        codec=codec,
        keys=keys,
    )
