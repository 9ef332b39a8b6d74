"""Object dictionary knowledge shared by both sides: the shipped EDS files, CANopen data types,
and the catalogue of the CiA 301 / 402 / 406 objects the bench exchanges by PDO.

Both the emulated device (:mod:`drives.device`) and the master-side client (:mod:`drives.client`)
import this module; neither imports the other. The client never reads the emulator's EDS to talk
to a drive: it uses the standard data types listed here, so it works unchanged against a physical
CiA 402 drive whose EDS it has never seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from canopen.objectdictionary import ObjectDictionary, import_od

from hil.core.errors import ConfigError

__all__ = [
    "CLOCK_MODES",
    "CLOCK_MODE_INDEX",
    "DATA_TYPES",
    "EDS_FILES",
    "SIGNALS",
    "DataType",
    "Signal",
    "eds_path",
    "load_object_dictionary",
]

_EDS_DIR = Path(__file__).resolve().parent / "eds"

#: manufacturer object of the emulated drive (UNSIGNED8, ro): the clock it runs on. A physical
#: drive has no such object (0x06020000): it runs on the wall clock.
CLOCK_MODE_INDEX = 0x2002
#: 0x2002 value -> clock mode: 0 the wall clock (``realtime``), 1 simulated time advanced one
#: period per SYNC (``lockstep``)
CLOCK_MODES: dict[int, str] = {0: "realtime", 1: "lockstep"}

#: kind -> file name of the EDS shipped in ``drives/eds``.
EDS_FILES: dict[str, str] = {"drive": "servo_drive.eds", "encoder": "encoder.eds"}


def eds_path(kind: str = "drive") -> str:
    """Path of a shipped EDS file, as the ``str`` that canopen takes.

    Parameters
    ----------
    kind : {"drive", "encoder"}
        ``"drive"``: the emulated CiA 402 servo drive (device type 0x00020192);
        ``"encoder"``: the emulated CiA 406 multi-turn rotary encoder (device type 0x00020196).

    Returns
    -------
    str
        Absolute path, as canopen's ``import_od`` wants it (a :class:`pathlib.Path` fails there):
        ``canopen.RemoteNode(5, eds_path())``, ``import_od(eds_path("encoder"), 9)``.

    Raises
    ------
    ConfigError
        ``kind`` is not one of the shipped kinds.
    """
    try:
        name = EDS_FILES[kind]
    except KeyError:
        allowed = ", ".join(repr(k) for k in EDS_FILES)
        raise ConfigError(f"eds_path: unknown kind {kind!r}; allowed: {allowed}") from None
    return str(_EDS_DIR / name)


def load_object_dictionary(eds: str | Path, node_id: int) -> ObjectDictionary:
    """Parse an EDS file with ``canopen.objectdictionary.import_od`` (``$NODEID`` resolved).

    Raises
    ------
    ConfigError
        The file is missing or ``canopen`` cannot parse it (the message names the file).
    """
    path = Path(eds)
    if not path.is_file():
        raise ConfigError(f"EDS file {path} does not exist")
    try:
        return import_od(str(path), node_id)
    except Exception as err:  # canopen raises ValueError, KeyError, configparser errors ...
        raise ConfigError(f"EDS file {path}: canopen cannot load it: {err}") from err


@dataclass(frozen=True, slots=True)
class DataType:
    """A CANopen basic data type that fits a PDO (CiA 301 table 44).

    Attributes
    ----------
    code : int
        Object dictionary index of the type (0x0005 = UNSIGNED8 ...).
    name : str
        CiA name, e.g. ``"INTEGER16"``.
    fmt : str
        ``struct`` format character (little endian is applied by the codec).
    bits : int
        Width in bits.
    low, high : int
        Value range of the type.
    """

    code: int
    name: str
    fmt: str
    bits: int
    low: int
    high: int


def _int_type(code: int, name: str, fmt: str, bits: int, signed: bool) -> DataType:
    if signed:
        return DataType(code, name, fmt, bits, -(1 << (bits - 1)), (1 << (bits - 1)) - 1)
    return DataType(code, name, fmt, bits, 0, (1 << bits) - 1)


#: data type code -> DataType, for the types the PDO codecs support (byte-aligned integers).
DATA_TYPES: dict[int, DataType] = {
    t.code: t
    for t in (
        _int_type(0x0001, "BOOLEAN", "B", 8, False),
        _int_type(0x0002, "INTEGER8", "b", 8, True),
        _int_type(0x0003, "INTEGER16", "h", 16, True),
        _int_type(0x0004, "INTEGER32", "i", 32, True),
        _int_type(0x0005, "UNSIGNED8", "B", 8, False),
        _int_type(0x0006, "UNSIGNED16", "H", 16, False),
        _int_type(0x0007, "UNSIGNED32", "I", 32, False),
        _int_type(0x0015, "INTEGER64", "q", 64, True),
        _int_type(0x001B, "UNSIGNED64", "Q", 64, False),
    )
}


@dataclass(frozen=True, slots=True)
class Signal:
    """A standard object that the bench maps into PDOs, with its CiA data type and unit.

    ``name`` is also the attribute of :class:`drives.client.Setpoint` (RPDO side) or
    :class:`drives.client.Feedback` (TPDO side) that carries it.
    """

    name: str
    index: int
    subindex: int
    data_type: int
    unit: str
    description: str

    @property
    def type(self) -> DataType:
        """The :class:`DataType` of the object."""
        return DATA_TYPES[self.data_type]


#: signal name -> Signal: the CiA 402 (drive) and CiA 406 (encoder) process objects.
SIGNALS: dict[str, Signal] = {
    s.name: s
    for s in (
        Signal("controlword", 0x6040, 0, 0x0006, "-", "CiA 402 controlword"),
        Signal("modes_of_operation", 0x6060, 0, 0x0002, "-", "8 CSP, 9 CSV, 10 CST"),
        Signal("target_torque", 0x6071, 0, 0x0003, "per mille of 0x6076", "CST target"),
        Signal("target_velocity", 0x60FF, 0, 0x0004, "increments/s", "CSV target"),
        Signal("target_position", 0x607A, 0, 0x0004, "increments", "CSP target"),
        Signal("max_torque", 0x6072, 0, 0x0006, "per mille of 0x6076", "torque limit"),
        Signal("statusword", 0x6041, 0, 0x0006, "-", "CiA 402 statusword"),
        Signal("modes_of_operation_display", 0x6061, 0, 0x0002, "-", "active mode"),
        Signal("position_actual", 0x6064, 0, 0x0004, "increments", "position actual value"),
        Signal("velocity_actual", 0x606C, 0, 0x0004, "increments/s", "velocity actual value"),
        Signal("torque_actual", 0x6077, 0, 0x0003, "per mille of 0x6076", "torque actual value"),
        Signal("current_actual", 0x6078, 0, 0x0003, "per mille of 0x6075", "current actual"),
        Signal("error_code", 0x603F, 0, 0x0006, "-", "CiA 402 error code of the last fault"),
        Signal("error_register", 0x1001, 0, 0x0005, "-", "CiA 301 error register"),
        Signal("position_value", 0x6004, 0, 0x0007, "measuring units", "CiA 406 position"),
    )
}
