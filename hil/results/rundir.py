"""The run directory's format: its files' names, and one reader and writer per kind of file.

A bus run (``hil run``) writes:

=========================== ===================================================================
``run.json``                what was run (scenario, variant, mode, bus, overrides)
``control.npz``, ``.json``  the controller's per-cycle records and its summary
``truth.npz``, ``.npz.json`` the emulator's true states and its per-cycle bus load
``frames.blf``, ``.blf.json`` every frame on the bus, and the recorder's summary
``control_reference.npz``   what the law followed (the controller's, beside its records)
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

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator.mechanisms.base import FloatArray

__all__ = [
    "BUS_LOAD_PER_CYCLE",
    "CONTROL",
    "FRAMES_LOG",
    "OFFLINE_REFERENCE",
    "OFFLINE_REPORT",
    "OFFLINE_TRACE",
    "PLOTS_DIR",
    "PROGRESS",
    "REPORT_JSON",
    "REPORT_MD",
    "RUN_JSON",
    "SCHEMA_VERSION",
    "TRUTH",
    "Trace",
    "json_default",
    "load_json",
    "load_npz",
    "load_trace",
    "process_log",
    "ready_file",
    "recording_file",
    "reference_file",
    "reference_path",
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
REPORT_JSON = "report.json"
REPORT_MD = "report.md"
BUS_LOAD_PER_CYCLE = "bus_load_per_cycle.npy"
PLOTS_DIR = "plots"


#: the controller's progress (``cycles_done cycles_planned``), for the supervisor
PROGRESS = ".progress"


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

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **vars(self))


def load_trace(path: Path) -> Trace | None:
    """A :class:`Trace` saved with :meth:`Trace.save`, or None if it cannot be read."""
    z = load_npz(path)
    return None if z is None else Trace(**z)


def load_npz(path: Path) -> dict[str, Any] | None:
    """Every array of an ``.npz`` file, read once (an ``NpzFile`` decompresses on every access),
    or None if the file is missing or cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return dict(z)
    except (OSError, ValueError):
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


def write_json_atomic(path: Path, content: dict[str, Any]) -> None:
    """Write ``content`` as JSON to ``path`` through a temporary file and a rename: a reader
    polling for the file never sees half of it (the processes' ready files, the sidecars)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(content, indent=2) + "\n")
    os.replace(tmp, path)
