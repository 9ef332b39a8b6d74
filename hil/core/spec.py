"""A scenario's specification: targets on the figures of a run, and the verdicts. Pure.

``[spec]`` keys (all optional):

============================== ==============================================================
``overshoot_pct_max``          every step record's overshoot (%) at most this
``rise_time_s_max``            every step record's rise time 0–100 % (s)
``settling_time_s_max``        every step record settles (2 % band) within this (s)
``steady_state_error_pct_max`` every step record's steady-state error (%)
``balance_within_s``           every balance record converged, settled within this (s)
``tracking_rms_error_m_max``   every tracking record's RMS tip error (m)
``deadline_misses_max``        deadline misses of the run (bus runs)
``missing_frames_max``         TPDOs that did not arrive in their cycle (bus runs)
``bus_load_mean_pct_max``      modelled mean bus load (%) (bus runs)
``bus_load_peak_pct_max``      modelled load of the busiest cycle (%) (bus runs)
``recovered_within_s``         every incident recovered within this (s) after it was detected
                               (bus runs; ``[control] on_fault = "recover"``: the report's
                               ``recovered`` entries; an incident not recovered fails it)
============================== ==============================================================
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from hil.core.errors import ConfigError

__all__ = [
    "RECORD_TARGETS",
    "SPEC_KEYS",
    "WINDOW_TARGETS",
    "check_spec",
    "slowest_recovery",
    "verdicts",
]

#: targets on a figure of the run's records (a run without records cannot show them)
RECORD_TARGETS = (
    "overshoot_pct_max",
    "rise_time_s_max",
    "settling_time_s_max",
    "steady_state_error_pct_max",
    "balance_within_s",
    "tracking_rms_error_m_max",
)
#: record targets that need the run to last their limit (s)
WINDOW_TARGETS = ("settling_time_s_max", "balance_within_s")

SPEC_KEYS = (
    *RECORD_TARGETS,
    "deadline_misses_max",
    "missing_frames_max",
    "bus_load_mean_pct_max",
    "bus_load_peak_pct_max",
    "recovered_within_s",
)

_STEP = {
    "overshoot_pct_max": "overshoot_pct",
    "rise_time_s_max": "rise_time_s",
    "settling_time_s_max": "settling_time_s",
    "steady_state_error_pct_max": "steady_state_error_pct",
}
_RUN = {
    "deadline_misses_max": ("deadline_misses",),
    "missing_frames_max": ("missing_frames",),
    "bus_load_mean_pct_max": ("bus_load_pct", "mean"),
    "bus_load_peak_pct_max": ("bus_load_pct", "max"),
}


def check_spec(spec: Mapping[str, Any], where: str) -> dict[str, float]:
    """Validate a ``[spec]`` table: known keys, finite non-negative numbers."""
    out: dict[str, float] = {}
    problems = []
    for k, v in spec.items():
        if k not in SPEC_KEYS:
            problems.append(f"spec.{k}: unknown target (known: {', '.join(SPEC_KEYS)})")
        elif (
            isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0
        ):
            problems.append(f"spec.{k}: must be a finite number >= 0, got {v!r}")
        else:
            out[k] = float(v)
    if problems:
        raise ConfigError(f"{where}: " + "; ".join(problems))
    return out


def _verdict(target: str, limit: float, value: Any, what: str) -> dict[str, Any]:
    ok = value is not None and value <= limit * (1 + 1e-12)
    return {"target": target, "what": what, "limit": limit, "value": value, "pass": bool(ok)}


def verdicts(spec: Mapping[str, float], report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Pass or fail per target, from a report's ``metrics`` and run figures.

    A target whose figure does not exist in this run (e.g. a bus target in an offline run)
    is left out; a record whose figure is ``None`` (never settled) fails.
    """
    out: list[dict[str, Any]] = []
    metrics = report.get("metrics", [])
    for key, limit in spec.items():
        if key in _STEP:
            field = _STEP[key]
            for m in metrics:
                if m["kind"] == "step":
                    out.append(
                        _verdict(key, limit, m.get(field), f"{m['variant']} {m['joint']} {field}")
                    )
        elif key == "balance_within_s":
            for m in metrics:
                if m["kind"] == "balance":
                    value = m["settling_time_s"] if m["converged"] else None
                    out.append(
                        _verdict(key, limit, value, f"{m['variant']} balance settling_time_s")
                    )
        elif key == "tracking_rms_error_m_max":
            for m in metrics:
                if m["kind"] == "tracking":
                    out.append(
                        _verdict(
                            key, limit, m.get("rms_error_m"), f"{m['variant']} tip rms_error_m"
                        )
                    )
        elif key == "recovered_within_s":
            if isinstance(report.get("incidents"), list):
                out.append(_verdict(key, limit, slowest_recovery(report), "incidents recovered"))
        elif key in _RUN:
            path = _RUN[key]
            found: Any = report
            for p in path:
                found = found.get(p) if isinstance(found, Mapping) else None
            if path[0] in report:
                out.append(_verdict(key, limit, found, ".".join(path)))
    return out


def slowest_recovery(report: Mapping[str, Any]) -> float | None:
    """The longest time from an incident to its recovery (s) of a report's ``incidents`` and
    ``recovered`` entries: 0.0 without incidents, None where an incident was not recovered."""
    incidents = report.get("incidents") or []
    after = {r["incident"]: float(r["after_s"]) for r in report.get("recovered") or []}
    if any(i not in after for i in range(len(incidents))):
        return None
    return max(after.values(), default=0.0)
