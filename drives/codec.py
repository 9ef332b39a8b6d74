"""PDO codecs: one precompiled ``struct.Struct`` per PDO mapping, shared by device and master.

Why not canopen's own PDO machinery in the cyclic path: ``benchmarks/bench_pdo_codec.py`` measures
it side by side. canopen encodes a mapped value through ``PdoVariable.raw`` (one
``ODVariable.encode_raw`` plus a bytearray splice per signal) and decodes through a slice and an
``unpack`` per signal; a precompiled ``struct.Struct`` packs or unpacks the whole frame in one C
call. Measured side by side (median µs per call, default RPDO1 encode / TPDO1 decode, 2-core dev
container): canopen PdoMap 6.8 / 17.1, :class:`PdoCodec` 0.24 / 0.28 -- 28x / 60x.
canopen still does everything else: EDS parsing, the object dictionary, SDO.

Layout. CANopen PDOs are little endian; mapped objects follow each other from bit 0 of byte 0 in
mapping order. The bench maps byte-aligned integer objects only (8, 16, 32, 64 bit), so a mapping
``(a: UNSIGNED16, b: INTEGER16)`` is the frame::

    byte   0        1        2        3
         +--------+--------+--------+--------+
         | a (LSB first)   | b (LSB first)   |
         +--------+--------+--------+--------+
    bits   0 ............15 16 ...........31

which is ``struct.Struct("<Hh")``. Dummy entries (index 0x0002..0x0007, RPDOs only) are pad bytes.
:meth:`PdoCodec.layout` prints the table for any mapping.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

from drives.objects import DATA_TYPES, SIGNALS, DataType
from hil.core.errors import ConfigError, ProtocolError

__all__ = ["MAX_PDO_BITS", "PdoCodec", "PdoEntry"]

#: A classic CAN frame carries at most 8 bytes.
MAX_PDO_BITS = 64


@dataclass(frozen=True, slots=True)
class PdoEntry:
    """One mapped object.

    Attributes
    ----------
    name : str
        Signal name used in error messages and layouts (``"target_torque"``).
    index, subindex : int
        Object dictionary address. Indices 0x0002..0x0007 are CiA 301 dummy entries whose
        data type is the index itself (e.g. 0x0006 = 16 pad bits).
    data_type : int
        CANopen data type code (a key of :data:`drives.objects.DATA_TYPES`).
    low, high : int or None
        Engineering limits narrower than the data type; ``encode`` checks them strictly.
    """

    name: str
    index: int
    subindex: int
    data_type: int
    low: int | None = None
    high: int | None = None

    @classmethod
    def signal(cls, name: str) -> PdoEntry:
        """The entry for a standard signal of :data:`drives.objects.SIGNALS`.

        Raises
        ------
        ConfigError
            ``name`` is not a known signal.
        """
        try:
            sig = SIGNALS[name]
        except KeyError:
            known = ", ".join(sorted(SIGNALS))
            raise ConfigError(f"unknown PDO signal {name!r}; known signals: {known}") from None
        return cls(sig.name, sig.index, sig.subindex, sig.data_type)

    @property
    def dummy(self) -> bool:
        """True for a CiA 301 dummy entry (pad bits in an RPDO)."""
        return self.index < 0x0008

    @property
    def type(self) -> DataType:
        """The entry's :class:`~drives.objects.DataType`."""
        return DATA_TYPES[self.data_type]

    @property
    def bits(self) -> int:
        """Width in bits."""
        return self.type.bits

    @property
    def mapping_word(self) -> int:
        """The UNSIGNED32 written to a mapping sub-index: index << 16 | subindex << 8 | bits."""
        return (self.index << 16) | (self.subindex << 8) | self.bits

    def describe(self) -> str:
        """``"target_torque (0x6071:00 INTEGER16)"``."""
        return f"{self.name} (0x{self.index:04X}:{self.subindex:02X} {self.type.name})"


