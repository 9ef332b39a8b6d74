"""The run directory's format: its files' names, and one reader and writer per kind of file.

A bus run (``hil run``) writes:

=========================== ===================================================================
``run.json``                what was run (scenario, variant, mode, bus, overrides)
``control.npz``, ``.json``  the controller's per-cycle records and its summary
``truth.npz``, ``.npz.json`` the emulator's true states and its per-cycle bus load
``control.rows``,           the same records as written during the run (:class:`RowsWriter`,
``truth.rows``              every 0.25 s of run time); removed once the ``.npz`` is written, left
                            by a process that was killed (the report reads them then)
``frames.blf``, ``.blf.json`` every frame on the bus, and the recorder's summary
``control_reference.npz``   what the law followed (the controller's, beside its records)
``incidents.json``          the controller's watch over the nodes: incidents, EMCYs, node
                            state changes, malformed frames (written as they happen)
``offline.json``            the same variant run offline (report); ``offline_trace.npz``,
                            ``offline_reference.npz``
``report.json``, ``.md``    the report; ``bus_load_per_cycle.npy``; ``plots/*.png``
``*.rrd``                   the rerun recording, one file per process
``*.log``                   each child process's log
=========================== ===================================================================

An offline run (``hil simulate --out``) writes ``report.json``, ``report.md``, per variant
``trace_<variant>.npz`` (:class:`Trace`), ``reference_<variant>.npz`` and ``<variant>.rrd``, and
``plots/``.
Readers return ``None`` for a file that is missing or cannot be read (a failed run still gets its
report, which says what it lacks).
"""

from __future__ import annotations

import contextlib
import fnmatch
import io
import json
import shutil
import threading
import time
import uuid
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from hil.results.background_writes import BackgroundWriter, write_bytes_atomic
from plant_emulator.mechanisms.base import FloatArray

__all__ = [
    "BUS_LOAD_PER_CYCLE",
    "CONTROL",
    "FRAMES_LOG",
    "INCIDENTS",
    "OFFLINE_REFERENCE",
    "OFFLINE_REPORT",
    "OFFLINE_TRACE",
    "PACE_FILE",
    "PLOTS_DIR",
    "PROGRESS",
    "REPORT_JSON",
    "REPORT_MD",
    "RUN_FILES",
    "RUN_JSON",
    "SCHEMA_VERSION",
    "TRUTH",
    "CompactedRows",
    "RowsWriter",
    "Trace",
    "clear_run_dir",
    "json_bytes",
    "json_default",
    "load_json",
    "load_npz",
    "load_records",
    "load_rows",
    "load_trace",
    "process_file",
    "process_log",
    "ready_file",
    "recording_file",
    "recording_id",
    "recording_name",
    "reference_file",
    "reference_path",
    "rows_path",
    "save_records",
    "sidecar_path",
    "summary_path",
    "trace_file",
    "write_json",
    "write_json_atomic",
]

SCHEMA_VERSION = 1

RUN_JSON = "run.json"
#: the controller's records (``.npz``; its summary is the ``.json`` beside it)
CONTROL = "control.npz"
#: the emulator's true states (``.npz``; its bus load is its :func:`sidecar_path`)
TRUTH = "truth.npz"
FRAMES_LOG = "frames.blf"
#: the same variant run offline, in a bus run's directory (written by ``hil run``): its report,
#: its trace and what its law followed
OFFLINE_REPORT = "offline.json"
OFFLINE_TRACE = "offline_trace.npz"
OFFLINE_REFERENCE = "offline_reference.npz"
#: the controller's watch over the nodes (:mod:`drives.watch`), written when an event occurs
INCIDENTS = "incidents.json"
REPORT_JSON = "report.json"
REPORT_MD = "report.md"
BUS_LOAD_PER_CYCLE = "bus_load_per_cycle.npy"
PLOTS_DIR = "plots"
#: what the emulator applied of the fault plan and observed (:mod:`hil.results.fault_log`)
FAULT_LOG = "faults.json"
#: the fault-free lockstep run ``hil run`` makes beside a run with a fault plan: a run directory
#: of its own inside the run's (its ``report.json`` is the report's ``reference``)
REFERENCE_RUN = "reference_run"
#: what ``hil run`` did of a plan's ``stall`` faults (``supervisor.ControllerStalls``)
STALLS = "stalls.json"


