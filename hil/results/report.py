"""The report of a bus run: ``report.json`` and ``report.md``, from the run directory's files.

Inputs (all written by the run's processes, :mod:`hil.results.rundir`): ``control.npz`` /
``control.json`` (the controller's per-cycle records) and ``control_reference.npz`` (what its law
followed), ``truth.npz`` (the emulator's true states), ``frames.blf`` (every frame, by the
recorder), ``offline.json`` and ``offline_trace.npz`` (the same variant run offline, for
comparison), ``incidents.json`` (the controller's watch over the nodes: incidents, EMCYs, node
states, malformed frames), ``faults.json`` (what the emulator applied of a fault plan and
observed: the report's ``fault_plan`` and ``disturbance``); and the plant model the run built,
handed down (nothing is rebuilt from the configuration). A missing file is not an error: the
report says what it lacks, and a failed run still gets its report. The plots
(:mod:`hil.results.plots`) go to ``plots/`` and are linked from ``report.md``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.config import Scenario, Variant
from hil.core.spec import RECORD_TARGETS, WINDOW_TARGETS, verdicts
from hil.results.disturbance import disturbance_metrics
from hil.results.fault_log import load_fault_log
from hil.results.figures import figures
from hil.results.frames_log import frames_lost, frames_summary
from hil.results.phases import run_phases
from hil.results.references import LawReference
from hil.results.rundir import (
    BUS_LOAD_PER_CYCLE,
    CONTROL,
    FAULT_LOG,
    FRAMES_LOG,
    INCIDENTS,
    OFFLINE_REPORT,
    OFFLINE_TRACE,
    PLOTS_DIR,
    REFERENCE_RUN,
    REPORT_JSON,
    REPORT_MD,
    RUN_JSON,
    SCHEMA_VERSION,
    STALLS,
    TRUTH,
    Trace,
    load_json,
    load_records,
    load_trace,
    process_file,
    reference_path,
    sidecar_path,
    summary_path,
    write_json,
)
from hil.results.timing import percentiles
from plant_emulator.mechanisms.base import FloatArray
from plant_emulator.plant import CoupledPlant

__all__ = ["TIMING_FIGURES", "build_report", "fault_windows", "write_markdown"]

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
        nis=control["nis"][:m] if "nis" in control else np.zeros((0, 0)),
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
    controller_only: bool = False,
    plots: bool = True,
    phases: Mapping[str, float] | None = None,
    not_written: Sequence[str] = (),
) -> dict[str, Any]:
    """Assemble the report of the run in ``run_dir`` (and write report.json and report.md).

    ``plant`` is the variant's plant model as the run built it (its mechanism and encoders, for
    the figures and the drawings); what the law followed is read from the run's files. A run of
    the controller alone (``controller_only``: ``hil control --run-dir``, against physical
    drives or an emulator of its own) has no truth and may have no frames log: the figures are
    the controller's measurements'. ``plots`` False: no plots (the fault-free reference run
    ``hil run`` makes beside a run with a fault plan, whose figures are the run's ``reference``).
    ``phases``: phases of the run's wall time the caller measured (``reference_run``), beside
    those the run's files and the report itself tell (``phases_s``, :mod:`hil.results.phases`).
    ``not_written``: files of the run the caller could not write (its recordings), said in
    ``not_written`` with any of the report's own.
    """
    t_report = time.monotonic()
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
        # the keys of [design] that differ from [plant]: where the controller's model is not
        # the emulated plant
        "design_keys": list(variant.design_keys),
        "controller_only": controller_only,
    }
    # the complete records, or the rows a killed process left (all but its last 0.25 s)
    control, report["control_complete"] = load_records(run_dir / CONTROL)
    ctl_summary = load_json(summary_path(run_dir / CONTROL))
    truth, report["truth_complete"] = load_records(run_dir / TRUTH)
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
    # the wire's bitrate: the emulator's (the bus file's), as its timing model took it
    wire = load_json(sidecar_path(run_dir / TRUTH)) or {}
    bitrate = float(wire.get("bitrate") or 1e6)
    frames = (
        frames_summary(
            run_dir / FRAMES_LOG,
            variant.control.period_s,
            bitrate,
            run_cycles=report["cycles"],
            wire=wire,  # the emulator's account of the wire, where there is one
        )
        if (run_dir / FRAMES_LOG).exists()
        else None
    )
    per_cycle: list[float] = []
    if frames is None:
        if not controller_only:  # a run of the controller alone may have none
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
            k: recorder.get(k)
            for k in ("frames", "kernel_drops", "sequence_gaps", "complete", "error")
        }
    failures += _drive_events(
        report,
        load_json(run_dir / INCIDENTS),
        variant.control.on_fault,
        scenario.spec.get("recovered_within_s"),
    )
    _fault_plan(report, run_dir, tr, law, plant)
    report["verdicts"] = _window_verdicts(
        verdicts(scenario.spec, report), scenario.spec, report, variant.control.period_s
    )
    report["verdicts"].append(
        _drives_operational(
            report, variant.control.on_fault, scenario.spec.get("recovered_within_s")
        )
    )
    complete = _frames_log_complete(report)
    if complete is not None:
        report["verdicts"].append(complete)
    # targets with nothing to judge them on (a controller alone: no frames log, no bus load)
    judged = {v["target"] for v in report["verdicts"]}
    report["not_judged"] = [k for k in scenario.spec if k not in judged]
    if any(not v["pass"] for v in report["verdicts"]):
        failed = [
            f"{v['target']} ({v['what']}: {_num(v['value'])} > {_num(v['limit'])})"
            + (f": {v['reason']}" if v.get("reason") else "")
            for v in report["verdicts"]
            if not v["pass"]
        ]
        report["spec_failed"] = failed
    report["offline"] = load_json(run_dir / OFFLINE_REPORT)
    reference = _reference(run_dir)
    if reference is not None:
        report["reference"] = reference
    # how the OS scheduled each process (each wrote its own): policy, priority, nice, affinity
    report["processes"] = {
        role: load_json(run_dir / process_file(role))
        for role in ("supervisor", "recorder", "emulator", "controller")
    }
    report["outcome"] = "failed" if failures else "ok"
    report["error"] = "; ".join(failures) if failures else None
    report["plots"] = []
    t_plots, plots_s = time.monotonic(), None
    if plots and control is not None and tr is not None and report["cycles"] > 1:
        try:
            report["plots"] = _plots(
                run_dir, scenario, variant, plant, report, control, truth, per_cycle, tr, law
            )
        except OSError as err:  # a full disk: said in a line, no traceback
            report["plots_error"] = f"{err.strerror or err}: {err.filename or run_dir}"
            log.error("plots not written: %s", report["plots_error"])
        except Exception as err:  # a plot that fails must not cost the run its report
            log.exception("plots failed")
            report["plots_error"] = f"{type(err).__name__}: {err}"
        plots_s = time.monotonic() - t_plots
    report["phases_s"] = run_phases(
        load_json(run_dir / RUN_JSON),
        ctl_summary,
        report_s=time.monotonic() - t_report - (plots_s or 0.0),
        plots_s=plots_s,
        extra=phases,
    )
    if not_written:
        report["not_written"] = "; ".join(not_written)
    try:
        write_json(run_dir / REPORT_JSON, report)
        np.save(run_dir / BUS_LOAD_PER_CYCLE, np.asarray(per_cycle, dtype=float))
        write_markdown(run_dir / REPORT_MD, report)
    except OSError as err:  # a full disk: the caller still has the report to print
        own = f"{err.strerror or err}: {err.filename or run_dir}"
        report["not_written"] = "; ".join([own, *not_written])
        log.error("report not written in full: %s", own)
    return report


#: what the report keeps of the fault-free reference run's report
_REFERENCE_KEYS = (
    "outcome",
    "error",
    "mode",
    "cycles",
    "metrics",
    "deadline_misses",
    "missing_frames",
    "bus_load_pct",
)


def _reference(run_dir: Path) -> dict[str, Any] | None:
    """The fault-free lockstep run beside a run with a fault plan (``RUN_DIR/reference_run``,
    made by ``hil run`` unless ``--no-reference``): its outcome and figures, and its incident
    count; None where there is none."""
    ref = load_json(run_dir / REFERENCE_RUN / REPORT_JSON)
    if not isinstance(ref, dict):
        return None
    out = {k: ref.get(k) for k in _REFERENCE_KEYS}
    out["run_dir"] = REFERENCE_RUN
    incidents = ref.get("incidents")
    out["incidents"] = None if incidents is None else len(incidents)
    return out


def fault_windows(report: Mapping[str, Any]) -> list[tuple[float, float | None, str]]:
    """The fault plan's windows, ``(start s, end s or None: to the end, kind)``, for the plots'
    shading."""
    out = []
    for f in report.get("fault_plan") or []:
        w = f["window"]
        end = None if w.get("duration_s") is None else w["at_s"] + w["duration_s"]
        out.append((float(w["at_s"]), end, str(f["kind"])))
    return out


def _fault_plan(
    report: dict[str, Any],
    run_dir: Path,
    tr: Trace | None,
    law: LawReference | None,
    plant: CoupledPlant,
) -> None:
    """``fault_plan`` (what the emulator applied and observed, :mod:`hil.results.fault_log`,
    each with the master's reaction: the first incident at or after its start on a node it
    targets, any node for a joint) and, per ``load_torque`` fault, ``disturbance``: a record per
    joint the law follows (:func:`hil.results.disturbance.disturbance_metrics`)."""
    entries = load_fault_log(run_dir / FAULT_LOG)
    if entries is None:
        return
    incidents = report.get("incidents") or []
    stalls = {
        s["index"]: s for s in (load_json(run_dir / STALLS) or {}).get("stalls", [])
    }  # what hil run did of the stalls: when it stopped and continued the controller
    report["fault_plan"] = []
    report["disturbance"] = []
    for e in entries:
        at = e["window"]["at_s"]
        nodes = set(e.get("nodes") or [])
        hit = [
            i
            for i in incidents
            if i.get("t_s", 0.0) >= at - 1e-9 and (not nodes or i.get("node") in nodes)
        ]
        if hit:
            first = hit[0]
            reaction: dict[str, Any] = {
                "incident": first.get("cause"),
                "node": first.get("node"),
                "t_s": first.get("t_s"),
                "after_s": round(first.get("t_s", at) - at, 9),
                "text": first.get("text"),
            }
        elif e["window"].get("started_s") is None:
            reaction = {"incident": None, "text": "not reached: the run ended before at_s"}
        else:
            reaction = {"incident": None, "text": "no incident: the run went on"}
        report["fault_plan"].append(
            {
                "kind": e["kind"],
                "target": e["target"],
                "window": e["window"],
                "params": e["params"],
                "seed": e.get("seed"),
                "observed": (
                    {**e["observed"], **_stall_observed(stalls.get(e["index"]))}
                    if e["kind"] == "stall"
                    else e["observed"]
                ),
                "reaction": reaction,
            }
        )
        if e["kind"] == "load_torque" and tr is not None and law is not None:
            report["disturbance"] += _disturbance(e, tr, law, plant)


def _stall_observed(done: dict[str, Any] | None) -> dict[str, Any]:
    """A stall's ``observed.stopped_s`` / ``continued_s``: when ``hil run`` sent SIGSTOP and
    SIGCONT to the controller (s from t = 0), null where it did not."""
    done = done or {}
    return {"stopped_s": done.get("stopped_s"), "continued_s": done.get("continued_s")}


def _disturbance(
    e: dict[str, Any], tr: Trace, law: LawReference, plant: CoupledPlant
) -> list[dict[str, Any]]:
    lr = law.for_cycles(len(tr.t))
    mech = plant.mechanism
    series = lr.series(plant.n) if lr is not None else None
    if lr is None or series is None or lr.reference is None:
        return []
    out = []
    for j in lr.controlled(mech.actuated):
        q = np.where(np.isfinite(tr.q_true[:, j]), tr.q_true[:, j], tr.q_meas[:, j])
        r = series[:, j]
        k = lr.controlled(mech.actuated).index(j)
        final = lr.final
        r0 = lr.initial[k] if lr.initial is not None else (q[0] if len(q) else 0.0)
        step = float(final[k] - r0) if final is not None else 0.0
        out.append(
            {
                "fault": e["index"],
                "joint": mech.joint_names[j],
                "torque_nm": e["params"].get("torque_nm"),
                "at_s": e["window"]["at_s"],
                **disturbance_metrics(tr.t, q, r, at_s=e["window"]["at_s"], step=step),
            }
        )
    return out


def _unrecovered(report: dict[str, Any], within_s: float | None = None) -> list[dict[str, Any]]:
    """The report's incidents without a ``recovered`` entry (or recovered later than
    ``within_s`` after their detection)."""
    after = {r["incident"]: r["after_s"] for r in report.get("recovered") or []}
    return [
        inc
        for i, inc in enumerate(report.get("incidents") or [])
        if i not in after or (within_s is not None and after[i] > within_s * (1 + 1e-12))
    ]


def _drive_events(
    report: dict[str, Any],
    events: dict[str, Any] | None,
    on_fault: str = "stop",
    within_s: float | None = None,
) -> list[str]:
    """``incidents``, ``emcy``, ``node_states``, ``malformed_frames``, ``recovered`` into the
    report (from the controller's ``incidents.json``); the failures they make: any incident, or
    under ``on_fault = "recover"`` an incident not recovered by the end of the run (or not within
    ``within_s``, ``[spec] recovered_within_s``, of its detection)."""
    if events is None:
        report["incidents"] = None  # not known: the drives_operational verdict fails
        report["emcy"], report["node_states"] = [], []
        report["malformed_frames"] = {"count": 0, "first": []}
        return [f"no record of the nodes' states ({INCIDENTS} missing)"]
    incidents = list(events.get("incidents", []))
    report["incidents"] = incidents
    report["emcy"] = list(events.get("emcy", []))
    report["node_states"] = list(events.get("node_states", []))
    report["malformed_frames"] = events.get("malformed_frames", {"count": 0, "first": []})
    report["recovered"] = list(events.get("recovered", []))
    if on_fault == "recover":
        incidents = _unrecovered(report, within_s)
        what = "not recovered" + ("" if within_s is None else f" within {within_s:g} s")
    else:
        what = ""
    if not incidents:
        return []
    first = incidents[0]
    return [
        f"{len(incidents)} incident(s){' ' + what if what else ''}, the first: node "
        f"{first['node']}: {first['cause']}: "
        f"{first['text']} (cycle {first['cycle']}, t = {first['t_s']:.4g} s)"
    ]


def _drives_operational(
    report: dict[str, Any], on_fault: str = "stop", within_s: float | None = None
) -> dict[str, Any]:
    """The verdict of every run: no incident (every node operational, no EMCY, no TPDO missing
    past the tolerance, no reset, no duplicate id). Under ``on_fault = "recover"``: no incident
    that was not recovered by the end of the run, or (with ``[spec] recovered_within_s``) not
    within that many seconds of its detection."""
    incidents = report.get("incidents")
    what = "incidents during the run"
    if incidents is not None and on_fault == "recover":
        incidents = _unrecovered(report, within_s)
        what = "incidents not recovered" + ("" if within_s is None else f" within {within_s} s")
    v: dict[str, Any] = {
        "target": "drives_operational",
        "what": what,
        "limit": 0,
        "value": None if incidents is None else len(incidents),
        "pass": incidents is not None and not incidents and report.get("cycles", 0) > 0,
    }
    if incidents is None:
        v["reason"] = f"{INCIDENTS} missing: the nodes' states are not known"
    elif report.get("cycles", 0) == 0:
        v["reason"] = "no control cycle ran"
    elif incidents:
        v["reason"] = "; ".join(f"node {i['node']}: {i['cause']}" for i in incidents[:5])
    return v


def _frames_log_complete(report: dict[str, Any]) -> dict[str, Any] | None:
    """The verdict of every run with a recorder: its log holds every frame the bus carried (no
    frame dropped by the recorder's socket, no gap in the loopback transport's sequence
    numbers, the recorder finished its log: its summary says ``complete``); None where no
    recorder ran (a controller alone without ``--frames``)."""
    rec = report.get("recorder")
    if not rec:
        return None
    lost = frames_lost(rec.get("kernel_drops"), rec.get("sequence_gaps"))
    finished = rec.get("complete") is not False
    v: dict[str, Any] = {
        "target": "frames_log_complete",
        "what": "frames the recorder lost",
        "limit": 0,
        "value": lost,
        "pass": lost == 0 and finished,
    }
    if not finished:
        v["reason"] = (
            "the recorder did not finish its log ("
            + (rec.get("error") or "killed, or stopped before its end")
            + "): frames after its last flush may be missing"
        )
    elif lost:
        v["reason"] = (
            f"the recorder fell behind the bus and its socket dropped {lost} frames: the frames "
            "log is incomplete (a loaded machine: the recorder gives the CPU back after each "
            "frame in lockstep, runs at SCHED_IDLE in realtime)"
        )
    return v


def _window_verdicts(
    found: list[dict[str, Any]], spec: Mapping[str, Any], report: dict[str, Any], period: float
) -> list[dict[str, Any]]:
    """The verdicts, where a run could not show a target failed with the reason: no cycle
    ran (or no record of the figure), or the run is shorter than the target's window."""
    cycles = report.get("cycles", 0)
    duration = cycles * period
    out = list(found)
    for key in RECORD_TARGETS:
        if key not in spec:
            continue
        mine = [v for v in out if v["target"] == key]
        if not mine:
            reason = "no control cycle ran" if cycles == 0 else "no record of this figure"
            out.append(
                {
                    "target": key,
                    "what": key,
                    "limit": spec[key],
                    "value": None,
                    "pass": False,
                    "reason": reason,
                }
            )
        elif key in WINDOW_TARGETS and duration < spec[key]:
            for v in mine:
                v["pass"] = False
                v["reason"] = (
                    f"the run ({duration:.4g} s) is shorter than the window ({spec[key]:.4g} s)"
                )
    return out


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
        fault_windows=fault_windows(report),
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


def _reference_metric(report: dict[str, Any], rec: dict[str, Any]) -> dict[str, Any] | None:
    ref = report.get("reference") or {}
    for m in ref.get("metrics") or []:
        if m["kind"] == rec["kind"] and m.get("joint") == rec.get("joint"):
            return dict(m)
    return None


def _drives_markdown(report: dict[str, Any]) -> list[str]:
    """The nodes during the run: incidents, EMCYs, state changes, malformed frames."""
    lines = ["## Nodes during the run", ""]
    incidents = report.get("incidents")
    if incidents is None:
        return [*lines, f"Not known ({INCIDENTS} missing).", ""]
    if incidents:
        lines += [
            "| cycle | t (s) | node | cause | code | what |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for i in incidents:
            code = "—" if i.get("code") is None else f"0x{i['code']:04X}"
            lines.append(
                f"| {i['cycle']} | {i['t_s']:.4g} | {i['node']} | {i['cause']} | {code} | "
                f"{i['text']} |"
            )
    else:
        lines.append("No incident: every node stayed operational.")
    lines.append("")
    if report.get("recovered"):
        lines += [
            "Recovered: "
            + "; ".join(
                f"node {r['node']} {r['cause']} at {r['recovered_t_s']:.4g} s "
                f"({r['after_s']:.4g} s after)"
                for r in report["recovered"][:20]
            ),
            "",
        ]
    if report.get("emcy"):
        lines += [
            "EMCY: "
            + "; ".join(
                f"node {e['node']} {e['text']} at {e['t_s']:.4g} s" for e in report["emcy"][:20]
            ),
            "",
        ]
    changes = [
        f"node {c['node']} {c.get('nmt') or c.get('cia402')} at {c['t_s']:.4g} s"
        for c in report.get("node_states", [])
        if c["t_s"] > 0
    ]
    if changes:
        lines += ["State changes: " + "; ".join(changes[:20]), ""]
    bad = report.get("malformed_frames") or {}
    if bad.get("count"):
        lines += [f"Malformed frames (ignored): {bad['count']}.", ""]
    return lines


def _fault_plan_markdown(report: dict[str, Any]) -> list[str]:
    """The fault plan: each fault, what was observed, the reaction; the disturbance figures."""
    plan = report.get("fault_plan")
    if not plan:
        return []
    lines = ["## Fault plan", "", "| kind | target | window | observed | reaction |"]
    lines.append("| --- | --- | --- | --- | --- |")
    for f in plan:
        w = f["window"]
        span = f"{w['at_s']:g} s" + (
            f" + {w['duration_s']:g} s" if w.get("duration_s") is not None else " on"
        )
        emcy = ", ".join(f"0x{e['code']:04X}" for e in f["observed"].get("emcy", [])[:4])
        states = " → ".join(
            s.get("cia402") or s["nmt"] for s in f["observed"].get("states", [])[:5]
        )
        seen = "; ".join(x for x in (f"EMCY {emcy}" if emcy else "", states) if x) or "—"
        lines.append(
            f"| {f['kind']} | {f['target']} | {span} | {seen} | {f['reaction'].get('text')} |"
        )
    lines.append("")
    if report.get("disturbance"):
        lines += [
            "| load | joint | peak deviation (rad) | recovery into ±2 % (s) |",
            "| --- | --- | --- | --- |",
        ]
        for d in report["disturbance"]:
            lines.append(
                f"| {_num(d['torque_nm'])} N·m at {d['at_s']:g} s | {d['joint']} | "
                f"{_num(d['peak_deviation'])} | {_num(d['recovery_time_s'])} |"
            )
        lines.append("")
    return lines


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
            verdict = "pass" if v["pass"] else "**FAIL**"
            if v.get("reason"):
                verdict += f" ({v['reason']})"
            lines.append(
                f"| {v['target']} | {v['what']} | {_num(v['limit'])} | {_num(v['value'])} | "
                f"{verdict} |"
            )
        lines.append("")
    lines += _drives_markdown(report)
    steps = [m for m in report.get("metrics", []) if m["kind"] == "step"]
    has_ref = report.get("reference") is not None
    ref_head = " fault-free (lockstep) |" if has_ref else ""
    ref_rule = " --- |" if has_ref else ""
    if has_ref:
        r = report["reference"]
        lines += [
            "The run with its fault plan beside a fault-free lockstep run of the same scenario "
            f"and variant (`{r['run_dir']}/`): outcome {r.get('outcome')}, "
            f"{r.get('incidents')} incident(s), {r.get('cycles')} cycles.",
            "",
        ]
    if steps:
        lines += [
            "## Step response (bus run beside the offline run)",
            "",
            "| joint | figure | offline |" + ref_head + " over the bus |",
            "| --- | --- | --- |" + ref_rule + " --- |",
        ]
        for m in steps:
            off = _offline_metric(report, m) or {}
            ref = _reference_metric(report, m) or {}
            for key, label in (
                ("overshoot_pct", "overshoot (%)"),
                ("rise_time_s", "rise time 0–100 % (s)"),
                ("rise_time_10_90_s", "rise time 10–90 % (s)"),
                ("settling_time_s", "settling 2 % (s)"),
                ("steady_state_error_pct", "steady-state error (%)"),
            ):
                beside = f" {_num(ref.get(key))} |" if has_ref else ""
                lines.append(
                    f"| {m['joint']} | {label} | {_num(off.get(key))} |{beside} "
                    f"{_num(m.get(key))} |"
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
            "| figure | offline |" + ref_head + " over the bus |",
            "| --- | --- |" + ref_rule + " --- |",
        ]
        for m in found:
            off = _offline_metric(report, m) or {}
            ref = _reference_metric(report, m) or {}
            for key in keys:
                beside = f" {_num(ref.get(key))} |" if has_ref else ""
                lines.append(f"| {key} | {_num(off.get(key))} |{beside} {_num(m.get(key))} |")
        lines.append("")
    lines += _fault_plan_markdown(report)
    if report.get("estimator"):
        lines += [
            "## Velocity estimate (RMS error against the true velocity, rad/s)",
            "",
            "Kalman / finite difference: `ratio` (the offline run's beside it); the filter's "
            "normalised innovation squared: its mean (1 when consistent) and the share inside "
            "its 95 % χ² bounds (95 % when consistent); torque command chatter: RMS of its "
            "step from one cycle to the next (N·m).",
            "",
            "| joint | Kalman | finite difference | ratio | ratio offline | NIS mean "
            "| NIS in bounds (%) | chatter (N·m) | chatter offline (N·m) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        offline = {
            e.get("joint"): e
            for e in (report.get("offline") or {}).get("estimator", [])
            if e.get("variant") == report.get("variant")
        }
        for e in report["estimator"]:
            off = offline.get(e["joint"], {})
            lines.append(
                f"| {e['joint']} | {_num(e['kalman_rms_rad_s'])} | "
                f"{_num(e['finite_difference_rms_rad_s'])} | {_num(e.get('ratio'))} | "
                f"{_num(off.get('ratio'))} | {_num(e.get('nis_mean'))} | "
                f"{_num(e.get('nis_in_bounds_pct'))} | {_num(e.get('chatter_nm'))} | "
                f"{_num(off.get('chatter_nm'))} |"
            )
        if report.get("design_keys"):
            lines += [
                "",
                "The design model (the controller's side) differs from the emulated plant in: "
                + ", ".join(f"`{k}`" for k in report["design_keys"])
                + ".",
            ]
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
        b, log = report["bus_load_pct"], report.get("frames_log") or {}
        lines += [
            f"Modelled bus load at {float(log.get('bitrate') or 1e6) / 1e6:g} Mbit/s "
            f"(by the {log.get('bus_load_source', 'frames log')}'s account): "
            f"mean {b['mean']:.1f} %, busiest cycle {b['max']:.1f} %.",
            "",
        ]
    if report.get("realtime_settings"):
        lines += [f"Realtime settings granted: `{json.dumps(report['realtime_settings'])}`", ""]
    if report.get("phases_s"):
        spent = ", ".join(f"{k.replace('_', '-')} {v:.2f} s" for k, v in report["phases_s"].items())
        lines += [f"Where the wall time went: {spent}.", ""]
    if report.get("plots"):
        lines += ["## Plots", ""]
        for p in report["plots"]:
            lines += [f"### {p['caption']}", "", f"![{p['caption']}]({p['file']})", ""]
    elif report.get("plots_error"):
        lines += [f"No plots: {report['plots_error']}", ""]
    path.write_text("\n".join(lines) + "\n")
