"""``hil control [SCENARIO] [--bus ...]``: the controller process (CANopen master, SYNC).

Before anything is configured it compares the nodes on the bus with the scenario
(:mod:`hil.processes.drive_check`); a mismatch refuses the run (exit 1). ``--check`` runs that
comparison alone (a dry run: no power stage enabled) and prints it as a table of found / expected
/ will write: exit 0 when everything matches, 1 with every mismatch listed. ``lockstep`` is
refused on a bus that is not virtual (:func:`virtual_bus`) unless ``--force-lockstep``: against
physical drives it would send the next SYNC as soon as the TPDOs return.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from hil.commands._common import (
    add_after_argument,
    add_bus_config_argument,
    add_cpu_argument,
    add_recording_arguments,
    add_scenario_arguments,
    bus_config_of,
    start_child,
    wait_for_file,
)
from hil.core.errors import ConfigError, HilError

__all__ = ["register"]

log = logging.getLogger("hil.control")


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=help_text)
    add_scenario_arguments(p)
    add_bus_config_argument(p)
    p.add_argument(
        "--out",
        type=Path,
        help="write the per-cycle records here (.npz, .json beside, incidents.json in its folder)",
    )
    p.add_argument(
        "--run-dir",
        type=Path,
        metavar="DIR",
        help="write a run directory of the controller alone (run.json, its records, incidents, "
        "process file) that hil report turns into a report; hil run keeps its own --out",
    )
    p.add_argument(
        "--frames",
        action="store_true",
        help="with --run-dir: record every frame on the bus into DIR/frames.blf as well (a "
        "recorder thread in this process: it costs the loop CPU; timing figures want hil run)",
    )
    p.add_argument("--progress", type=Path, help="keep 'cycles_done cycles_planned' in this file")
    add_after_argument(p, "its first frame (the design model built)")
    add_cpu_argument(p)
    p.add_argument(
        "--process-file",
        type=Path,
        help="write how the OS schedules this process (JSON) here at the first control cycle",
    )
    p.add_argument(
        "--no-delay-compensation",
        action="store_true",
        help="hand the law the positions as measured (no prediction over the PDO delay)",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="dry run: find the nodes, compare them with the scenario, print found / expected / "
        "will write, exit 0 when all match, 1 otherwise; no power stage is enabled",
    )
    p.add_argument(
        "--force-lockstep",
        action="store_true",
        help="run lockstep on a bus that is not virtual (physical drives run on the wall clock)",
    )
    p.add_argument(
        "--sdo-timeout",
        type=float,
        metavar="S",
        help="wait this long for each SDO answer (s; default canopen's 0.3)",
    )
    add_recording_arguments(p)
    p.set_defaults(func=run)


#: python-can interfaces that are virtual whatever their channel
VIRTUAL_INTERFACES = frozenset({"loopback", "virtual", "udp_multicast"})
#: SocketCAN link kinds that are virtual
VIRTUAL_LINK_KINDS = frozenset({"vcan", "vxcan"})


def virtual_bus(interface: str, channel: str) -> bool:
    """Whether a bus is virtual (no physical drive can be on it): the loopback transport,
    python-can's ``virtual`` and ``udp_multicast``, or a SocketCAN link of kind vcan / vxcan
    (``ip -details -json link show``)."""
    if interface in VIRTUAL_INTERFACES:
        return True
    if interface != "socketcan":
        return False
    import json
    import subprocess

    link = Path("/sys/class/net") / channel
    if not link.exists():
        return False  # no such link here: nothing says it is virtual
    try:
        out = subprocess.run(
            ["ip", "-details", "-json", "link", "show", "dev", channel],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout
        links = json.loads(out)
    except (OSError, subprocess.SubprocessError, ValueError):
        # no iproute2: a physical adapter has a device behind its link, a vcan none
        return not (link / "device").exists()
    kinds = {entry.get("linkinfo", {}).get("info_kind") for entry in links}
    return bool(kinds) and kinds <= VIRTUAL_LINK_KINDS


def run(args: argparse.Namespace) -> int:
    stop, scenario, variant, spec = start_child(args, "control")
    lockstep = args.mode == "lockstep" and not args.force_lockstep and not args.check
    if lockstep and not virtual_bus(spec.interface, spec.channel):
        raise ConfigError(
            f"--mode lockstep on {spec}, which is not a virtual bus: physical drives run on "
            "the wall clock (use --mode realtime, or --force-lockstep)"
        )
    if args.sdo_timeout is not None and not 0 < args.sdo_timeout <= 60:
        raise ConfigError(f"--sdo-timeout (={args.sdo_timeout}) must be in (0, 60] s")
    if args.frames and args.run_dir is None:
        raise ConfigError("--frames records into the run directory: give --run-dir")
    described = _run_dir(args, scenario, variant, spec) if args.run_dir else None
    recorder = _FramesThread(spec, args.run_dir) if args.frames else None
    try:
        return _control(args, stop, scenario, variant, spec, described)
    finally:
        if recorder is not None:
            recorder.close()


class _FramesThread:
    """``--frames``: :func:`hil.processes.frames_recorder.record` in a thread of this process,
    on a bus connection of its own, into the run directory's frames log; started (and its bus
    open) before the controller's first frame."""

    def __init__(self, spec: Any, run_dir: Path) -> None:
        import threading

        from hil.processes.frames_recorder import record
        from hil.results.rundir import FRAMES_LOG

        self.stop = threading.Event()
        ready = threading.Event()
        self.error: BaseException | None = None

        def main() -> None:
            try:
                record(spec, run_dir / FRAMES_LOG, stop=self.stop, on_ready=ready.set)
            except BaseException as err:  # said at close, the run goes on without it
                self.error = err
                ready.set()

        self.thread = threading.Thread(target=main, name="frames-recorder", daemon=True)
        self.thread.start()
        ready.wait(10.0)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10.0)
        if self.error is not None:
            log.error("frames log: %s: %s", type(self.error).__name__, self.error)


