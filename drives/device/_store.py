"""The device's object dictionary and SDO server, built on canopen's LocalNode and SdoServer.

canopen serves here as written: the EDS is parsed by ``canopen.objectdictionary.import_od``;
``LocalNode.get_data``/``set_data`` check existence (0x06020000 / 0x06090011), readability
(0x06010001), writability (0x06010002) and the length of numeric objects (0x06070010); the
``SdoServer`` does the expedited and segmented transfers. What is added:

* values live in one dict keyed ``(index, subindex)`` (typed Python values); the read and write
  callbacks of LocalNode serve and fill it, the PDO engine reads and writes it directly;
* the write callback checks LowLimit/HighLimit (0x06090032 / 0x06090031) and hands the value to
  the node for its own checks (device state 0x08000022, invalid value 0x06090030, PDO mapping
  0x0604004x ...), which raise ``SdoAbortedError``;
* ``LocalNode`` registers ``NmtSlave.on_write`` for 0x1017, which would start canopen's heartbeat
  *thread*; it is removed: the node produces its heartbeat on the injected clock;
* ``ODArray`` answers any sub-index 1..255 (it makes them up from sub-index 1), so the
  sub-index check is redone on the sub-indices the EDS lists;
* the SDO dispatch is redone (``on_request``) so that a segment request without a transfer in
  progress, a block transfer and an unknown command specifier get 0x05040001 instead of a crash,
  a segmented download checks the object before accepting segments and its indicated size at
  the end, and nothing but ``SdoAbortedError`` is swallowed.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping
from typing import Any, cast

import can
import canopen
from canopen import LocalNode
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable
from canopen.sdo import SdoAbortedError, SdoServer
from canopen.sdo.constants import (
    ABORT_INVALID_COMMAND_SPECIFIER,
    ABORT_LENGTH_NOT_MATCHED,
    ABORT_NO_SUBINDEX,
    ABORT_NOT_IN_OD,
    ABORT_VALUE_TOO_HIGH,
    ABORT_VALUE_TOO_LOW,
    ABORT_WRITE_READONLY,
    EXPEDITED,
    NO_MORE_DATA,
    REQUEST_ABORTED,
    REQUEST_DOWNLOAD,
    REQUEST_SEGMENT_DOWNLOAD,
    REQUEST_SEGMENT_UPLOAD,
    REQUEST_UPLOAD,
    RESPONSE_SEGMENT_DOWNLOAD,
    SIZE_SPECIFIED,
    TOGGLE_BIT,
)

from drives import cob_ids
from hil.core.errors import ConfigError

__all__ = ["Key", "ObjectStore", "Value"]

Key = tuple[int, int]
Value = Any  # int, str or bytes, as the object's data type says

_MULTIPLEXER = struct.Struct("<HB")


class _Wire:
    """The ``network`` canopen's SDO server sends through: an injected ``send(can.Message)``."""

    def __init__(self, send: Callable[[can.Message], None], clock: Callable[[], float]) -> None:
        self._send = send
        self._clock = clock

    def send_message(self, can_id: int, data: bytes | bytearray, remote: bool = False) -> None:
        self._send(
            can.Message(
                arbitration_id=can_id,
                data=bytes(data),
                is_extended_id=False,
                is_remote_frame=remote,
                timestamp=self._clock(),
            )
        )


