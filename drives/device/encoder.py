"""The emulated CiA 406 absolute multi-turn rotary encoder (device type 0x00020196).

Position value 0x6004 (UNSIGNED32, measuring units), sampled from the plant at every SYNC and on
SDO read:

    raw      = sample().position_inc                  (physical steps, 0x6501 per revolution)
    raw      = -raw                  if 0x6000 bit 0  (code sequence: counter-clockwise)
    scaled   = floor(raw * 0x6001 / 0x6501)  if 0x6000 bit 2 (scaling on)  else raw
    range    = 0x6002                if scaling on    else 0x6501 * 0x6502
    0x6004   = (scaled + offset) mod range

Writing the preset 0x6003 (< range) sets ``offset`` so that the position value equals the preset
at that instant (CiA 406 7.3). The default TPDO1 carries 0x6004, synchronous (type 1).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import ClassVar

import can
from canopen.sdo import SdoAbortedError
from canopen.sdo.constants import ABORT_LENGTH_TOO_HIGH, ABORT_VALUE_TOO_HIGH

from drives.device._store import Key, Value
from drives.device.node import CanopenNode
from drives.process_image import EncoderActuals
from hil.core.errors import ConfigError

__all__ = ["Cia406Encoder"]

_AT_REST = EncoderActuals()
_CODE_SEQUENCE = 0x0001
_SCALING = 0x0004


class Cia406Encoder(CanopenNode):
    """An emulated CiA 406 encoder on an injected clock.

    Parameters
    ----------
    node_id, clock, send, eds, parameters
        As :class:`~drives.device.node.CanopenNode` (default EDS: ``eds_path("encoder")``).
    sample : callable ``() -> EncoderActuals``, optional
        The plant (see :mod:`drives.process_image`); a shaft at rest at 0 by default.

    Raises
    ------
    ConfigError
        Bad argument or parameter.
    """

    EDS_KIND: ClassVar[str] = "encoder"

    def __init__(
        self,
        node_id: int,
        *,
        clock: Callable[[], float],
        send: Callable[[can.Message], None],
        sample: Callable[[], EncoderActuals] | None = None,
        eds: str | Path | None = None,
        parameters: Mapping[int | Key, Value] | None = None,
    ) -> None:
        if sample is not None and not callable(sample):
            raise ConfigError("sample must be a callable returning EncoderActuals")
        self._sample: Callable[[], EncoderActuals] = (
            sample if sample is not None else (lambda: _AT_REST)
        )
        self._offset = 0
        super().__init__(node_id, clock=clock, send=send, eds=eds, parameters=parameters)
        self._check_resolution()

    def _check_resolution(self) -> None:
        """The power-on resolution objects must agree (the EDS limits cannot say it)."""
        v = self._values
        steps, revs = v[(0x6501, 0)], v[(0x6502, 0)]
        if steps < 1 or revs < 1:
            raise ConfigError(
                f"encoder node {self.node_id}: 0x6501 (={steps}) and 0x6502 (={revs}) must be >= 1"
            )
        if v[(0x6001, 0)] > steps:
            raise ConfigError(
                f"encoder node {self.node_id}: parameter 0x6001 (={v[(0x6001, 0)]}) must be in "
                f"[1, {steps}] (0x6501, the physical resolution)"
            )
        if v[(0x6002, 0)] > steps * revs:
            raise ConfigError(
                f"encoder node {self.node_id}: parameter 0x6002 (={v[(0x6002, 0)]}) must be in "
                f"[1, {steps * revs}] (0x6501 * 0x6502)"
            )

    @property
    def position_value(self) -> int:
        """0x6004 as last sampled."""
        return int(self._values[(0x6004, 0)])

    def _range(self) -> int:
        v = self._values
        if v[(0x6000, 0)] & _SCALING:
            return int(v[(0x6002, 0)])
        return int(v[(0x6501, 0)] * v[(0x6502, 0)])

    def _scaled(self) -> int:
        v = self._values
        raw = self._sample().position_inc
        if v[(0x6000, 0)] & _CODE_SEQUENCE:
            raw = -raw
        if v[(0x6000, 0)] & _SCALING:
            return int(raw * v[(0x6001, 0)] // v[(0x6501, 0)])
        return int(raw)

    def _refresh(self) -> None:
        self._values[(0x6004, 0)] = (self._scaled() + self._offset) % self._range()

    def _app_reset(self) -> None:
        self._offset = 0

    def _app_boot(self, now: float) -> None:
        self._refresh()

    def _app_sync(self, now: float) -> None:
        self._refresh()

    def _app_reading(self, index: int, subindex: int) -> None:
        if index == 0x6004:
            self._refresh()
        elif index == 0x6500:
            self._values[(0x6500, 0)] = self._values[(0x6000, 0)]

    def _app_validate(self, index: int, subindex: int, value: Value) -> None:
        v = self._values
        if index == 0x6003 and value >= self._range():
            raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
        if index == 0x6001 and value > v[(0x6501, 0)]:  # finer than the physical resolution
            raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
        if index == 0x6002 and value > v[(0x6501, 0)] * v[(0x6502, 0)]:
            raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
        if index == 0x2000 and len(value) > 32:
            raise SdoAbortedError(ABORT_LENGTH_TOO_HIGH)

    def _app_written(self, index: int, subindex: int, value: Value, now: float) -> None:
        if index == 0x6003:
            self._offset = int(value) - self._scaled()
        if index in (0x6000, 0x6001, 0x6002, 0x6003):
            self._refresh()
