"""The report of a bus run: ``report.json`` and ``report.md``, from the run directory's files.

Inputs (all written by the run's processes, :mod:`hil.results.rundir`): ``control.npz`` /
``control.json`` (the controller's per-cycle records) and ``control_reference.npz`` (what its law
followed), ``truth.npz`` (the emulator's true states), ``frames.blf`` (every frame, by the
recorder), ``offline.json`` and ``offline_trace.npz`` (the same variant run offline, for
comparison); and the plant model the run built, handed down (nothing is rebuilt from the
configuration). A missing file is not an error: the report says what it lacks, and a failed run
still gets its report. The plots (:mod:`hil.results.plots`) go to ``plots/`` and are linked from
``report.md``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.config import Scenario, Variant
from hil.core.spec import verdicts
from hil.results.figures import figures
from hil.results.frames_log import frames_summary
from hil.results.references import LawReference
from hil.results.rundir import (
    BUS_LOAD_PER_CYCLE,
    CONTROL,
    FRAMES_LOG,
    OFFLINE_REPORT,
    OFFLINE_TRACE,
    PLOTS_DIR,
    REPORT_JSON,
    REPORT_MD,
    SCHEMA_VERSION,
    TRUTH,
    Trace,
    load_json,
    load_npz,
    load_trace,
    reference_path,
    sidecar_path,
    summary_path,
    write_json,
)
from hil.results.timing import percentiles
from plant_emulator.mechanisms.base import FloatArray
from plant_emulator.plant import CoupledPlant

__all__ = ["TIMING_FIGURES", "build_report", "write_markdown"]

TIMING_FIGURES = ("sync_lateness_us", "tpdo_latency_us", "compute_us", "rpdo_latency_us")

log = logging.getLogger("hil.results.report")


def _trace(control: Any, truth: Any | None, n_cycles: int) -> Trace:
    """The controller's records with the truth beside them (NaN where the truth is missing)."""
    m = n_cycles

    def truth_of(key: str, width: int) -> FloatArray:
        out = np.full((m, width), np.nan)
        if truth is not None and key in truth:
            src = truth[key][:m]
            out[: len(src), : src.shape[1] if src.ndim > 1 else 0] = src
        return out

    n = control["position"].shape[1]
    cur = truth.get("current", np.zeros((0, 0))) if truth is not None else np.zeros((0, 0))
    return Trace(
        t=control["t"][:m],
        q_true=truth_of("q", n),
        qd_true=truth_of("qd", n),
        q_meas=control["position"][:m],
        v_kf=control["velocity"][:m],
        v_fd=control["velocity_fd"][:m],
        tau_cmd=control["torque_cmd"][:m],
        tau_meas=control["torque_meas"][:m],
        current=truth_of("current", cur.shape[1] if cur.ndim > 1 else 0),
        compute_s=control["compute_us"][:m] * 1e-6,
    )