#: the controller's progress (``cycles_done cycles_planned``), for the supervisor
PROGRESS = ".progress"
#: lockstep: the recorder's flag that it is behind the bus, for the emulator
#: (:mod:`hil.processes.pacing`)
PACE_FILE = ".recorder.pace"


#: what a bus run leaves in its directory (names and shell patterns of :func:`fnmatch.fnmatch`):
#: what ``hil run --overwrite`` clears before a run
RUN_FILES = (
    RUN_JSON,
    "control.*",
    "control_reference.npz",
    "truth.*",
    "frames.blf",
    "frames.blf.json",
    "offline*",
    "report.json",
    "report.md",
    BUS_LOAD_PER_CYCLE,
    PLOTS_DIR,
    "*.rrd",
    "*.log",
    ".progress*",
    PACE_FILE,
    ".*.ready",
    "*.process.json",
    ".*.tmp",
    INCIDENTS,
    FAULT_LOG,
    REFERENCE_RUN,
    STALLS,
)


def clear_run_dir(out: Path) -> list[str]:
    """Remove an earlier bus run's files from ``out`` (:data:`RUN_FILES`); returns their names.

    Returns the names of what else is there instead, removing nothing, where ``out`` holds
    anything that is not a run's file (it is then not a run directory, and not the bench's to
    clear). Nothing to do where ``out`` does not exist.
    """
    if not out.is_dir():
        return []
    entries = sorted(out.iterdir())
    foreign = [e.name for e in entries if not any(fnmatch.fnmatch(e.name, p) for p in RUN_FILES)]
    if foreign:
        return foreign
    for e in entries:
        if e.is_dir() and not e.is_symlink():
            shutil.rmtree(e)
        else:
            e.unlink()
    return []


def process_file(role: str) -> str:
    """How the OS scheduled a process of the run (policy, priority, nice, affinity: each
    process writes its own, once it runs as it will)."""
    return f"{role}.process.json"


def ready_file(role: str) -> str:
    """The flag a child process (``recorder``, ``emulator``) writes once it is on the bus."""
    return f".{role}.ready"


def process_log(role: str) -> str:
    """The log (stdout and stderr) of a child process."""
    return f"{role}.log"


def recording_file(role: str) -> str:
    """The rerun recording one process writes (``emulator``, ``controller``, ``offline``)."""
    return f"{role}.rrd"


def trace_file(variant: str) -> str:
    """The trace of one variant in an offline run's directory."""
    return f"trace_{variant}.npz"


def reference_file(variant: str) -> str:
    """What the law of one variant followed, in an offline run's directory."""
    return f"reference_{variant}.npz"


def reference_path(records: Path) -> Path:
    """What the law followed (a :class:`~hil.results.references.LawReference`), written by the
    controller process beside its records (``control.npz`` -> ``control_reference.npz``)."""
    return records.with_name(f"{records.stem}_reference.npz")


def sidecar_path(path: Path | str) -> Path:
    """The JSON written beside a file about it (``frames.blf`` -> ``frames.blf.json``, the
    recorder's summary; ``truth.npz`` -> ``truth.npz.json``, the emulator's bus load)."""
    path = Path(path)
    return path.with_name(path.name + ".json")


def rows_path(records: Path) -> Path:
    """The records a process writes as it goes, beside its ``.npz`` (``control.npz`` ->
    ``control.rows``, ``truth.npz`` -> ``truth.rows``): see :class:`RowsWriter`."""
    return Path(records).with_suffix(".rows")


