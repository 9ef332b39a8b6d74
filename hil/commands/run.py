"""``hil run [SCENARIO] [--mode ...] [--bus ...] [--duration S] [--rate HZ] [--out DIR]``.

The bench's main job: the recorder, the plant emulator and the controller as three OS processes on
one bus, watched by this one; then the report (``report.json``, ``report.md``) beside the offline
run of the same variant, with its plots (``plots/*.png``). Each process writes its part of the
run's rerun recording (``emulator.rrd``, ``controller.rrd``, and ``offline.rrd`` for the offline
run): ``rerun RUN_DIR/*.rrd`` opens it; ``--viewer`` streams it live to a viewer as well. Exit
status: 0 when the run went well and every target of the scenario's
specification passed, 1 when the run failed, 3 when it ran but a target failed.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

from hil.commands._common import add_scenario_arguments, select_variant

__all__ = ["register"]


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=__doc__)
    add_scenario_arguments(p)
    p.add_argument(
        "--out", type=Path, help="run directory (default: runs/<scenario>-<mode>-<time>)"
    )
    p.add_argument(
        "--no-offline", action="store_true", help="skip the offline run beside the bus run"
    )
    p.add_argument(
        "--no-recording", action="store_true", help="write no rerun recording (.rrd files)"
    )
    p.add_argument(
        "--viewer",
        action="store_true",
        help="spawn a rerun viewer (or use the one on --viewer-port) and stream the run live",
    )
    p.add_argument(
        "--viewer-port",
        type=int,
        default=9876,
        help="port of the viewer on 127.0.0.1 (default: 9876, rerun's own)",
    )
    p.add_argument(
        "--viewer-url",
        help="stream live to this already running viewer or rerun server instead "
        "(rerun+http://127.0.0.1:PORT/proxy); no viewer is spawned",
    )
    p.add_argument("--json", action="store_true", help="print report.json on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from hil.core.config import default_scenario_path
    from hil.processes.offline import simulate
    from hil.processes.supervisor import RunPlan, Supervisor
    from hil.results.report import build_report
    from hil.results.rundir import OFFLINE_REFERENCE, OFFLINE_REPORT, OFFLINE_TRACE, write_json
    from hil.results.summary import format_run_summary
    from hil.transport.bus import BusSpec, run_bus_spec
    from plant_emulator.build import build_plant

    scenario, variant = select_variant(args)
    spec = run_bus_spec(BusSpec.parse(args.bus) if args.bus else None)
    out = args.out or Path("runs") / f"{scenario.name}-{args.mode}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    rid = None
    viewer_url = None
    if not args.no_recording:
        from hil.results.rerun_recording import recording_id

        rid = recording_id(scenario.name, variant.name, args.mode)
        if args.viewer_url:
            viewer_url = args.viewer_url
        elif args.viewer:
            viewer_url = _spawn_viewer(args.viewer_port)
    # the run's models, built once here and handed down to the offline run, the recording and
    # the report (the bus processes build their own: the emulator its plant, the controller its
    # design model and law)
    plant = build_plant(variant.plant)
    if not args.no_offline:
        offline, runs = simulate(
            dataclasses.replace(scenario, variants=(variant,)), plants={variant.name: plant}
        )
        write_json(out / OFFLINE_REPORT, offline)
        run = runs[variant.name]
        run.trace.save(out / OFFLINE_TRACE)
        run.reference.save(out / OFFLINE_REFERENCE)
        if rid is not None:
            _record_offline(
                out / "offline.rrd",
                scenario.name,
                variant,
                run,
                mode=args.mode,
                rid=rid,
                viewer_url=viewer_url,
            )
    plan = RunPlan(
        scenario=scenario.path if args.scenario else default_scenario_path(args.default_scenario),
        variant=variant.name,
        mode=args.mode,
        bus=str(spec),
        out=out,
        duration=args.duration,
        rate=args.rate,
        poll_us=args.poll_us,
        recording_id=rid,
        viewer_url=viewer_url,
    )
    sup = Supervisor(plan, progress=not args.quiet and sys.stderr.isatty())
    # the report's plotting modules load while the run goes (this process only watches it), so
    # that the report is out sooner after the run ends
    warm = threading.Thread(
        target=importlib.import_module, args=("hil.results.plots",), daemon=True
    )
    warm.start()
    sup.run()
    warm.join()
    report = build_report(
        out,
        scenario,
        variant,
        plant,
        mode=args.mode,
        bus=str(spec),
        failure=sup.failure,
        exit_codes=sup.exit_codes,
    )
    report["run_dir"] = str(out)
    if args.json:
        json.dump(report, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(format_run_summary(report))
    if report["outcome"] != "ok":
        return 1
    return 3 if report.get("spec_failed") else 0


def _record_offline(
    path: Path,
    scenario: str,
    variant: Any,
    run: Any,
    *,
    mode: str,
    rid: str,
    viewer_url: str | None,
) -> None:
    """The offline run's part of the run's recording, under ``/offline`` (not drawn)."""
    from hil.results.rerun_recording import close_recording, open_for_variant, record_trace
    from plant_emulator.build import initial_state

    rec = open_for_variant(
        variant,
        scenario,
        mode,
        mechanism=run.plant.mechanism,
        q0=initial_state(run.plant, variant.plant)[: run.plant.n],
        path=path,
        recording=rid,
        viewer_url=viewer_url,
    )
    try:
        record_trace(
            rec,
            variant,
            run.trace,
            plant=run.plant,
            law=run.reference,
            prefix="offline/",
            draw=False,
        )
    finally:
        close_recording(rec)


def _spawn_viewer(port: int) -> str:
    """Start a rerun viewer listening on 127.0.0.1:``port`` (unless one listens there already)
    and return its URL. The viewer is the user's window: it outlives the run."""
    from hil.results.rerun_recording import start_rerun, viewer_listening

    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if not viewer_listening(url):
        start_rerun(port)
    return url