def build_report(
    run_dir: Path,
    scenario: Scenario,
    variant: Variant,
    plant: CoupledPlant,
    *,
    mode: str,
    bus: str,
    failure: str | None = None,
    exit_codes: dict[str, int | None] | None = None,
) -> dict[str, Any]:
    """Assemble the report of the run in ``run_dir`` (and write report.json and report.md).

    ``plant`` is the variant's plant model as the run built it (its mechanism and encoders, for
    the figures and the drawings); what the law followed is read from the run's files.
    """
    failures = [failure] if failure else []
    report: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "scenario": scenario.name,
        "scenario_path": str(scenario.path),
        "variant": variant.name,
        "mode": mode,
        "bus": bus,
        "period_s": variant.control.period_s,
        "exit_codes": exit_codes or {},
    }
    control = load_npz(run_dir / CONTROL)
    ctl_summary = load_json(summary_path(run_dir / CONTROL))
    truth = load_npz(run_dir / TRUTH)
    if ctl_summary and ctl_summary.get("error"):
        failures.append(f"controller: {ctl_summary['error']}")
    report["cycles"] = len(control["t"]) if control is not None else 0
    report["metrics"], report["estimator"] = [], []
    tr = None
    law = LawReference.load(reference_path(run_dir / CONTROL))
    if control is not None and report["cycles"] > 0:
        tr = _trace(control, truth, report["cycles"])
        if law is None:
            failures.append("no record of what the law followed (control_reference.npz missing)")
        report["metrics"], est = figures(variant, tr, plant, law)
        report["estimator"] = est
        report["timing"] = {name: percentiles(control[name]) for name in TIMING_FIGURES}
        report["deadline_misses"] = int(np.sum(control["deadline_miss"]))
        report["missing_frames"] = int(np.sum(control["missing"]))
        if "baseline_lateness_us" in control and len(control["baseline_lateness_us"]):
            report["baseline"] = {"sync_lateness_us": percentiles(control["baseline_lateness_us"])}
    elif control is None:
        failures.append("no controller records (control.npz missing)")
    if ctl_summary:
        report["realtime_factor"] = ctl_summary.get("realtime_factor")
        report["realtime_settings"] = ctl_summary.get("realtime_settings")
        report["drive_scaling"] = ctl_summary.get("scaling")
    frames = (
        frames_summary(run_dir / FRAMES_LOG, variant.control.period_s)
        if (run_dir / FRAMES_LOG).exists()
        else None
    )
    per_cycle: list[float] = []
    if frames is None:
        failures.append("no frames log (frames.blf missing)")
    else:
        report["frames_logged"] = frames["frames"]
        report["frames_log"] = {k: v for k, v in frames.items() if k != "bus_load_per_cycle"}
        if "bus_load_pct" in frames:
            report["bus_load_pct"] = frames["bus_load_pct"]
        per_cycle = frames.get("bus_load_per_cycle", [])
    recorder = load_json(sidecar_path(run_dir / FRAMES_LOG))
    if recorder:
        report["recorder"] = {
            k: recorder.get(k) for k in ("frames", "kernel_drops", "sequence_gaps", "complete")
        }
    report["verdicts"] = verdicts(scenario.spec, report)
    if any(not v["pass"] for v in report["verdicts"]):
        failed = [
            f"{v['target']} ({v['what']}: {_num(v['value'])} > {_num(v['limit'])})"
            for v in report["verdicts"]
            if not v["pass"]
        ]
        report["spec_failed"] = failed
    report["offline"] = load_json(run_dir / OFFLINE_REPORT)
    report["outcome"] = "failed" if failures else "ok"
    report["error"] = "; ".join(failures) if failures else None
    report["plots"] = []
    if control is not None and tr is not None and report["cycles"] > 1:
        try:
            report["plots"] = _plots(
                run_dir, scenario, variant, plant, report, control, truth, per_cycle, tr, law
            )
        except Exception as err:  # a plot that fails must not cost the run its report
            log.exception("plots failed")
            report["plots_error"] = f"{type(err).__name__}: {err}"
    write_json(run_dir / REPORT_JSON, report)
    np.save(run_dir / BUS_LOAD_PER_CYCLE, np.asarray(per_cycle, dtype=float))
    write_markdown(run_dir / REPORT_MD, report)
    return report


def _plots(
    run_dir: Path,
    scenario: Scenario,
    variant: Variant,
    plant: CoupledPlant,
    report: dict[str, Any],
    control: dict[str, Any],
    truth: dict[str, Any] | None,
    per_cycle: list[float],
    tr: Trace,
    law: LawReference | None,
) -> list[dict[str, str]]:
    """Draw the run's plots into ``run_dir/plots``; returns ``[{file, caption}]``."""
    from hil.results.plots import RunData, run_plots

    m = report["cycles"]
    tau = np.full((m, tr.tau_cmd.shape[1]), np.nan)
    if truth is not None and "tau" in truth and truth["tau"].ndim == 2:
        src = truth["tau"][:m]
        tau[: len(src), : src.shape[1]] = src
    run = RunData(
        label=f"over the bus ({report['mode']})",
        trace=tr,
        tau_true=tau,
        timing={k: control[k][:m] for k in TIMING_FIGURES},
        baseline_us=control.get("baseline_lateness_us"),
        bus_load_pct=np.asarray(per_cycle, dtype=float) if per_cycle else None,
        metrics=report.get("metrics", []),
        realtime=report["mode"] == "realtime",
    )
    off = load_trace(run_dir / OFFLINE_TRACE)
    offline = RunData("offline", off) if off is not None and len(off.t) else None
    plots = run_plots(
        run_dir / PLOTS_DIR,
        variant,
        scenario.spec,
        run,
        title=f"{scenario.name} / {variant.name}: {report['mode']} run on {report['bus']}",
        plant=plant,
        law=law,
        offline=offline,
    )
    return [{"file": p.path.relative_to(run_dir).as_posix(), "caption": p.caption} for p in plots]


