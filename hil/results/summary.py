"""A readable one-screen summary of a report (offline or bus run)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["disturbance_comparison", "format_run_summary", "format_summary", "format_value"]


def format_value(v: Any, unit: str = "", digits: int = 3) -> str:
    """A figure as the summaries and plots print it: ``—`` for None, yes/no, ``digits``
    significant digits for a float, then ``unit``."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}{unit}"
    return f"{v}{unit}"


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def format_summary(report: dict[str, Any]) -> str:
    """Format the metrics and estimator records of ``report`` as plain-text tables."""
    out = [f"scenario {report.get('scenario')} ({report.get('mode')})", *_figure_tables(report)]
    variants = report.get("variants", [])
    if variants:
        rows = [
            [
                v["name"],
                str(v["cycles"]),
                format_value(v["period_s"] * 1e3, " ms"),
                format_value(v.get("realtime_factor"), "x"),
            ]
            for v in variants
        ]
        out += ["", _table(rows, ["variant", "cycles", "period", "speed vs real time"])]
    if report.get("run_dir"):
        out += ["", f"run directory: {report['run_dir']}"]
    return "\n".join(out)


def _figure_tables(report: dict[str, Any]) -> list[str]:
    """The lines of the step, balance, tracking and estimator tables, each after a blank line."""
    out: list[str] = []
    steps = [m for m in report.get("metrics", []) if m["kind"] == "step"]
    if steps:
        rows = [
            [
                m["variant"],
                m["controller"],
                m["joint"],
                format_value(m["reference"], " rad"),
                format_value(m["overshoot_pct"], " %"),
                format_value(m["rise_time_s"], " s"),
                format_value(m["rise_time_10_90_s"], " s"),
                format_value(m["settling_time_s"], " s"),
                format_value(m["steady_state_error_pct"], " %"),
            ]
            for m in steps
        ]
        out += [
            "",
            "step responses",
            _table(
                rows,
                [
                    "variant",
                    "controller",
                    "joint",
                    "ref",
                    "overshoot",
                    "rise 0-100",
                    "rise 10-90",
                    "settling 2%",
                    "ss error",
                ],
            ),
        ]
    bal = [m for m in report.get("metrics", []) if m["kind"] == "balance"]
    if bal:
        rows = [
            [
                m["variant"],
                str(m.get("case", "")),
                m["drives"],
                m["gain"],
                format_value(m["converged"]),
                format_value(m["settling_time_s"], " s"),
                format_value(m["max_abs_torque_nm"], " N·m"),
            ]
            for m in bal
        ]
        out += [
            "",
            "balance",
            _table(rows, ["variant", "case", "drives", "gain", "converged", "settling", "max |τ|"]),
        ]
    track = [m for m in report.get("metrics", []) if m["kind"] == "tracking"]
    if track:
        rows = [
            [
                m["variant"],
                m["controller"],
                m["quantity"],
                format_value(m["rms_error_m"] * 1e3, " mm"),
                format_value(m["max_error_m"] * 1e3, " mm"),
                format_value(math.degrees(m["rms_angle_error_rad"]), " deg"),
                format_value(math.degrees(m["max_angle_error_rad"]), " deg"),
            ]
            for m in track
        ]
        out += [
            "",
            "tip tracking (error of the measured tip pose against the path)",
            _table(
                rows,
                ["variant", "controller", "quantity", "RMS", "max", "RMS angle", "max angle"],
            ),
        ]
    est = report.get("estimator", [])
    if est:
        rows = [
            [
                e["variant"],
                e["joint"],
                format_value(e["resolution_rad"], " rad"),
                format_value(e["kalman_rms_rad_s"], " rad/s"),
                format_value(e["finite_difference_rms_rad_s"], " rad/s"),
                format_value(e.get("ratio"), ""),
                format_value(e.get("nis_mean"), ""),
                format_value(e.get("nis_in_bounds_pct"), " %"),
                format_value(e.get("chatter_nm"), " N·m"),
            ]
            for e in est
        ]
        out += [
            "",
            "velocity estimate (RMS error against the true velocity)",
            _table(
                rows,
                [
                    "variant",
                    "joint",
                    "encoder step",
                    "Kalman",
                    "finite difference",
                    "ratio",
                    "NIS mean",
                    "NIS in 95 % bounds",
                    "chatter",
                ],
            ),
        ]
    return out