def _control(
    args: argparse.Namespace,
    stop: Any,
    scenario: Any,
    variant: Any,
    spec: Any,
    described: dict[str, Any] | None,
) -> int:
    from hil.processes.bus_plan import NodeIds
    from hil.processes.controller import ControllerProcess
    from hil.results.rundir import INCIDENTS
    from hil.transport.bus import open_bus
    from plant_emulator.build import build_plant

    design = build_plant(variant.design_plant)  # the design model, built once, handed down
    mech = design.mechanism
    bus_config = bus_config_of(args, scenario)
    ids = NodeIds.for_mechanism(bus_config, mech.joint_names, mech.actuated, mech.passive)
    status = 0
    if args.rrd or args.viewer:  # rerun loads (0.4 s) while the nodes start, not after
        import hil.results.rerun_recording  # noqa: F401
    if not wait_for_file(args.after, stop):  # stopped before it was let go: nothing ran
        return 0
    with open_bus(spec) as bus:
        proc = ControllerProcess(
            variant,
            bus,
            args.mode,
            ids,
            design=design,
            poll_us=args.poll_us,
            compensate_delay=not args.no_delay_compensation,
            progress=args.progress,
            # the watch's events beside the records, written as they happen
            events=args.out.with_name(INCIDENTS) if args.out else None,
            sdo_timeout_s=args.sdo_timeout,
            bus_config=bus_config,
        )
        if args.check:
            return _check(proc)
        if args.out:
            proc.record_to(args.out)
        proc.process_file = args.process_file
        recording = (
            _Recording(args, scenario.name, variant, proc) if args.rrd or args.viewer else None
        )
        try:
            proc.run(stop)
        except Exception as err:  # recorded in the summary; the exit status says it failed
            log.error("stopped by %s: %s", type(err).__name__, err)
            proc.error = proc.error or f"{type(err).__name__}: {err}"
            status = 1
        finally:
            if args.out:
                try:
                    proc.write(args.out)
                except OSError as err:  # a full disk: the rows written as it went stay
                    log.error("records not written: %s", err)
                    status = 1
            if recording is not None:
                recording.close()
    log.info("%d cycles, %s", proc.cycles_done, "ok" if status == 0 else f"failed: {proc.error}")
    if described is not None:
        from hil.results.rundir import RUN_JSON, write_json_atomic

        write_json_atomic(
            args.run_dir / RUN_JSON,
            {**described, "failure": proc.error, "exit_codes": {"controller": status}},
        )
    return status