class RowsWriter:
    """Per-cycle records appended to a file in batches, so that a killed process leaves them.

    The file is a sequence of ``.npy`` arrays (:mod:`numpy.lib.format`), one per batch, each a
    structured array with one field per record (its shape per row: ``t`` a scalar, ``position``
    ``(n,)``); :meth:`append` builds a batch's bytes in the caller's thread and hands their
    ``write`` calls (no ``fsync``) to a :class:`~hil.results.background_writes.BackgroundWriter`,
    so that a cyclic loop never waits on the file system, and a process killed with SIGKILL
    loses only the rows not yet appended (and those handed over in its last milliseconds).
    :func:`load_rows` reads it back, up to the last complete batch.

    Raises
    ------
    OSError
        The file cannot be created or written (a full disk: ``ENOSPC``): by the constructor, or
        by the :meth:`append` or :meth:`close` after the failed write.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._file = self.path.open("wb")
        self._writes = BackgroundWriter(f"rows {self.path.name}")

    def append(self, columns: dict[str, np.ndarray]) -> None:
        """One batch: ``columns`` maps each record's name to its rows (equal lengths)."""
        m = len(next(iter(columns.values()))) if columns else 0
        if m == 0 or self._file.closed:
            self._writes.check()
            return
        dtype = np.dtype([(k, v.dtype, v.shape[1:]) for k, v in columns.items()])
        block = np.empty(m, dtype)
        for k, v in columns.items():
            block[k] = v
        buf = io.BytesIO()
        np.lib.format.write_array(buf, block, allow_pickle=False)
        data, file = buf.getvalue(), self._file

        def write() -> None:
            file.write(data)
            file.flush()

        self._writes.submit(write)

    def close(self, *, remove: bool = False) -> None:
        """Wait for the batches handed over, close the file (and remove it: once the complete
        records are written elsewhere, when a failed write does not matter any more)."""
        try:
            self._writes.close()
        except OSError:
            if not remove:
                raise
        finally:
            try:
                self._file.close()  # flushes what a failed write left in the buffer: again
            except OSError:
                if not remove:
                    raise
            if remove:
                self.path.unlink(missing_ok=True)


def save_records(path: Path, rows: RowsWriter | None, **arrays: Any) -> None:
    """The complete records (``np.savez_compressed(path, **arrays)``), then the rows written as
    the loop went (``rows``) removed. Where the ``.npz`` does not fit (a full disk), no file cut
    short is left, and the rows stay in its place with every batch handed over written; the
    error is raised."""
    try:
        np.savez_compressed(path, **arrays)
    except OSError:
        Path(path).unlink(missing_ok=True)
        if rows is not None:
            with contextlib.suppress(OSError):  # the .npz's error is the one to tell
                rows.close()
        raise
    if rows is not None:
        rows.close(remove=True)


class CompactedRows:
    """Per-cycle records kept as arrays, not as Python objects per cycle.

    The loop appends each cycle's values to the lists of ``tail`` (a dataclass of lists: a list
    ``append`` is the cheapest record there is); :meth:`compact`, every few hundred cycles, turns
    the tail into arrays (``convert(a, b)``: the tail's rows ``a`` to ``b`` as named arrays, rows
    first) and empties it. A Python float in a list costs 32 bytes and a small array some 120; a
    float in an array 8: a 600 s lockstep gymnast run kept 1.3 KB a cycle as lists (2.5 GiB
    peak at the end, as the lists became arrays), some 0.3 KB so. :meth:`columns` gives any rows
    as arrays, the compacted and the tail's alike. ``lock`` is held while rows move from the
    tail to the arrays (a recording thread may read them meanwhile: it takes the lock too).
    """

    def __init__(self, tail: Any, convert: Callable[[int, int], dict[str, np.ndarray]]) -> None:
        self._convert = convert
        self._lists = [getattr(tail, f.name) for f in fields(tail)]
        #: the lists' last, appended last each cycle: its length is the tail's rows
        self._last = self._lists[-1]
        self._chunks: list[dict[str, np.ndarray]] = []
        self._base = 0
        self.lock = threading.Lock()

    def __len__(self) -> int:
        return self._base + len(self._last)

    def compact(self) -> dict[str, np.ndarray] | None:
        """The tail's rows, as arrays, moved out of it (also returned; None: it was empty)."""
        with self.lock:
            m = len(self._last)
            if m == 0:
                return None
            chunk = self._convert(0, m)
            self._chunks.append(chunk)
            for values in self._lists:
                del values[:m]
            self._base += m
            return chunk

    def columns(self, a: int = 0, b: int | None = None) -> dict[str, np.ndarray]:
        """Rows ``a`` to ``b`` (to the last where None) as arrays, by name."""
        with self.lock:
            b = len(self) if b is None else b
            parts: list[dict[str, np.ndarray]] = []
            start = 0
            for chunk in self._chunks:
                m = len(next(iter(chunk.values())))
                lo, hi = max(a, start) - start, min(b, start + m) - start
                if hi > lo:
                    parts.append({k: v[lo:hi] for k, v in chunk.items()})
                start += m
            lo, hi = max(a, self._base) - self._base, b - self._base
            tail = self._convert(max(0, lo), max(0, lo, hi))
            if not parts:
                return tail
            parts.append(tail)
            return {k: np.concatenate([p[k] for p in parts]) for k in tail}


