"""``hil report RUN_DIR [--scenario PATH]``: rebuild a run's report and plots from its files.

A bus run's directory (``hil run``, or ``hil control --run-dir`` for the controller alone: no
truth, no frames log) describes itself in ``run.json`` (scenario path, variant,
mode, bus, the ``--duration``/``--rate`` overrides, the supervisor's outcome); ``report.json``,
``report.md``, ``bus_load_per_cycle.npy`` and ``plots/`` are rebuilt from ``control.npz``,
``control.json``, ``truth.npz``, ``frames.blf``, ``offline.json`` and ``offline_trace.npz``; a
missing ``emulator.rrd`` of a run that recorded (a ``hil run`` killed before it wrote it) is
written from the emulator's truth records.
An offline run's directory (``hil simulate``) is rebuilt from its ``report.json`` and
``trace_<variant>.npz`` files: the figures are computed again from the traces, and the plots
drawn again (the recordings are left as they are). The scenario file must still be where the
run found it, or be given with ``--scenario``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from hil.results.rundir import REPORT_JSON, RUN_JSON, recording_file

__all__ = ["rebuild", "register"]


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=__doc__)
    p.add_argument("run_dir", type=Path, help="the run directory (of hil run or hil simulate)")
    p.add_argument("--scenario", type=Path, help="the scenario file, if it has moved")
    p.add_argument("--json", action="store_true", help="print the rebuilt report.json on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    report = rebuild(args.run_dir, scenario_path=args.scenario)
    if args.json:
        json.dump(report, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        files = ", ".join(p["file"] for p in report.get("plots", []))
        print(
            f"{args.run_dir / 'report.md'}: rebuilt ({len(report.get('plots', []))} plots: {files})"
        )
    return 0


def _read_json(path: Path) -> dict[str, Any] | None:
    from hil.core.errors import ConfigError

    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path}: cannot be read: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: not a JSON object")
    return data


def rebuild(run_dir: Path, *, scenario_path: Path | None = None) -> dict[str, Any]:
    """Rebuild the report (and plots) of the run in ``run_dir``; returns the report object."""
    from hil.core.errors import ConfigError

    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir}: no such run directory")
    described = _read_json(run_dir / RUN_JSON)
    if described is not None:
        return _rebuild_bus_run(run_dir, described, scenario_path)
    old = _read_json(run_dir / REPORT_JSON)
    if old is not None and old.get("mode") == "offline":
        return _rebuild_offline(run_dir, old, scenario_path)
    raise ConfigError(
        f"{run_dir}: neither run.json (a hil run directory) nor an offline report.json "
        "(a hil simulate directory)"
    )


def _scenario(path: Any, override: Path | None, where: Path) -> Any:
    from hil.core.config import load_scenario
    from hil.core.errors import ConfigError

    if override is not None:
        return load_scenario(override)
    if not path:
        raise ConfigError(f"{where}: names no scenario file (scenario_path); give --scenario")
    return load_scenario(Path(path))


def _rebuild_bus_run(
    run_dir: Path, described: dict[str, Any], scenario_path: Path | None
) -> dict[str, Any]:
    from hil.core.errors import ConfigError
    from hil.results.report import build_report
    from plant_emulator.build import build_plant

    path = described.get("scenario_path")
    given = described.get("scenario_path_given")
    if given and path and Path(given).exists() and Path(given).resolve() == Path(path):
        path = given  # as the run named it: the rebuilt report.json says the same
    scenario = _scenario(path, scenario_path, run_dir / RUN_JSON)
    names = [v.name for v in scenario.variants]
    if described.get("variant") not in names:
        raise ConfigError(
            f"{run_dir / 'run.json'}: variant {described.get('variant')!r} is not in "
            f"{scenario.path} ({', '.join(names)})"
        )
    variant = scenario.variants[names.index(described["variant"])]
    control = variant.control
    if described.get("duration_s") is not None:
        control = dataclasses.replace(control, duration_s=float(described["duration_s"]))
    if described.get("rate_hz") is not None:
        control = dataclasses.replace(control, rate_hz=float(described["rate_hz"]))
    variant = dataclasses.replace(variant, control=control)
    plant = build_plant(variant.plant)  # the model of the run, built once, handed down
    mode = str(described.get("mode", "lockstep"))
    not_written = []
    rid = described.get("recording_id")
    if rid and not (run_dir / recording_file("emulator")).exists():
        # a hil run that was killed before it wrote the emulator's part: from its truth now
        from hil.results.rerun_recording import write_emulator_recording

        error = write_emulator_recording(run_dir, scenario.name, variant, plant, mode=mode, rid=rid)
        if error is not None:
            not_written.append(error)
    report = build_report(
        run_dir,
        scenario,
        variant,
        plant,
        mode=mode,
        bus=str(described.get("bus", "")),
        failure=described.get("failure"),
        exit_codes=described.get("exit_codes") or {},
        controller_only=bool(described.get("controller_only")),
        not_written=not_written,
    )
    report["run_dir"] = str(run_dir)
    return report


def _rebuild_offline(
    run_dir: Path, old: dict[str, Any], scenario_path: Path | None
) -> dict[str, Any]:
    from hil.core.errors import ConfigError
    from hil.results.figures import figures
    from hil.results.offline_report import VariantRun, write_run
    from hil.results.references import LawReference
    from hil.results.rundir import SCHEMA_VERSION, load_trace, reference_file, trace_file
    from plant_emulator.build import build_plant

    scenario = _scenario(old.get("scenario_path"), scenario_path, run_dir / REPORT_JSON)
    metrics: list[dict[str, Any]] = []
    estimator: list[dict[str, Any]] = []
    runs = {}
    for v in scenario.variants:
        tr = load_trace(run_dir / trace_file(v.name))
        if tr is None:
            continue
        plant = build_plant(v.plant)  # the variant's model, built once, handed down
        law = LawReference.load(run_dir / reference_file(v.name))
        if law is None:
            raise ConfigError(
                f"{run_dir / reference_file(v.name)}: missing or unreadable: nothing records "
                f"what variant {v.name!r}'s law followed (a run directory written before "
                "references were recorded with the run? run it again)"
            )
        runs[v.name] = VariantRun(plant, tr, law)
        m, e = figures(v, tr, plant, law)
        metrics += m
        estimator += e
    report = {
        **old,
        "schema_version": SCHEMA_VERSION,
        "scenario": scenario.name,
        "scenario_path": str(scenario.path),
        "metrics": metrics,
        "estimator": estimator,
        "run_dir": str(run_dir),
    }
    write_run(run_dir, report, runs, scenario, recording=False)
    return report
