"""The frames log (``frames.blf`` or ``.asc``) and its sidecar ``<log>.json``: writer and reader.

Written by the recorder process (:mod:`hil.processes.frames_recorder`) through python-can's
writers, made flushable as they go (:class:`FlushingBLFWriter`, :class:`AscFlushWriter`), so the
log opens in :class:`can.LogReader`, ``python -m can.player`` and Vector tools, and a killed
recorder leaves a log that reads back. The sidecar (:class:`RecorderSummary`) says what the log
holds and what it lost. :func:`frames_summary` reads a log back for the report: frame counts and
the modelled bus load of each SYNC cycle.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import can
import numpy as np

from drives import cob_ids
from hil.core.errors import ConfigError
from hil.transport.bus_load import CycleLoad, cycle_bits, cycle_load

__all__ = [
    "LOG_SUFFIXES",
    "AscFlushWriter",
    "FlushingBLFWriter",
    "RecorderSummary",
    "frames_lost",
    "frames_summary",
    "open_writer",
]

#: Log formats the recorder writes (python-can writers that can be flushed as they go).
LOG_SUFFIXES = (".blf", ".asc")


@dataclass(frozen=True)
class RecorderSummary:
    """What a recording holds and what it lost; also the sidecar ``<log>.json``.

    Attributes
    ----------
    bus : str
        The bus recorded (``INTERFACE:CHANNEL``).
    log : str
        The log file.
    frames : int
        Frames written to the log.
    kernel_drops : int or None
        Frames the kernel dropped on the recorder's socket (None where the kernel does not say;
        on loopback datagrams, a burst of frames being one: ``sequence_gaps`` counts its frames).
    sequence_gaps : int or None
        Loopback only: frames that senders sent and the recorder never got.
    wall_start, monotonic_start : float
        ``time.time()`` and ``time.monotonic()`` when the recorder started, s.
    wall_minus_monotonic_start, wall_minus_monotonic_end : float
        The offset between the two clocks at start and at the last update, s: a frame's monotonic
        receive time is its log timestamp minus this offset.
    first_frame, last_frame : float or None
        Wall-clock receive times of the first and last frame, s (full precision; the ASC header
        keeps milliseconds only).
    duration : float
        Recording time so far, s.
    complete : bool
        False while recording and if the recorder died; True once it stopped cleanly.
    error : str or None
        Why the recorder stopped, if not asked to.
    """

    bus: str
    log: str
    frames: int
    kernel_drops: int | None
    sequence_gaps: int | None
    wall_start: float
    monotonic_start: float
    wall_minus_monotonic_start: float
    wall_minus_monotonic_end: float
    first_frame: float | None
    last_frame: float | None
    duration: float
    complete: bool
    error: str | None = None

    @property
    def lost(self) -> int:
        """Frames on the bus that are not in the log, as far as the counters know
        (:func:`frames_lost`)."""
        return frames_lost(self.kernel_drops, self.sequence_gaps)

    @property
    def clock_stepped(self) -> bool:
        """Whether the wall clock moved against the monotonic clock by more than 1 ms."""
        return abs(self.wall_minus_monotonic_end - self.wall_minus_monotonic_start) > 1e-3

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the sidecar's content)."""
        out = asdict(self)
        out["lost"] = self.lost
        out["clock_stepped"] = self.clock_stepped
        return out

    def describe(self) -> str:
        """One line for humans and for the log's own summary entry."""
        drops = "unknown" if self.kernel_drops is None else str(self.kernel_drops)
        text = f"hil recorder: {self.frames} frames from {self.bus}; kernel drops {drops}"
        if self.sequence_gaps is not None:
            text += f"; sequence gaps {self.sequence_gaps}"
        return text + ("" if self.lost == 0 else f"; {self.lost} frames NOT in this log")


class FlushingBLFWriter(can.BLFWriter):
    """BLFWriter that can push its pending container and a current header to the OS.

    python-can's BLFWriter keeps up to 128 KiB of frames in memory and writes the file header
    (object count, start time) only in ``stop()``; a killed recorder would lose both. ``flush``
    uses the writer's own ``_flush`` and ``_write_header`` (python-can 4.x; pinned < 5).
    """

    def flush(self) -> None:
        while self._buffer_size:
            self._flush()
        end = self.file.tell()
        self.file.seek(0)
        self._write_header(end)
        self.file.seek(end)
        self.file.flush()


class AscFlushWriter(can.ASCWriter):
    """ASCWriter with a flush, and a start time whose milliseconds are written as three digits.

    python-can 4.6 writes the "Begin Triggerblock" time as ``...:%S.{msec}`` without padding, so
    a start at 12:00:00.045 reads back (its own ASCReader, ``%f``) as 12:00:00.45: every absolute
    timestamp in the log is then off by up to 0.9 s. CANoe's format has three digits.
    """

    def _format_header_datetime(self, dt: datetime) -> str:
        return dt.strftime(f"%a %b %d %H:%M:%S.{dt.microsecond // 1000:03d} %Y")

    def flush(self) -> None:
        self.file.flush()