class _SdoServer(SdoServer):
    """canopen's SDO server with a dispatch that never crashes on a bad request."""

    def __init__(self, node: ObjectStore, node_id: int, wire: _Wire) -> None:
        super().__init__(cob_ids.sdo_request(node_id), cob_ids.sdo_response(node_id), node)
        # duck-typed network: the server only calls send_message
        self.network = cast("canopen.Network", wire)
        self._transfer: str | None = None  # None, "upload" or "download"
        self._size: int | None = None
        self._index, self._subindex = 0, 0  # multiplexer of aborts before any transfer

    def on_request(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        command = data[0]
        ccs = command & 0xE0
        segment = ccs in (REQUEST_SEGMENT_UPLOAD, REQUEST_SEGMENT_DOWNLOAD)
        if not segment:
            self._index, self._subindex = _MULTIPLEXER.unpack_from(data, 1)
        try:
            if ccs == REQUEST_UPLOAD:
                self._transfer = None
                self._buffer = None
                self.init_upload(data)
                self._transfer = "upload" if self._buffer else None
            elif ccs == REQUEST_SEGMENT_UPLOAD and self._transfer == "upload":
                self.segmented_upload(command)
                if not self._buffer:
                    self._transfer = None
            elif ccs == REQUEST_DOWNLOAD:
                self._transfer = None
                if not command & EXPEDITED:
                    obj = self._node.find(self._index, self._subindex)
                    if not obj.writable:
                        raise SdoAbortedError(ABORT_WRITE_READONLY)
                    self._size = (
                        struct.unpack_from("<L", data, 4)[0] if command & SIZE_SPECIFIED else None
                    )
                self.init_download(data)
                if not command & EXPEDITED:
                    self._transfer = "download"
            elif ccs == REQUEST_SEGMENT_DOWNLOAD and self._transfer == "download":
                self._segment_download(command, data)
            elif ccs == REQUEST_ABORTED:
                self._transfer = None
            else:  # block transfers, unknown specifiers, segments without a transfer
                self._transfer = None
                self.abort(ABORT_INVALID_COMMAND_SPECIFIER)
        except SdoAbortedError as exc:
            self._transfer = None
            self.abort(exc.code)

    def _segment_download(self, command: int, data: bytes | bytearray) -> None:
        if command & TOGGLE_BIT != self._toggle:
            raise SdoAbortedError(0x05030000)  # toggle bit not alternated
        last_byte = 8 - ((command >> 1) & 0x7)
        assert isinstance(self._buffer, bytearray)  # set by init_download
        self._buffer.extend(data[1:last_byte])
        if command & NO_MORE_DATA:
            self._transfer = None
            if self._size is not None and self._size != len(self._buffer):
                raise SdoAbortedError(ABORT_LENGTH_NOT_MATCHED)
            self._node.set_data(self._index, self._subindex, self._buffer, check_writable=True)
        response = bytearray(8)
        response[0] = RESPONSE_SEGMENT_DOWNLOAD | self._toggle
        self._toggle ^= TOGGLE_BIT
        self.send_response(response)


class ObjectStore(LocalNode):
    """Object dictionary values of one emulated node, served by canopen's SDO server.

    Parameters
    ----------
    node_id : int
        CANopen node id (1..127).
    od : ObjectDictionary
        Parsed EDS.
    send, clock : callable
        Where SDO responses go, and the injected clock that stamps them.
    validate : callable ``(index, subindex, value) -> None``
        The node's checks of an SDO write; raises ``SdoAbortedError``.
    written : callable ``(index, subindex, value) -> None``
        Called after a written value is stored.
    reading : callable ``(index, subindex) -> None``
        Called before a value is served to an SDO upload (to refresh actual values).
    """

    def __init__(
        self,
        node_id: int,
        od: ObjectDictionary,
        *,
        send: Callable[[can.Message], None],
        clock: Callable[[], float],
        validate: Callable[[int, int, Value], None],
        written: Callable[[int, int, Value], None],
        reading: Callable[[int, int], None],
    ) -> None:
        super().__init__(node_id, od)
        # LocalNode registered NmtSlave.on_write (heartbeat thread on 0x1017): not on our clock.
        self._write_callbacks.clear()
        self.add_read_callback(self._on_read)
        self.add_write_callback(self._on_write)
        self.sdo = _SdoServer(self, node_id, _Wire(send, clock))
        self._validate = validate
        self._written = written
        self._reading = reading
        self.variables: dict[Key, ODVariable] = {}
        for obj in od.values():
            if obj.index < 0x1000:
                continue  # data type definitions and dummy entries (0x0001..0x0FFF) hold no value
            members = [obj] if isinstance(obj, ODVariable) else list(obj.subindices.values())
            for var in members:
                self.variables[(var.index, var.subindex if var is not obj else 0)] = var
        #: power-on values (EDS defaults plus the node's parameters): what a reset restores.
        self.stored: dict[Key, Value] = {}
        for key, var in self.variables.items():
            default = var.value if var.value is not None else var.default
            if default is None:
                raise ConfigError(
                    f"object 0x{key[0]:04X}:{key[1]:02X} ({var.name}) has no DefaultValue "
                    "in the EDS"
                )
            self.stored[key] = default
        #: live values, keyed (index, subindex); subindex 0 for plain variables.
        self.values: dict[Key, Value] = dict(self.stored)

    def configure(self, parameters: Mapping[Key, Value]) -> None:
        """Set power-on values (like a DCF): type and limits checked, access rights not.

        Raises
        ------
        ConfigError
            Unknown object, a value of the wrong type or outside the object's limits.
        """
        for key, value in parameters.items():
            var = self.variables.get(key)
            where = f"parameter 0x{key[0]:04X}:{key[1]:02X}"
            if var is None:
                raise ConfigError(f"{where}: no such object in the EDS")
            try:
                var.encode_raw(value)
            except (TypeError, ValueError, AttributeError) as err:
                raise ConfigError(f"{where} ({var.name}) = {value!r}: {err}") from err
            too_low = var.min is not None and value < var.min
            too_high = var.max is not None and value > var.max
            if isinstance(value, (int, float)) and (too_low or too_high):
                raise ConfigError(
                    f"{where} ({var.name}) = {value!r} outside [{var.min}, {var.max}]"
                )
            self.stored[key] = value
            self.values[key] = value

    def reset(self, low: int, high: int) -> None:
        """Restore the power-on values of the indices ``low..high``."""
        for key, value in self.stored.items():
            if low <= key[0] <= high:
                self.values[key] = value

    def find(self, index: int, subindex: int) -> ODVariable:
        """The variable at ``index:subindex``, or ``SdoAbortedError`` 0x06020000 / 0x06090011."""
        obj = self.object_dictionary.get(index)
        if obj is None:
            raise SdoAbortedError(ABORT_NOT_IN_OD)
        if isinstance(obj, (ODRecord, ODArray)):
            var = obj.subindices.get(subindex)
            if var is None:
                raise SdoAbortedError(ABORT_NO_SUBINDEX)
            return var
        if subindex != 0:  # a plain variable has sub-index 0 only (CiA 301: 0x06090011)
            raise SdoAbortedError(ABORT_NO_SUBINDEX)
        return obj

    # LocalNode uses this for every access; arrays must not invent sub-indices.
    def _find_object(self, index: int, subindex: int) -> ODVariable:
        return self.find(index, subindex)

    def _key(self, var: ODVariable) -> Key:
        return (var.index, var.subindex if isinstance(var.parent, (ODRecord, ODArray)) else 0)

    def _on_read(self, *, index: int, subindex: int, od: ODVariable) -> Value:
        key = self._key(od)
        self._reading(*key)
        return self.values[key]

    def _on_write(self, *, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        key = self._key(od)
        value = od.decode_raw(bytes(data))
        if isinstance(value, (int, float)):
            if od.min is not None and value < od.min:
                raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
            if od.max is not None and value > od.max:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
        self._validate(*key, value)
        self.values[key] = value
        self._written(*key, value)
