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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.commands._common import add_scenario_arguments, select_variant
from hil.processes.supervisor import Child
from hil.results.rundir import (
    CONTROL,
    FRAMES_LOG,
    PROGRESS,
    TRUTH,
    process_log,
    ready_file,
    recording_file,
)

__all__ = ["RunPlan", "register"]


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


@dataclass
class RunPlan:
    """What to run: scenario, variant, mode, bus, overrides, run directory."""

    scenario: Path
    variant: str | None
    mode: str
    bus: str
    out: Path
    duration: float | None = None
    rate: float | None = None
    #: lockstep polling of the emulator and the controller, µs (None: their default)
    poll_us: float | None = None
    extra_control: list[str] = field(default_factory=list)
    #: the run's rerun recording id (None: no recording); each child writes its own .rrd of it
    recording_id: str | None = None
    #: stream the recording live to the viewer at this URL as well
    viewer_url: str | None = None

    def recording_args(self, role: str) -> list[str]:
        """``--rrd RUN_DIR/<role>.rrd --recording-id ID [--viewer URL]``, or nothing."""
        if self.recording_id is None:
            return []
        args = ["--rrd", str(self.out / recording_file(role)), "--recording-id", self.recording_id]
        return args + (["--viewer", self.viewer_url] if self.viewer_url else [])

    def describe(self) -> dict[str, object]:
        """What ``hil report`` needs to rebuild the report from the run directory (run.json)."""
        return {
            "scenario_path": str(Path(self.scenario).resolve()),
            "scenario_path_given": str(self.scenario),
            "variant": self.variant,
            "mode": self.mode,
            "bus": self.bus,
            "duration_s": self.duration,
            "rate_hz": self.rate,
            "recording_id": self.recording_id,
        }

    def common(self) -> list[str]:
        args = [str(self.scenario), "--bus", self.bus, "--mode", self.mode]
        if self.variant:
            args += ["--variant", self.variant]
        if self.duration is not None:
            args += ["--duration", repr(self.duration)]
        if self.rate is not None:
            args += ["--rate", repr(self.rate)]
        if self.poll_us is not None:
            args += ["--poll-us", repr(self.poll_us)]
        return args

    def children(self) -> tuple[Child, Child, Child]:
        """The recorder, the emulator and the controller: ``hil record``, ``hil emulate`` and
        ``hil control`` on the plan's bus, writing into the run directory (its names:
        :mod:`hil.results.rundir`)."""
        out = self.out
        hil = [sys.executable, "-m", "hil"]
        recorder = Child(
            "recorder",
            [
                *hil,
                "record",
                *("--bus", self.bus, "--out", str(out / FRAMES_LOG)),
                *("--ready-file", str(out / ready_file("recorder"))),
            ],
            out / process_log("recorder"),
            nice=10,  # the recorder must not take the CPU from the emulator and the controller
            ready_file=out / ready_file("recorder"),
        )
        emulator = Child(
            "emulator",
            [
                *hil,
                "emulate",
                *self.common(),
                *("--truth", str(out / TRUTH), "--ready-file", str(out / ready_file("emulator"))),
                *self.recording_args("emulator"),
            ],
            out / process_log("emulator"),
            ready_file=out / ready_file("emulator"),
        )
        controller = Child(
            "controller",
            [
                *hil,
                "control",
                *self.common(),
                *("--out", str(out / CONTROL), "--progress", str(out / PROGRESS)),
                *self.recording_args("controller"),
                *self.extra_control,
            ],
            out / process_log("controller"),
        )
        return recorder, emulator, controller


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from hil.core.config import default_scenario_path
    from hil.processes.offline import simulate
    from hil.processes.supervisor import Supervisor
    from hil.results.report import build_report
    from hil.results.rundir import (
        OFFLINE_REFERENCE,
        OFFLINE_REPORT,
        OFFLINE_TRACE,
        RUN_JSON,
        write_json,
    )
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
                out / recording_file("offline"),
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
    sup = Supervisor(
        *plan.children(),
        run_json=out / RUN_JSON,
        described=plan.describe(),
        progress_file=out / PROGRESS,
        progress=not args.quiet and sys.stderr.isatty(),
    )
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