def load_rows(path: Path) -> dict[str, np.ndarray] | None:
    """The rows a :class:`RowsWriter` wrote, up to its last complete batch (a batch cut short
    by a killed process is left out), or None where there is no complete batch."""
    blocks: list[np.ndarray] = []
    try:
        f = Path(path).open("rb")  # noqa: SIM115 (closed below; a missing file is None)
    except OSError:
        return None
    with f:
        while True:
            try:
                block = np.lib.format.read_array(f, allow_pickle=False)
            except (ValueError, EOFError, OSError):
                break
            if blocks and block.dtype != blocks[0].dtype:
                break
            blocks.append(block)
    if not blocks:
        return None
    rows = np.concatenate(blocks)
    return {name: np.ascontiguousarray(rows[name]) for name in rows.dtype.names or ()}


def load_records(path: Path) -> tuple[dict[str, Any] | None, bool]:
    """A process's records: its ``.npz`` (complete), else the rows it wrote as it went
    (:func:`rows_path`, partial); returns ``(records or None, complete)``."""
    z = load_npz(path)
    if z is not None:
        return z, True
    return load_rows(rows_path(path)), False


def summary_path(records: Path) -> Path:
    """The ``.json`` summary beside a process's ``.npz`` records."""
    return records.with_suffix(".json")


@dataclass
class Trace:
    """Time series of one run (arrays of shape (cycles, ...)), SI units."""

    t: FloatArray
    q_true: FloatArray
    qd_true: FloatArray
    q_meas: FloatArray
    v_kf: FloatArray
    v_fd: FloatArray
    tau_cmd: FloatArray
    tau_meas: FloatArray
    current: FloatArray
    compute_s: FloatArray
    #: each joint's normalised innovation squared of the estimator (NaN: no correction); shape
    #: (0, 0) where not recorded (an older trace)
    nis: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **vars(self))


def load_trace(path: Path) -> Trace | None:
    """A :class:`Trace` saved with :meth:`Trace.save`, or None if it cannot be read."""
    z = load_npz(path)
    return None if z is None else Trace(**z)


def load_npz(path: Path) -> dict[str, Any] | None:
    """Every array of an ``.npz`` file, read once (an ``NpzFile`` decompresses on every access),
    or None if the file is missing or cannot be read (one cut short: a full disk, a process
    killed as it wrote). The file is opened here: ``np.load`` of a path leaves it open where the
    zip is broken."""
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            return dict(z)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error):
        return None


def load_json(path: Path) -> Any | None:
    """A JSON file's content, or None if it is missing or cannot be read."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def json_default(o: Any) -> Any:
    """``json.dumps`` default of the reports: numpy scalars as Python numbers."""
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: Path, content: Any) -> None:
    """``content`` as indented JSON (numpy scalars as numbers, NaN refused)."""
    path.write_text(json.dumps(content, indent=2, allow_nan=False, default=json_default) + "\n")


def json_bytes(content: dict[str, Any]) -> bytes:
    """``content`` as the atomic JSON files hold it (indented, a newline at the end)."""
    return (json.dumps(content, indent=2) + "\n").encode()


def write_json_atomic(path: Path, content: dict[str, Any]) -> None:
    """Write ``content`` as JSON to ``path`` through a temporary file and a rename: a reader
    polling for the file never sees half of it (the processes' ready files, the sidecars)."""
    write_bytes_atomic(path, json_bytes(content))


def recording_id(scenario: str, variant: str, mode: str, *, when: float | None = None) -> str:
    """A new recording id for one run: readable and unique, e.g.
    ``motor_step.fuzzy_pid.lockstep.20250101T120000.1a2b3c4d``."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.localtime(when))
    return f"{scenario}.{variant}.{mode}.{stamp}.{uuid.uuid4().hex[:8]}"


def recording_name(scenario: str, variant: str, mode: str) -> str:
    return f"{scenario} / {variant} ({mode})"
