"""Frames as text, for golden traces and logs: candump's short form ``<id>#<data>``.

``"605#4000100000000000"`` is an 11-bit frame (3 hex digits of id), ``"00000605#..."`` a 29-bit one
(8 digits), ``"080#"`` a frame without data. The builders give the standard CiA 301 frames a
trace needs (SDO requests and replies, EMCY), so a trace reads like the bus.
"""

from __future__ import annotations

import can

from drives import cob_ids
from hil.core.errors import ProtocolError

__all__ = [
    "emcy_frame",
    "format_frame",
    "parse_frame",
    "sdo_abort",
    "sdo_download",
    "sdo_upload",
]


def parse_frame(text: str) -> can.Message:
    """``"605#40001000..."`` -> ``can.Message`` (8 id digits: 29-bit identifier).

    Raises
    ------
    ProtocolError
        Not ``<hex id>#<hex data>`` with at most 8 data bytes.
    """
    ident, sep, data = text.replace(" ", "").partition("#")
    try:
        if not sep or len(ident) not in (3, 8):
            raise ValueError("need <3 or 8 hex digits>#<data>")
        payload = bytes.fromhex(data)
        if len(payload) > 8:
            raise ValueError(f"{len(payload)} data bytes")
        return can.Message(
            arbitration_id=int(ident, 16), data=payload, is_extended_id=len(ident) == 8
        )
    except ValueError as err:
        raise ProtocolError(f"frame {text!r}: {err}") from None


def format_frame(msg: can.Message) -> str:
    """``can.Message`` -> ``"585#4300100092010200"`` (uppercase hex)."""
    width = 8 if msg.is_extended_id else 3
    return f"{msg.arbitration_id:0{width}X}#{bytes(msg.data).hex().upper()}"


def sdo_upload(node_id: int, index: int, subindex: int = 0) -> str:
    """Initiate SDO upload request ``6xx#40 <index LE> <sub> 00000000``."""
    request = cob_ids.sdo_request(node_id)
    return f"{request:03X}#40{index & 0xFF:02X}{index >> 8:02X}{subindex:02X}00000000"


def sdo_download(node_id: int, index: int, subindex: int, value: int, size: int) -> str:
    """Expedited SDO download request of a ``size``-byte integer (two's complement if negative)."""
    command = 0x23 | ((4 - size) << 2)
    data = (value % (1 << (8 * size))).to_bytes(size, "little").hex().upper().ljust(8, "0")
    multiplexer = f"{index & 0xFF:02X}{index >> 8:02X}{subindex:02X}"
    return f"{cob_ids.sdo_request(node_id):03X}#{command:02X}{multiplexer}{data}"


def sdo_abort(node_id: int, index: int, subindex: int, code: int) -> str:
    """The server's abort transfer ``5xx#80 <index LE> <sub> <code LE>``."""
    return (
        f"{cob_ids.sdo_response(node_id):03X}#80{index & 0xFF:02X}{index >> 8:02X}{subindex:02X}"
        f"{code.to_bytes(4, 'little').hex().upper()}"
    )


def emcy_frame(node_id: int, code: int, register: int) -> str:
    """An EMCY ``0xx#<code LE> <register> 0000000000`` on its default COB-ID (0x080 + id)."""
    code_le = code.to_bytes(2, "little").hex().upper()
    return f"{cob_ids.emcy(node_id):03X}#{code_le}{register:02X}0000000000"
