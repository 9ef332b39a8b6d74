"""The directory of an offline run (``hil simulate --out``): report, traces, recordings, plots."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.core.config import Scenario
from hil.results.references import LawReference
from hil.results.rundir import (
    PLOTS_DIR,
    REPORT_JSON,
    REPORT_MD,
    Trace,
    reference_file,
    trace_file,
    write_json,
)
from plant_emulator.plant import CoupledPlant

__all__ = ["VariantRun", "write_run"]


@dataclass(frozen=True)
class VariantRun:
    """One variant's run, as the writer needs it: the plant it ran on, its trace, and what its
    law followed (None where nothing was recorded)."""

    plant: CoupledPlant
    trace: Trace
    reference: LawReference | None


def write_run(
    out: Path,
    report: dict[str, Any],
    runs: Mapping[str, VariantRun],
    scenario: Scenario | None = None,
    *,
    recording: bool = True,
    plots: bool = True,
) -> None:
    """Write ``report.json`` and per variant its trace ``trace_<variant>.npz`` and what its law
    followed ``reference_<variant>.npz`` into ``out``.

    With the ``scenario`` also: per variant a rerun recording ``<variant>.rrd`` (its own
    recording id) and the plots ``plots/<variant>/*.png``, the variants' step responses side by
    side (``plots/step_response_variants.png``), and ``report.md`` linking them.
    """
    out.mkdir(parents=True, exist_ok=True)
    for name, run in runs.items():
        run.trace.save(out / trace_file(name))
        if run.reference is not None:
            run.reference.save(out / reference_file(name))
    if scenario is not None:
        _outputs(out, report, runs, scenario, recording=recording, plots=plots)
    write_json(out / REPORT_JSON, report)
    if scenario is not None:
        _write_markdown(out / REPORT_MD, report)


def _outputs(
    out: Path,
    report: dict[str, Any],
    runs: Mapping[str, VariantRun],
    scenario: Scenario,
    *,
    recording: bool,
    plots: bool,
) -> None:
    """Recordings and plots of an offline run (``report["recordings"]``, ``report["plots"]``)."""
    if recording:
        report["recordings"] = []
    if plots:
        report["plots"] = []
    for v in scenario.variants:
        if v.name not in runs:
            continue
        tr, plant, law = runs[v.name].trace, runs[v.name].plant, runs[v.name].reference
        if recording:
            from hil.results.rerun_recording import (
                close_recording,
                open_for_variant,
                record_trace,
                recording_id,
            )

            rid = recording_id(scenario.name, v.name, "offline")
            rec = open_for_variant(
                v,
                scenario.name,
                "offline",
                mechanism=plant.mechanism,
                q0=tr.q_true[0] if len(tr.t) else plant.mechanism.home,
                path=out / f"{v.name}.rrd",
                recording=rid,
            )
            try:
                record_trace(rec, v, tr, plant=plant, law=law)
            finally:
                close_recording(rec)
            report["recordings"].append(
                {"variant": v.name, "file": f"{v.name}.rrd", "recording_id": rid}
            )
        if plots:
            from hil.results.plots import RunData, run_plots

            metrics = [m for m in report.get("metrics", []) if m.get("variant") == v.name]
            drawn = run_plots(
                out / PLOTS_DIR / v.name,
                v,
                scenario.spec,
                RunData("offline", tr, metrics=metrics),
                title=f"{scenario.name} / {v.name}: offline run",
                plant=plant,
                law=law,
            )
            report["plots"] += [
                {
                    "variant": v.name,
                    "file": p.path.relative_to(out).as_posix(),
                    "caption": p.caption,
                }
                for p in drawn
            ]
    if plots:
        from hil.results.plots import variants_plot

        both = variants_plot(
            out / PLOTS_DIR,
            scenario.variants,
            {name: r.trace for name, r in runs.items()},
            {name: r.reference for name, r in runs.items() if r.reference is not None},
            scenario.spec,
            title=f"{scenario.name}: step responses of every variant, offline",
            plants={name: r.plant for name, r in runs.items()},
        )
        if both is not None:
            report["plots"].insert(
                0,
                {
                    "variant": None,
                    "file": both.path.relative_to(out).as_posix(),
                    "caption": both.caption,
                },
            )


def _write_markdown(path: Path, report: dict[str, Any]) -> None:
    """``report.md`` of an offline run: the figures as ``hil simulate`` prints them, the plots."""
    from hil.results.summary import format_summary

    lines = [
        f"# {report['scenario']}: offline run",
        "",
        "```text",
        format_summary(report),
        "```",
        "",
    ]
    if report.get("recordings"):
        lines += [
            "Rerun recordings (one per variant): "
            + ", ".join(f"`{r['file']}`" for r in report["recordings"]),
            "",
        ]
    variant = object()
    for p in report.get("plots", []):
        if p["variant"] != variant:
            variant = p["variant"]
            lines += [f"## {'All variants' if variant is None else 'Variant ' + str(variant)}", ""]
        lines += [f"### {p['caption']}", "", f"![{p['caption']}]({p['file']})", ""]
    path.write_text("\n".join(lines) + "\n")
