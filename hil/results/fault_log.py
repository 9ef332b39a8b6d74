"""``faults.json``: what the emulator applied of a run's fault plan and what it observed.

Written by the emulator (:class:`hil.processes.faults.FaultInjector`) beside ``truth.npz``, read by
the report (its ``fault_plan``). One JSON object::

    {"faults": [
        {"index": 0, "kind": "drive_fault", "target": "node 1",
         "window": {"at_s": 0.2, "duration_s": 0.05, "start_cycle": 200, "end_cycle": 250,
                    "started_s": 0.2, "ended_s": 0.25},
         "params": {"code": 8976}, "seed": 123,
         "observed": {"emcy": [{"node": 1, "t": 0.2, "code": 8976, "register": 3}],
                      "states": [{"node": 1, "t": 0.2, "nmt": "OPERATIONAL",
                                  "cia402": "FAULT_REACTION_ACTIVE"}]}}]}

``started_s`` / ``ended_s`` are null while the run did not reach the window's start / end.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.results.rundir import FAULT_LOG, load_json, write_json_atomic

__all__ = ["FAULT_LOG", "fault_log_path", "load_fault_log", "write_fault_log"]


def fault_log_path(truth: Path) -> Path:
    """The fault log beside the emulator's truth file (``RUN_DIR/truth.npz`` ->
    ``RUN_DIR/faults.json``)."""
    return Path(truth).with_name(FAULT_LOG)


def write_fault_log(path: Path, entries: list[dict[str, Any]]) -> None:
    """Write the entries (atomically: a reader never sees half a file)."""
    write_json_atomic(path, {"faults": entries})


def load_fault_log(path: Path) -> list[dict[str, Any]] | None:
    """The entries, or None where the run left no (readable) fault log."""
    content = load_json(path)
    if not isinstance(content, dict) or not isinstance(content.get("faults"), list):
        return None
    return list(content["faults"])