def _num(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _offline_metric(report: dict[str, Any], rec: dict[str, Any]) -> dict[str, Any] | None:
    off = report.get("offline") or {}
    for m in off.get("metrics", []):
        if (
            m["kind"] == rec["kind"]
            and m.get("variant") == rec.get("variant")
            and m.get("joint") == rec.get("joint")
        ):
            return dict(m)
    return None


def write_markdown(path: Path, report: dict[str, Any]) -> None:
    """A human-readable report: outcome, verdicts, figures beside the offline run, timing, bus."""
    lines = [
        f"# {report['scenario']} / {report['variant']}: {report['mode']} run on {report['bus']}",
        "",
    ]
    lines += [
        f"**Outcome: {report['outcome']}**"
        + (f" — {report['error']}" if report.get("error") else ""),
        "",
    ]
    lines += [
        f"{report.get('cycles', 0)} cycles of {report['period_s'] * 1e3:.3g} ms; "
        f"{report.get('frames_logged', 0)} frames logged.",
        "",
    ]
    if report.get("verdicts"):
        lines += [
            "## Specification",
            "",
            "| target | what | limit | value | verdict |",
            "| --- | --- | --- | --- | --- |",
        ]
        for v in report["verdicts"]:
            lines.append(
                f"| {v['target']} | {v['what']} | {_num(v['limit'])} | {_num(v['value'])} | "
                f"{'pass' if v['pass'] else '**FAIL**'} |"
            )
        lines.append("")
    steps = [m for m in report.get("metrics", []) if m["kind"] == "step"]
    if steps:
        lines += [
            "## Step response (bus run beside the offline run)",
            "",
            "| joint | figure | offline | over the bus |",
            "| --- | --- | --- | --- |",
        ]
        for m in steps:
            off = _offline_metric(report, m) or {}
            for key, label in (
                ("overshoot_pct", "overshoot (%)"),
                ("rise_time_s", "rise time 0–100 % (s)"),
                ("rise_time_10_90_s", "rise time 10–90 % (s)"),
                ("settling_time_s", "settling 2 % (s)"),
                ("steady_state_error_pct", "steady-state error (%)"),
            ):
                lines.append(
                    f"| {m['joint']} | {label} | {_num(off.get(key))} | {_num(m.get(key))} |"
                )
        lines.append("")
    for kind, title, keys in (
        ("balance", "Balance", ("converged", "settling_time_s", "max_abs_torque_nm")),
        ("tracking", "Tracking", ("rms_error_m", "max_error_m")),
    ):
        found = [m for m in report.get("metrics", []) if m["kind"] == kind]
        if not found:
            continue
        lines += [
            f"## {title} (bus run beside the offline run)",
            "",
            "| figure | offline | over the bus |",
            "| --- | --- | --- |",
        ]
        for m in found:
            off = _offline_metric(report, m) or {}
            for key in keys:
                lines.append(f"| {key} | {_num(off.get(key))} | {_num(m.get(key))} |")
        lines.append("")
    if report.get("estimator"):
        lines += [
            "## Velocity estimate (RMS error against the true velocity, rad/s)",
            "",
            "| joint | Kalman | finite difference |",
            "| --- | --- | --- |",
        ]
        for e in report["estimator"]:
            lines.append(
                f"| {e['joint']} | {_num(e['kalman_rms_rad_s'])} | "
                f"{_num(e['finite_difference_rms_rad_s'])} |"
            )
        lines.append("")
    if report.get("timing"):
        lines += [
            "## Timing over the bus (µs, monotonic clock)",
            "",
            "| figure | p50 | p99 | max |",
            "| --- | --- | --- | --- |",
        ]
        if report.get("baseline"):
            b = report["baseline"]["sync_lateness_us"]
            lines.append(
                f"| machine baseline: bare loop lateness | {_num(b['p50'])} | "
                f"{_num(b['p99'])} | {_num(b['max'])} |"
            )
        for name, p in report["timing"].items():
            lines.append(f"| {name} | {_num(p['p50'])} | {_num(p['p99'])} | {_num(p['max'])} |")
        lines += [
            "",
            f"Deadline misses: {report.get('deadline_misses')}; "
            f"missing frames: {report.get('missing_frames')}.",
            "",
        ]
    if report.get("bus_load_pct"):
        b = report["bus_load_pct"]
        lines += [
            f"Modelled bus load at 1 Mbit/s: mean {b['mean']:.1f} %, "
            f"busiest cycle {b['max']:.1f} %.",
            "",
        ]
    if report.get("realtime_settings"):
        lines += [f"Realtime settings granted: `{json.dumps(report['realtime_settings'])}`", ""]
    if report.get("plots"):
        lines += ["## Plots", ""]
        for p in report["plots"]:
            lines += [f"### {p['caption']}", "", f"![{p['caption']}]({p['file']})", ""]
    elif report.get("plots_error"):
        lines += [f"No plots: {report['plots_error']}", ""]
    path.write_text("\n".join(lines) + "\n")