class PdoCodec:
    """Encoder/decoder of one PDO mapping, compiled once.

    Parameters
    ----------
    name : str
        What error messages call this PDO, e.g. ``"RPDO1 of node 5"``.
    entries : sequence of PdoEntry
        Mapped objects in mapping order (at most 64 bits in all).

    Raises
    ------
    ConfigError
        A data type the codec cannot pack, or more than 64 bits.
    """

    __slots__ = ("_checks", "_pack", "_unpack_from", "entries", "name", "names", "size")

    def __init__(self, name: str, entries: Sequence[PdoEntry]) -> None:
        fmt = "<"
        total = 0
        checks: list[tuple[int, PdoEntry]] = []
        position = 0
        for entry in entries:
            if entry.data_type not in DATA_TYPES:
                raise ConfigError(
                    f"{name}: {entry.name} (0x{entry.index:04X}:{entry.subindex:02X}) has data "
                    f"type 0x{entry.data_type:04X}; PDOs carry byte-aligned integers only "
                    f"({', '.join(t.name for t in DATA_TYPES.values())})"
                )
            dtype = entry.type
            total += dtype.bits
            if entry.dummy:
                fmt += f"{dtype.bits // 8}x"
                continue
            fmt += dtype.fmt
            if (entry.low is not None and entry.low > dtype.low) or (
                entry.high is not None and entry.high < dtype.high
            ):
                checks.append((position, entry))
            position += 1
        if total > MAX_PDO_BITS:
            raise ConfigError(
                f"{name}: mapping has {total} bits; a PDO carries at most {MAX_PDO_BITS}"
            )
        compiled = struct.Struct(fmt)
        self.name = name
        self.entries: tuple[PdoEntry, ...] = tuple(entries)
        self.names: tuple[str, ...] = tuple(e.name for e in entries if not e.dummy)
        self.size: int = compiled.size
        self._pack = compiled.pack
        self._unpack_from = compiled.unpack_from
        self._checks = tuple(checks)

    @property
    def bits(self) -> int:
        """Mapped length in bits (dummies included)."""
        return self.size * 8

    def encode(self, values: Sequence[int]) -> bytes:
        """Pack ``values`` (one per non-dummy entry, mapping order) into the PDO's data bytes.

        Raises
        ------
        ProtocolError
            Wrong number of values, a value that is not an integer, or a value outside its
            data type or its engineering limits; the message names the signal.
        """
        for pos, entry in self._checks:
            value = values[pos]
            if (entry.low is not None and value < entry.low) or (
                entry.high is not None and value > entry.high
            ):
                raise ProtocolError(
                    f"{self.name}: {entry.describe()} = {value!r} outside its limits "
                    f"[{entry.low}, {entry.high}]"
                )
        try:
            return self._pack(*values)
        except struct.error:
            raise self._explain(values) from None

    def decode(self, data: bytes | bytearray) -> tuple[int, ...]:
        """Unpack the data bytes of a received PDO (values of the non-dummy entries, in order).

        Bytes beyond the mapped length are ignored (CiA 301 processes the mapped part).

        Raises
        ------
        ProtocolError
            Fewer bytes than mapped.
        """
        if len(data) < self.size:
            raise ProtocolError(
                f"{self.name}: {len(data)} data bytes, the mapping needs {self.size} "
                f"({', '.join(self.names) or 'nothing'})"
            )
        return self._unpack_from(data)

    def mapping_words(self) -> tuple[int, ...]:
        """The UNSIGNED32 mapping entries (sub-indices 1..n of the mapping object)."""
        return tuple(e.mapping_word for e in self.entries)

    def layout(self) -> str:
        """A table of the frame: bit and byte ranges of every entry."""
        lines = [f"{self.name}: {self.size} bytes"]
        bit = 0
        for entry in self.entries:
            width = entry.bits
            what = "(dummy, ignored)" if entry.dummy else entry.describe()
            lines.append(
                f"  bits {bit:2d}..{bit + width - 1:2d}  bytes {bit // 8}..{(bit + width) // 8 - 1}"
                f"  {what}"
            )
            bit += width
        return "\n".join(lines)

    def _explain(self, values: Sequence[int]) -> ProtocolError:
        if len(values) != len(self.names):
            return ProtocolError(
                f"{self.name}: {len(values)} values given, the mapping has {len(self.names)} "
                f"({', '.join(self.names)})"
            )
        real = [e for e in self.entries if not e.dummy]
        for entry, value in zip(real, values, strict=True):
            dtype = entry.type
            if not isinstance(value, int):
                return ProtocolError(
                    f"{self.name}: {entry.describe()} = {value!r} is not an integer"
                )
            if not dtype.low <= value <= dtype.high:
                return ProtocolError(
                    f"{self.name}: {entry.describe()} = {value} outside [{dtype.low}, {dtype.high}]"
                )
        return ProtocolError(f"{self.name}: cannot pack {tuple(values)!r}")
