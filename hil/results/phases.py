"""Where the wall time of a run went, phase by phase: the report's ``phases_s``.

The boundaries come from the run's own files, each stamped by the process that saw the moment
(Unix time, comparable between processes on one machine): the supervisor's ``timeline`` in
run.json (:class:`hil.processes.supervisor.Supervisor`), the controller's ``loop_started_at`` and
``loop_wall_s`` in control.json, ``hil run``'s ``offline_s`` in run.json; the report measures
itself and its plots.

Phases (s), those the run reached:

``offline``
    the offline run of the same variant, before the bus run (``hil run`` without
    ``--no-offline``);
``start_up``
    the supervisor's start to the controller's first cycle: the recorder, the emulator and the
    controller started one after the other, the controller's start-up over the bus (NMT, SDO
    configuration, the drives enabled);
``loop``
    the controller's cyclic loop;
``records``
    the loop's end to the controller's exit: the safe stop, the records written;
``shutdown``
    the controller's exit to the emulator and the recorder stopped (the truth, the frames log);
``recording``
    ``hil run`` writing the emulator's part of the run's rerun recording from its truth records
    (``emulator.rrd``; the emulator itself writes it only where it streams to a live viewer):
    run.json's ``recording_s``;
``reference_run``
    the fault-free reference run beside a run with a fault plan (``hil run``);
``report``
    the report's figures and files, without the plots;
``plots``
    the plots.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["PHASES", "run_phases"]

#: the phases, in the order a ``hil run`` goes through them
PHASES = (
    "offline",
    "start_up",
    "loop",
    "records",
    "shutdown",
    "recording",
    "reference_run",
    "report",
    "plots",
)


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def run_phases(
    run: Mapping[str, Any] | None,
    control: Mapping[str, Any] | None,
    *,
    report_s: float,
    plots_s: float | None,
    extra: Mapping[str, float] | None = None,
) -> dict[str, float]:
    """The phases of a run (s, rounded to the ms), in :data:`PHASES` order, those known.

    ``run``: run.json (``offline_s``, ``recording_s``, ``timeline``); ``control``: control.json
    (``loop_wall_s``, ``loop_started_at``); ``report_s``, ``plots_s``: the report's own;
    ``extra``: phases the caller measured (``reference_run``). A boundary that is missing (a
    run that failed before its loop, a controller run alone) leaves out the phases it bounds;
    none is negative.
    """
    timeline = (run or {}).get("timeline") or {}
    at = {k: _number(v) for k, v in timeline.items()}
    loop = _number((control or {}).get("loop_wall_s"))
    loop_start = _number((control or {}).get("loop_started_at"))
    loop_end = loop_start + loop if loop_start is not None and loop is not None else None
    found: dict[str, float | None] = {
        "offline": _number((run or {}).get("offline_s")),
        "start_up": _between(at.get("started"), loop_start),
        "loop": loop if loop_start is not None else None,
        "records": _between(loop_end, at.get("controller_exited")),
        "shutdown": _between(at.get("controller_exited"), at.get("stopped")),
        "recording": _number((run or {}).get("recording_s")),
        "report": report_s,
        "plots": plots_s,
        **dict(extra or {}),
    }
    return {k: round(max(0.0, v), 3) for k in PHASES if (v := found.get(k)) is not None}


def _between(start: float | None, end: float | None) -> float | None:
    return end - start if start is not None and end is not None else None
