"""``hil run [SCENARIO] [--mode ...] [--bus ...] [--duration S] [--rate HZ] [--out DIR]``.

The bench's main job: the recorder, the plant emulator and the controller as three OS processes on
one bus, watched by this one; then the report (``report.json``, ``report.md``) beside the offline
run of the same variant, with its plots (``plots/*.png``). The run's rerun recording is a file
per process, each with what it knows (``controller.rrd``, written by the controller;
``emulator.rrd``, written here from the emulator's truth records after the run, by the emulator
itself where it streams to a viewer; ``offline.rrd``, the offline run): ``rerun RUN_DIR/*.rrd``
opens it; ``--viewer`` streams it live to a viewer as well. Exit
status: 0 when the run went well and every target of the scenario's
specification passed, 1 when the run failed, 3 when it ran but a target failed.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.commands._common import add_bus_config_argument, add_scenario_arguments, select_variant
from hil.commands.emulate import LOST_MASTER_S
from hil.core.config import Variant
from hil.core.errors import ConfigError
from hil.core.faults import check_mode, check_targets, with_fault_file
from hil.processes.supervisor import Child
from hil.results.rundir import (
    CONTROL,
    FRAMES_LOG,
    PACE_FILE,
    PROGRESS,
    TRUTH,
    process_file,
    process_log,
    ready_file,
    recording_file,
)

__all__ = ["RunPlan", "register"]


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=__doc__)
    add_scenario_arguments(p)
    add_bus_config_argument(p)
    p.add_argument(
        "--out", type=Path, help="run directory (default: runs/<scenario>-<mode>-<time>)"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="--out may hold an earlier run: its files are removed first (without it, an --out "
        "that is not empty is refused)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="realtime: run even while another realtime run holds this machine (the figures of "
        "both suffer)",
    )
    p.add_argument(
        "--no-offline", action="store_true", help="skip the offline run beside the bus run"
    )
    p.add_argument(
        "--no-offline-cache",
        action="store_true",
        help="run the offline run even where the offline cache holds its results for this "
        "variant and this code (and do not keep them there)",
    )
    p.add_argument(
        "--no-recording", action="store_true", help="write no rerun recording (.rrd files)"
    )
    p.add_argument(
        "--pin",
        choices=("auto", "none"),
        default="auto",
        help="lockstep with polling: auto (default) runs the emulator and the controller on a "
        "CPU each, the two least busy as the run starts (they poll the bus: one moving onto "
        "the other's CPU costs both); none leaves them to the OS (as --poll-us 0 and realtime "
        "do)",
    )
    p.add_argument(
        "--plots",
        choices=("all", "none"),
        default="all",
        help="the report's plots (plots/*.png, linked from report.md): all (default), or none "
        "(hil sweep's points; `hil report RUN_DIR` draws them later)",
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
    p.add_argument(
        "--exact-channel",
        action="store_true",
        help="--bus loopback:NAME: use exactly the channel NAME (without it, a fresh channel "
        "loopback:NAME-<random> per run, so that runs never hear each other); for another tool "
        "that waits on a known channel. Other interfaces are always used as given",
    )
    p.add_argument(
        "--junit",
        type=Path,
        metavar="FILE",
        help="also write the verdicts as JUnit XML here: one testcase per verdict (and a "
        "run_outcome testcase when the run failed), for a CI's test report",
    )
    p.add_argument(
        "--faults",
        type=Path,
        metavar="FILE.toml",
        help="a fault plan ([[faults]] tables), applied after the scenario's own: in the "
        "emulator's nodes, drives and plant, never in the controller (docs/faults.md)",
    )
    p.add_argument(
        "--no-reference",
        action="store_true",
        help="with a fault plan: skip the fault-free lockstep run of the same scenario and "
        "variant that the report sets beside the run (RUN_DIR/reference_run)",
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
    #: the CPUs of the emulator and the controller (None: the OS's choice; :func:`run_cpus`)
    cpus: tuple[int, int] | None = None
    extra_control: list[str] = field(default_factory=list)
    #: the run's rerun recording id (None: no recording): the controller writes its part, the
    #: emulator its own only where it streams to a viewer (:attr:`emulator_records`)
    recording_id: str | None = None
    #: stream the recording live to the viewer at this URL as well
    viewer_url: str | None = None
    #: the bus file both the emulator and the controller read (None: the scenario's [bus])
    bus_config: Path | None = None
    #: ``--faults``: a fault plan for the emulator only (the controller never sees it)
    faults: Path | None = None
    #: the emulator applies no fault plan at all, not even the scenario's (the reference run)
    no_faults: bool = False
    #: ``hil``'s entry point (``hil ARGV...`` in this process), to run a child forked from
    #: this one (:attr:`main`); None: every child a new interpreter
    entry_point: Callable[[Any], int] | None = None

    @property
    def emulator_records(self) -> bool:
        """Whether the emulator writes its own part of the recording: only where it streams it
        to a live viewer. Else ``hil run`` writes ``emulator.rrd`` after the run from the
        emulator's truth records, the same rows
        (:func:`~hil.results.rerun_recording.write_emulator_recording`), and the emulator
        loads no rerun: 0.8 s of its start-up, on the run's critical path (the controller waits
        for its nodes), where the controller loads rerun beside the emulator's start-up."""
        return self.recording_id is not None and self.viewer_url is not None

    def pace_args(self) -> list[str]:
        """Lockstep: ``--pace-file RUN_DIR/.recorder.pace`` for the recorder and the emulator,
        which waits for a recorder behind the bus (:mod:`hil.processes.pacing`)."""
        return ["--pace-file", str(self.out / PACE_FILE)] if self.mode == "lockstep" else []

    def recording_args(self, role: str) -> list[str]:
        """``--rrd RUN_DIR/<role>.rrd --recording-id ID [--viewer URL]``, or nothing (no
        recording; the emulator's without a viewer: :attr:`emulator_records`)."""
        if self.recording_id is None or (role == "emulator" and not self.emulator_records):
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
            "bus_config": None if self.bus_config is None else str(self.bus_config.resolve()),
            "faults": None if self.faults is None else str(Path(self.faults).resolve()),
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
        if self.bus_config is not None:
            args += ["--bus-config", str(self.bus_config.resolve())]
        return args

    @property
    def main(self) -> Callable[[Any], int] | None:
        """How the children may start: in lockstep forked from this process (``hil``'s entry
        point, :class:`Child`'s ``main``), which saves each the imports made here already; in
        realtime always a new interpreter: a forked child's first writes to the pages it shares
        with this process are copy-on-write faults, which must not land in a measured cycle."""
        return self.entry_point if self.mode == "lockstep" else None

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
                # the recorder must not take the CPU from the emulator and the controller: in
                # realtime (they are SCHED_FIFO) it runs at SCHED_IDLE; in lockstep (they poll
                # the bus, the cores are busy) at the normal nice 0, giving the CPU back after
                # each frame: as idle it would starve, and at nice 10 it logged 6,000-7,700
                # frames/s during a 20 s gymnast loop whose bus carried 33,000 (20,000-24,000
                # at nice 0, the loop 3 % slower; three runs each, this 2-core VM), so that a
                # long run filled its socket
                *(("--idle",) if self.mode == "realtime" else ()),
                *self.pace_args(),
                *("--process-file", str(out / process_file("recorder"))),
            ],
            out / process_log("recorder"),
            main=self.main,
            ready_file=out / ready_file("recorder"),
        )
        emulator = Child(
            "emulator",
            [
                *hil,
                "emulate",
                *self.common(),
                *("--truth", str(out / TRUTH), "--ready-file", str(out / ready_file("emulator"))),
                *("--process-file", str(out / process_file("emulator"))),
                # lockstep: a controller that dies leaves the drives' reaction to emulate
                *("--lost-master-s", repr(LOST_MASTER_S)),
                *(("--cpu", str(self.cpus[0])) if self.cpus is not None else ()),
                *("--after", str(out / ready_file("recorder"))),
                *(("--faults", str(self.faults)) if self.faults is not None else ()),
                *(("--no-faults",) if self.no_faults else ()),
                *self.pace_args(),
                *self.recording_args("emulator"),
            ],
            out / process_log("emulator"),
            main=self.main,
            ready_file=out / ready_file("emulator"),
            waits_for=out / ready_file("recorder"),
        )
        controller = Child(
            "controller",
            [
                *hil,
                "control",
                *self.common(),
                *("--out", str(out / CONTROL), "--progress", str(out / PROGRESS)),
                *("--after", str(out / ready_file("emulator"))),
                *("--process-file", str(out / process_file("controller"))),
                *(("--cpu", str(self.cpus[1])) if self.cpus is not None else ()),
                *self.recording_args("controller"),
                *self.extra_control,
            ],
            out / process_log("controller"),
            main=self.main,
            waits_for=out / ready_file("emulator"),
        )
        return recorder, emulator, controller


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from hil.core.config import default_scenario_path
    from hil.processes import offline_cache as cache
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
    from hil.transport.bus import BusSpec, default_bus_spec, run_bus_spec
    from plant_emulator.build import build_plant

    started = time.monotonic()
    from hil.processes.clock import cpu_times

    cpus_before = cpu_times()  # how busy each CPU is from here to the plan (--pin auto)
    scenario, variant = select_variant(args)
    if args.bus_config is not None:  # a bad bus file is named before any process starts
        from hil.commands._common import bus_config_of
        from hil.processes.bus_plan import NodeIds

        mech = build_plant(variant.plant).mechanism
        NodeIds.for_mechanism(
            bus_config_of(args, scenario), mech.joint_names, mech.actuated, mech.passive
        )
    variant = with_fault_file(variant, args.faults, scenario.name)
    wrong_mode = check_mode(variant.faults, args.mode)
    if wrong_mode:  # a stall in lockstep, an overrun in realtime: refused before anything runs
        raise ConfigError("; ".join(wrong_mode))
    asked = BusSpec.parse(args.bus) if args.bus else None
    if args.exact_channel:  # the channel as given (or the default bus itself), not a fresh one
        spec = asked if asked is not None else default_bus_spec()
    else:
        spec = run_bus_spec(asked)
    out = args.out or Path("runs") / f"{scenario.name}-{args.mode}-{time.strftime('%Y%m%d-%H%M%S')}"
    if args.mode == "realtime":  # one realtime run at a time on this machine (exit 2 else)
        from hil.processes.supervisor import realtime_lock

        lock = realtime_lock(str(out), force=args.force)
        if lock is None:
            print(
                "hil run: --force: another realtime run is running on this machine", file=sys.stderr
            )
    _prepare_out(out, overwrite=args.overwrite)
    rid = None
    viewer_url = None
    if not args.no_recording:
        from hil.results.rundir import recording_id  # (rerun itself loads later, where needed)

        rid = recording_id(scenario.name, variant.name, args.mode)
        if args.viewer_url:
            viewer_url = args.viewer_url
        elif args.viewer:
            viewer_url = _spawn_viewer(args.viewer_port)
    # the run's models, built once here and handed down to the offline run, the recording and
    # the report (the bus processes build their own: the emulator its plant, the controller its
    # design model and law)
    plant = build_plant(variant.plant)
    _check_fault_targets(variant, plant)
    t_offline = time.monotonic()
    offline_cache: dict[str, Any] | None = None
    #: the offline run's part of the recording, where it is written while the bus run goes
    record_offline: Callable[[], None] | None = None
    if not args.no_offline:  # the offline run is fault-free (the plan is the emulator's)
        alone = dataclasses.replace(scenario, variants=(dataclasses.replace(variant, faults=()),))
        key = None if args.no_offline_cache else cache.offline_key(alone)
        run = _cached_offline(key, out, plant) if key is not None else None
        if run is None:
            from hil.processes.offline import simulate

            offline, runs = simulate(alone, plants={variant.name: plant})
            write_json(out / OFFLINE_REPORT, offline)
            run = runs[variant.name]
            run.trace.save(out / OFFLINE_TRACE)
            run.reference.save(out / OFFLINE_REFERENCE)
            stored = key is not None and cache.store(key, out)
            offline_cache = {"key": key, "hit": False, "stored": stored}
        else:
            offline_cache = {"key": key, "hit": True, "from": str(cache.cache_dir() / str(key))}
        if rid is not None:
            record_offline = functools.partial(
                _record_offline,
                out / recording_file("offline"),
                scenario.name,
                variant,
                run,
                mode=args.mode,
                rid=rid,
                viewer_url=viewer_url,
            )
            if args.mode == "realtime":  # its processes keep the machine to themselves
                record_offline()
                record_offline = None
    offline_s = time.monotonic() - t_offline if not args.no_offline else None
    plan = RunPlan(
        scenario=scenario.path if args.scenario else default_scenario_path(args.default_scenario),
        variant=variant.name,
        mode=args.mode,
        bus=str(spec),
        out=out,
        duration=args.duration,
        rate=args.rate,
        poll_us=args.poll_us,
        cpus=run_cpus(args, cpus_before),
        recording_id=rid,
        viewer_url=viewer_url,
        bus_config=args.bus_config,
        faults=args.faults,
        entry_point=getattr(args, "hil_main", None),
    )
    sup = Supervisor(
        *plan.children(),
        run_json=out / RUN_JSON,
        described={**plan.describe(), "offline_s": offline_s, "offline_cache": offline_cache},
        progress_file=out / PROGRESS,
        progress=not args.quiet and sys.stderr.isatty(),
        stalls=_stalls(variant, out),
    )
    # beside the run (this process only watches it): the report's modules load (and rerun, for
    # the emulator's recording), so that the report is out sooner after the run ends, and the
    # offline recording is written; in a thread of the lowest priority, which gives way to the
    # run's processes. Not during a polling lockstep loop: its two processes never sleep (they
    # yield the CPU between polls), so no wake-up takes the CPU back from the thread, which then
    # holds it to the scheduler's next tick (milliseconds) whenever they yield to it: a motor
    # step loop ran at 4.8-5.3x real time beside it, at 5.9-8.3x with the thread waiting (four
    # runs each, alternating, this 2-core VM). There it waits for the loop's end, and its work
    # goes beside the children's records and shutdown.
    recording_errors: list[str] = []
    modules = ["hil.results.plots" if args.plots != "none" else "hil.results.report"]
    if rid is not None and not plan.emulator_records:
        modules.append("hil.results.rerun_recording")
    polling = args.mode == "lockstep" and args.poll_us > 0
    beside: dict[str, float] = {}
    warm = threading.Thread(
        target=_meanwhile,
        args=(modules, record_offline, recording_errors),
        kwargs={
            "after": sup.loop_over if polling else None,
            "timeline": beside,
            "hurried": lambda: sup.hurried,
        },
        daemon=True,
    )
    from hil.processes.clock import process_settings
    from hil.results.rundir import write_json_atomic

    write_json_atomic(out / process_file("supervisor"), process_settings())
    # the channel before the processes start: another tool (a logger, a master) can join the bus
    print(f"hil run: bus {spec}, run directory {out}", file=sys.stderr, flush=True)
    # SIGINT (Ctrl-C), SIGTERM and SIGHUP stop the run alike, and the report is still written; a
    # second one kills the children at once (Supervisor.interrupt)
    active = [sup]  # the supervisor a signal goes to: the run's, then the reference run's
    previous = {
        sig: signal.signal(sig, lambda signum, frame: active[-1].interrupt(signum))
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    }
    try:
        # the thread starts once the children are (a child forked beside a thread could
        # inherit a lock it holds)
        sup.run(started=warm.start)
        (out / PACE_FILE).unlink(missing_ok=True)
        if warm.ident is None:  # the children did not all start: the thread's work is still due
            warm.start()
        warm.join()
        _add_to_run_json(out / RUN_JSON, timeline=beside)
        phases = {}
        if variant.faults and not args.no_reference and not sup.signals:
            t_reference = time.monotonic()
            # lockstep, polling: on the run's CPUs, or (a realtime or --poll-us 0 run) two now
            ref_cpus = plan.cpus
            if ref_cpus is None and args.pin == "auto":
                ref_cpus = polling_cpus(cpus_before)
            _reference_run(
                plan, scenario, variant, plant, quiet=args.quiet, active=active, cpus=ref_cpus
            )
            phases["reference_run"] = time.monotonic() - t_reference
        if rid is not None and not plan.emulator_records:
            from hil.results.rerun_recording import write_emulator_recording

            # after the reference run: its processes are forked from here, and none beside the
            # recording's threads
            if any(s.hurried for s in active):  # a second Ctrl-C: `hil report` writes it later
                recording_errors.append("emulator recording: not written (a second signal)")
            else:
                t_recording = time.monotonic()
                error = write_emulator_recording(
                    out, scenario.name, variant, plant, mode=args.mode, rid=rid
                )
                if error is not None:
                    recording_errors.append(error)
                # in run.json, beside offline_s: a phase of the run that `hil report` finds again
                _add_to_run_json(out / RUN_JSON, recording_s=time.monotonic() - t_recording)
        report = build_report(
            out,
            scenario,
            variant,
            plant,
            mode=args.mode,
            bus=str(spec),
            failure=sup.failure,
            exit_codes=sup.exit_codes,
            phases=phases,
            plots=args.plots != "none",
            not_written=recording_errors,  # the recordings hil run writes, said in the report
        )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    report["run_dir"] = str(out)
    if args.junit is not None:
        from hil.results.junit import write_junit

        write_junit(args.junit, report, duration_s=time.monotonic() - started)
    if args.json:
        json.dump(report, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(format_run_summary(report))
    if report.get("not_written"):
        print(
            f"hil run: error: report not written in full: {report['not_written']}", file=sys.stderr
        )
    if report["outcome"] != "ok":
        return 1
    return 3 if report.get("spec_failed") else 0


def run_cpus(
    args: argparse.Namespace, before: dict[int, tuple[int, int]] | None
) -> tuple[int, int] | None:
    """The CPUs of the emulator and the controller (``--pin auto``): in lockstep with polling,
    the two least busy since ``before`` (:func:`~hil.processes.clock.cpu_times`) of those this
    process may run on; None (the OS's choice) with ``--pin none``, ``--poll-us 0`` (the
    processes sleep: a sweep's points run side by side), in realtime, or on fewer than two
    CPUs. Two polling processes on one CPU, or one moving onto the other's, cost a lockstep
    gymnast run's loop 8 % (this 2-core VM, medians of 4 alternating runs)."""
    if args.pin == "none" or args.mode != "lockstep" or args.poll_us <= 0:
        return None
    return polling_cpus(before)


def polling_cpus(before: dict[int, tuple[int, int]] | None) -> tuple[int, int] | None:
    """Two CPUs for a lockstep run's polling emulator and controller: the least busy since
    ``before`` of those this process may run on, but not those another run's polling processes
    hold where two others are left (:func:`~hil.processes.clock.cpus_held`); None on fewer than
    two CPUs or without ``/proc/stat``."""
    from hil.processes.clock import cpu_times, cpus_held, least_busy_cpus

    if not hasattr(os, "sched_getaffinity"):
        return None
    allowed = set(os.sched_getaffinity(0))
    free = allowed - cpus_held()
    after = cpu_times()
    pair = least_busy_cpus(before, after, free if len(free) >= 2 else allowed)
    return None if pair is None else (pair[0], pair[1])


def _stalls(variant: Variant, out: Path) -> Any:
    """The plan's ``stall`` faults as :class:`~hil.processes.supervisor.ControllerStalls` (None
    when it has none): this process stops and continues the controller process at their wall
    times; the controller is never told."""
    from hil.processes.supervisor import ControllerStalls
    from hil.results.rundir import STALLS

    windows = [
        (f.index, f.at_s, float(f.duration_s))
        for f in variant.faults
        if f.kind == "stall" and f.duration_s is not None
    ]
    return ControllerStalls(windows, out / PROGRESS, out / STALLS) if windows else None


def _reference_run(
    plan: RunPlan,
    scenario: Any,
    variant: Variant,
    plant: Any,
    *,
    quiet: bool,
    active: list[Any],
    cpus: tuple[int, int] | None = None,
) -> None:
    """The fault-free lockstep run of the same scenario and variant, into
    ``RUN_DIR/reference_run`` (its own report.json, without plots and without recording): the
    report of the run sets its figures beside this one's (``reference``). Lockstep on the run's
    bus where the run was lockstep, else on a fresh default (virtual) bus: a realtime run's bus
    may be a physical one, where lockstep has no place. It polls (the default ``--poll-us``):
    its emulator and controller on ``cpus`` where given."""
    import dataclasses

    from hil.processes.supervisor import Supervisor
    from hil.results.report import build_report
    from hil.results.rundir import PROGRESS, REFERENCE_RUN, RUN_JSON
    from hil.transport.bus import run_bus_spec

    out = plan.out / REFERENCE_RUN
    out.mkdir(parents=True, exist_ok=True)
    bus = plan.bus if plan.mode == "lockstep" else str(run_bus_spec(None))
    ref = dataclasses.replace(
        plan,
        mode="lockstep",
        bus=bus,
        out=out,
        poll_us=None,
        cpus=cpus,
        faults=None,
        no_faults=True,
        recording_id=None,
        viewer_url=None,
        extra_control=[],
    )
    print(f"hil run: fault-free reference run (lockstep) in {out}", file=sys.stderr, flush=True)
    sup = Supervisor(
        *ref.children(),
        run_json=out / RUN_JSON,
        described=ref.describe(),
        progress_file=out / PROGRESS,
        progress=not quiet and sys.stderr.isatty(),
    )
    active.append(sup)
    sup.run()
    (out / PACE_FILE).unlink(missing_ok=True)
    build_report(
        out,
        scenario,
        dataclasses.replace(variant, faults=()),
        plant,
        mode="lockstep",
        bus=bus,
        failure=sup.failure,
        exit_codes=sup.exit_codes,
        plots=False,
    )


def _check_fault_targets(variant: Variant, plant: Any) -> None:
    """The plan's node ids and joints exist on the plant (ConfigError, exit 2, before any
    process starts)."""
    from hil.processes.bus_plan import NodeIds

    mech = plant.mechanism
    ids = NodeIds.for_plant(len(mech.actuated), len(mech.passive))
    problems = check_targets(
        variant.faults, [*ids.drives, *ids.encoders], mech.joint_names, drive_ids=ids.drives
    )
    if problems:
        raise ConfigError("; ".join(problems))


def _prepare_out(out: Path, *, overwrite: bool) -> None:
    """Create the run directory; one that is not empty is refused (its earlier run's figures
    would pass for this run's), unless ``overwrite``: then the earlier run's files go first.

    Raises
    ------
    ConfigError
        ``out`` is not empty (without ``overwrite``), holds what is not a run's file (with it),
        or is not a directory.
    """
    from hil.core.errors import ConfigError
    from hil.results.rundir import clear_run_dir

    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise ConfigError(
                f"--out {out}: not empty (an earlier run's files would pass for this run's); "
                "give --overwrite to replace that run, or another --out"
            )
        foreign = clear_run_dir(out)
        if foreign:
            raise ConfigError(
                f"--out {out}: not a run directory (it holds {', '.join(foreign[:5])}"
                f"{', ...' if len(foreign) > 5 else ''}); --overwrite clears only a run's files"
            )
    out.mkdir(parents=True, exist_ok=True)


def _add_to_run_json(
    path: Path, *, timeline: dict[str, float] | None = None, **fields: object
) -> None:
    """``fields`` into the run.json the supervisor wrote, and ``timeline``'s events into its
    ``timeline`` (left as it is where it does not read or cannot be written: a full disk)."""
    from hil.results.rundir import load_json, write_json_atomic

    described = load_json(path)
    if isinstance(described, dict):
        if timeline:
            before = described.get("timeline")
            fields["timeline"] = {**(before if isinstance(before, dict) else {}), **timeline}
        with contextlib.suppress(OSError):
            write_json_atomic(path, {**described, **fields})


def _meanwhile(
    modules: Sequence[str],
    record_offline: Callable[[], None] | None,
    errors: list[str],
    *,
    after: threading.Event | None = None,
    timeline: dict[str, float] | None = None,
    hurried: Callable[[], bool] | None = None,
) -> None:
    """What ``hil run`` does beside its processes: once ``after`` is set (where given: the end
    of a polling lockstep loop), load ``modules`` (the report's, rerun's glue), then write the
    offline recording (``record_offline``); at the lowest priority (``nice`` 19 for this thread
    alone: Linux keeps a nice value per thread); not the recording once ``hurried()`` (a
    second signal: the report is wanted at once). When it began goes into ``timeline`` (Unix
    time, ``beside_work``), what fails of the recording to ``errors``, said in the report."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    if after is not None:
        after.wait()
    if timeline is not None:
        timeline["beside_work"] = time.time()
    for module in modules:
        importlib.import_module(module)
    if record_offline is not None and hurried is not None and hurried():
        errors.append("offline recording: not written (a second signal)")
    elif record_offline is not None:
        try:
            record_offline()
        except Exception as err:  # a full disk, a viewer gone: the run's report still comes
            errors.append(f"offline recording: {type(err).__name__}: {err}")


def _cached_offline(key: str, out: Path, plant: Any) -> Any | None:
    """The offline run's files from the offline cache (:mod:`hil.processes.offline_cache`) into
    ``out``, and what the recording needs of them (None: no entry, or one that does not read:
    the offline run runs)."""
    import types

    from hil.processes import offline_cache as cache
    from hil.results.references import LawReference
    from hil.results.rundir import OFFLINE_REFERENCE, OFFLINE_TRACE, load_trace

    if not cache.fetch(key, out):
        return None
    trace = load_trace(out / OFFLINE_TRACE)
    reference = LawReference.load(out / OFFLINE_REFERENCE)
    if trace is None or reference is None:  # an entry cut short (a full disk): run it again
        for name in cache.CACHED_FILES:
            (out / name).unlink(missing_ok=True)
        cache.discard(key)
        return None
    return types.SimpleNamespace(plant=plant, trace=trace, reference=reference)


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