def open_writer(path: Path) -> FlushingBLFWriter | AscFlushWriter:
    suffix = path.suffix.lower()
    if suffix == ".blf":
        return FlushingBLFWriter(path)
    if suffix == ".asc":
        # line-buffered: every frame reaches the OS as a whole line, a killed recorder leaves no
        # half-written line behind
        return AscFlushWriter(open(path, "w", buffering=1, encoding="ascii"))
    raise ConfigError(
        f"recorder log {str(path)!r}: format {suffix or '(none)'!r} not supported; use one of "
        f"{', '.join(LOG_SUFFIXES)}"
    )


def frames_lost(kernel_drops: int | None, sequence_gaps: int | None) -> int:
    """Frames on the bus that are not in a recorder's log: the larger of its two counts (on
    loopback a frame the kernel dropped also leaves a gap in its sender's sequence numbers)."""
    return max(kernel_drops or 0, sequence_gaps or 0)


def frames_summary(
    path: Path,
    period: float,
    bitrate: float = 1e6,
    run_cycles: int | None = None,
    wire: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Count the frames of a log and model its bus load per SYNC cycle (reads to the end).

    ``wire``: the emulator's own account of the wire (its truth sidecar: ``bits`` and ``frames``
    per SYNC cycle from the first SYNC on, as the wire model put them in their cycles), taken for
    the bus load where there is one (``bus_load_source`` says which): it does not depend on the
    order in which the OS handed two senders' frames to the recorder, and it is already counted.
    Without it (a run of the controller alone) the log's own frames are split at its SYNCs.

    ``bus_load_pct`` (mean, busiest cycle) and ``cycles_not_fitting`` judge the run's own cycles:
    the first ``run_cycles`` SYNC cycles of the log (all of them where None). The cycles after
    them (the safe stop, its EMCY and SDO traffic, whose interleaving with the master's SYNCs
    follows the host's scheduling even in lockstep) are reported apart as
    ``bus_load_after_run_pct``; ``bus_load_per_cycle`` keeps every cycle (for the plots).
    """
    out: dict[str, Any] = {
        "path": path.name,
        "frames": 0,
        "sync": 0,
        "readable": False,
        "error": None,
        "bitrate": bitrate,
    }
    bits, counts = (wire or {}).get("bits"), (wire or {}).get("frames")
    from_wire = isinstance(bits, list) and isinstance(counts, list) and len(bits) == len(counts)
    # one pass, nothing kept per frame (a 600 s run's log has 4.8 million frames): the counts,
    # and without the emulator's account each SYNC cycle's frames and wire bits as they come
    frames = syncs = 0
    tpdo: dict[str, int] = {}
    loads: list[CycleLoad] = []
    cycle: list[tuple[int, bytes, bool]] | None = None  # the SYNC cycle now (None: start-up)
    try:
        with can.LogReader(str(path)) as reader:
            for m in reader:
                frames += 1
                ext, cob = m.is_extended_id, m.arbitration_id
                is_sync = cob == cob_ids.SYNC and not ext
                syncs += is_sync
                nid = None if ext else cob_ids.node_of_tpdo(cob)
                if nid is not None:
                    key = f"node {nid}"
                    tpdo[key] = tpdo.get(key, 0) + 1
                if from_wire or m.is_error_frame or m.is_remote_frame:
                    continue
                if is_sync:  # a cycle from each SYNC to the next
                    if cycle is not None:
                        loads.append(_load(cycle, bitrate, period))
                    cycle = []
                if cycle is not None:
                    cycle.append((cob, bytes(m.data), ext))
        out["readable"] = True
    except Exception as err:  # a log cut short: count what was read, say why it stopped
        out["error"] = f"{type(err).__name__}: {err}"
    out["frames"] = frames
    out["sync"] = syncs
    if from_wire:
        loads = [
            cycle_load(int(f), int(b), bitrate=bitrate, period=period)
            for b, f in zip(bits, counts, strict=True)  # type: ignore[arg-type]
        ]
        out["bus_load_source"] = "emulator"
    else:  # the last cycle has no SYNC to close it (shutdown): left out, as frames_by_cycle does
        out["bus_load_source"] = "frames log"
    if loads:
        pct = np.array([c.load_pct for c in loads])
        n = len(loads) if run_cycles is None else min(run_cycles, len(loads))
        if n:
            run = pct[:n]
            out["bus_load_pct"] = {"mean": float(run.mean()), "max": float(run.max())}
        if n < len(loads):
            out["bus_load_after_run_pct"] = {"cycles": len(loads) - n, "max": float(pct[n:].max())}
        out["cycles_not_fitting"] = int(sum(not c.fits for c in loads[:n]))
        out["bus_load_per_cycle"] = pct.round(3).tolist()
    out["tpdo_per_node"] = tpdo
    return out


def _load(cycle: list[tuple[int, bytes, bool]], bitrate: float, period: float) -> CycleLoad:
    return cycle_load(len(cycle), cycle_bits(cycle), bitrate=bitrate, period=period)