def _run_dir(args: argparse.Namespace, scenario: Any, variant: Any, spec: Any) -> dict[str, Any]:
    """``--run-dir DIR``: the directory made, the records, the incidents and the process file
    pointed into it, and ``run.json`` written with what runs (rewritten at the end with the
    outcome); returns what it describes."""
    from hil.results.rundir import CONTROL, RUN_JSON, process_file, write_json_atomic

    run_dir: Path = args.run_dir
    if args.check:
        raise ConfigError("--run-dir and --check: the dry run writes no run directory")
    if args.out is not None:
        raise ConfigError("--run-dir and --out: give one (--run-dir writes DIR/control.npz)")
    if run_dir.exists() and any(run_dir.iterdir()):
        raise ConfigError(f"--run-dir {run_dir}: not empty (a run directory of its own)")
    run_dir.mkdir(parents=True, exist_ok=True)
    args.out = run_dir / CONTROL
    if args.process_file is None:
        args.process_file = run_dir / process_file("controller")
    described: dict[str, Any] = {
        "scenario_path": str(Path(scenario.path).resolve()),
        "scenario_path_given": str(scenario.path),
        "variant": variant.name,
        "mode": args.mode,
        "bus": str(spec),
        "duration_s": args.duration,
        "rate_hz": args.rate,
        "recording_id": None,
        "bus_config": None if args.bus_config is None else str(args.bus_config.resolve()),
        # the controller alone: no emulator (no truth); a frames log with --frames only
        "controller_only": True,
        "frames": bool(args.frames),
    }
    write_json_atomic(run_dir / RUN_JSON, described)
    return described


def _check(proc: Any) -> int:
    """The dry run: the comparison's table on stdout; 0 when everything matches, else 1."""
    from hil.processes.drive_check import format_table, mismatches

    try:
        rows = proc.check()
    except HilError as err:
        log.error("check: %s", err)
        return 1
    print(format_table(rows))
    bad = mismatches(rows)
    absent = [r for r in rows if r.status == "absent"]
    for r in absent:
        print(f"absent, taken from the scenario: {r}")
    if bad:
        print(f"{len(bad)} mismatch(es):")
        for r in bad:
            print(f"  - {r}")
        return 1
    print(f"ok: {len({r.node for r in rows if r.node is not None})} node(s) match the scenario")
    return 0


class _Recording:
    """The controller's rerun recording: its records as they come
    (see :mod:`hil.results.rerun_recording`)."""

    def __init__(self, args: argparse.Namespace, scenario: str, variant: Any, proc: Any) -> None:
        import numpy as np

        from hil.results.references import LawReference
        from hil.results.rerun_recording import (
            TIMING,
            BatchSender,
            ControllerLog,
            drive_names,
            open_for_process,
        )
        from plant_emulator.build import initial_state

        design = proc.design
        mech = design.mechanism
        q0 = initial_state(design, variant.plant)[: design.n]
        self.rec = open_for_process(args, scenario, variant, mech, q0)
        r = proc.records
        self.log: ControllerLog | None = None

        def send_new(max_rows: int | None) -> bool:  # rows below its length exist in all columns
            end = len(r)
            if self.log is None:
                if end == 0 or proc.controller is None:
                    return False
                tip_path = LawReference.of(proc.controller, np.zeros(0)).tip_path
                self.log = ControllerLog(
                    self.rec, mech.joint_names, drive_names(mech), proc.period, tip_path=tip_path
                )
            a = self.log.sent
            b = end if max_rows is None else min(end, a + max_rows)
            if b <= a:
                return False
            c = r.columns(a, b)
            timing = {name: c[name] for name in TIMING}
            timing["deadline_miss"] = c["deadline_miss"].astype(float)
            timing["missing_frames"] = c["missing"].astype(float)
            self.log.send(
                c["position"],
                c["velocity"],
                c["velocity_fd"],
                c["torque_cmd"],
                c["torque_meas"],
                statusword=c["statusword"],
                timing=timing,
                law=LawReference.of(proc.controller, np.arange(a, b) * proc.period, tip_path=False),
            )
            return b < end

        self.sender = BatchSender(send_new)
        if args.viewer:
            self.sender.start()

    def close(self) -> None:
        from hil.results.rerun_recording import close_recording, flush_recording

        try:
            self.sender.close(lambda: flush_recording(self.rec))
        finally:
            close_recording(self.rec)