def disturbance_comparison(
    records: Mapping[str, Sequence[Mapping[str, Any]]], *, fault: int | None = None
) -> dict[str, Any]:
    """Which variant rejects a load better, from each variant's ``disturbance`` records (the
    reports of runs of one scenario and fault plan, :mod:`hil.results.disturbance`).

    Per variant: ``peak_deviation_rad``, the largest ``|peak_deviation|`` over its joints
    (rad), and ``recovery_time_s``, the longest recovery back into the band (s; None where a
    joint did not recover by the end of its run, which ranks last). ``by_peak_deviation`` and
    ``by_recovery_time`` name the best variant by each (ties: the first given);
    ``better`` the one best by both, or None where they disagree; ``text`` says it in a
    sentence. ``fault``: compare that fault's records only (default: every record).

    Raises
    ------
    ValueError
        ``records`` is empty, or a variant has no record (of ``fault``).
    """
    if not records:
        raise ValueError("disturbance_comparison: no variant to compare")
    per: dict[str, dict[str, float | None]] = {}
    for name, recs in records.items():
        mine = [r for r in recs if fault is None or r.get("fault") == fault]
        if not mine or any(r.get("peak_deviation") is None for r in mine):
            raise ValueError(f"disturbance_comparison: variant {name!r} has no disturbance record")
        recoveries = [r.get("recovery_time_s") for r in mine]
        per[name] = {
            "peak_deviation_rad": max(abs(float(r["peak_deviation"])) for r in mine),
            "recovery_time_s": (
                None
                if any(x is None for x in recoveries)
                else max(float(x) for x in recoveries if x is not None)
            ),
        }

    def recovery(name: str) -> float:
        rec = per[name]["recovery_time_s"]
        return math.inf if rec is None else rec

    names = list(per)
    by_peak = min(names, key=lambda n: per[n]["peak_deviation_rad"] or 0.0)
    by_rec = min(names, key=recovery)
    better = by_peak if by_peak == by_rec else None
    if better is not None:
        text = f"{better} rejects the load better (smallest peak deviation and fastest recovery)"
    else:
        text = (
            f"no variant is better on both: {by_peak} has the smallest peak deviation, "
            f"{by_rec} the fastest recovery"
        )
    return {
        "variants": per,
        "by_peak_deviation": by_peak,
        "by_recovery_time": by_rec,
        "better": better,
        "text": text,
    }


def format_run_summary(report: dict[str, Any]) -> str:
    """One screen for a bus run: outcome, figures (beside the offline run's), timing, verdicts."""
    out = [
        f"{report['scenario']} / {report['variant']}: {report['mode']} on {report['bus']}",
        f"outcome: {report['outcome']}" + (f" — {report['error']}" if report.get("error") else ""),
        f"cycles {report.get('cycles', 0)}, frames logged {report.get('frames_logged', 0)}",
    ]
    out += "\n".join(_figure_tables(report)).splitlines()
    off = (report.get("offline") or {}).get("metrics", [])
    if off:
        out += ["", "offline run of the same variant:"]
        out += "\n".join(_figure_tables({"metrics": off})).splitlines()[1:]
    timing = report.get("timing")
    if timing:
        rows = [
            [k, *(format_value(v[p]) for p in ("p50", "p99", "max"))] for k, v in timing.items()
        ]
        if report.get("baseline"):
            b = report["baseline"]["sync_lateness_us"]
            rows.insert(
                0,
                [
                    "baseline lateness (bare loop)",
                    *(format_value(b[p]) for p in ("p50", "p99", "max")),
                ],
            )
        out += ["", _table(rows, ["timing (µs)", "p50", "p99", "max"])]
        out.append(
            f"deadline misses {report.get('deadline_misses')}, "
            f"missing frames {report.get('missing_frames')}"
        )
    if report.get("realtime_factor"):
        out.append(f"control loop ran at {report['realtime_factor']:.2f} x real time")
    if report.get("bus_load_pct"):
        b = report["bus_load_pct"]
        out.append(
            f"bus load (modelled, 1 Mbit/s): mean {b['mean']:.1f} %, busiest cycle {b['max']:.1f} %"
        )
    for v in report.get("verdicts", []):
        out.append(
            f"spec {v['target']:<28} {v['what']:<40} {format_value(v['value'])} <= "
            f"{format_value(v['limit'])}: {'pass' if v['pass'] else 'FAIL'}"
            + (f" ({v['reason']})" if v.get("reason") else "")
        )
    ref = report.get("reference")
    if ref:
        out += [
            "",
            f"fault-free reference run (lockstep, {ref.get('run_dir')}): {ref.get('outcome')}, "
            f"{ref.get('incidents')} incident(s)",
        ]
        out += "\n".join(_figure_tables({"metrics": ref.get("metrics") or []})).splitlines()[1:]
    if report.get("run_dir"):
        out.append(f"run directory: {report['run_dir']}")
    return "\n".join(out)
