"""``hil emulate [SCENARIO] [--bus ...] [--mode realtime|lockstep]``: the plant emulator process.

Runs until SIGINT or SIGTERM (exit 0). Once every node has sent its boot-up message it writes
``--ready-file`` (JSON: pid, bus, mode, node ids), so a supervisor or a test knows frames may flow;
at the end ``--truth`` (the true states, ``.npz``) and, beside it, ``TRUTH.json`` (cycles, the
modelled wire bits per cycle, the cycles that would not fit their period).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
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
from hil.results.fault_log import fault_log_path
from hil.results.rundir import sidecar_path, write_json_atomic

__all__ = ["register"]

log = logging.getLogger("hil.emulate")

#: = :data:`hil.processes.emulator.SYNC_WATCHDOG_S` (not imported: ``hil --help`` stays light)
SYNC_WATCHDOG_S = 2.0
#: = :data:`hil.processes.emulator.LOST_MASTER_LIMIT_S` (what ``hil run`` asks for)
LOST_MASTER_S = 5.0


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=help_text)
    add_scenario_arguments(p)
    add_bus_config_argument(p)
    p.add_argument("--truth", type=Path, help="write the true states here (.npz) at exit")
    p.add_argument("--ready-file", type=Path, help="touch this file once the nodes are on the bus")
    add_after_argument(p, "the nodes boot (the plant built, its compiled step loaded)")
    add_cpu_argument(p)
    p.add_argument(
        "--process-file",
        type=Path,
        help="write how the OS schedules this process (JSON) here once it serves the bus",
    )
    p.add_argument(
        "--bitrate",
        type=float,
        help="bitrate of the modelled wire (bit/s; default the bus file's, else 1e6)",
    )
    p.add_argument(
        "--no-pipeline",
        action="store_true",
        help="lockstep: integrate each period at its SYNC instead of ahead (same results, slower)",
    )
    p.add_argument(
        "--sync-watchdog",
        type=float,
        default=SYNC_WATCHDOG_S,
        metavar="S",
        help="lockstep: wall seconds without SYNC (a power stage on) before simulated time runs "
        f"by itself so the drives react to the lost master (default {SYNC_WATCHDOG_S})",
    )
    p.add_argument(
        "--lost-master-s",
        type=float,
        default=0.0,
        metavar="S",
        help="lockstep: stopped with a power stage on (the controller died), run simulated time "
        "on for at most S seconds so the drives' reaction to the lost master is emulated and "
        "recorded (default 0: stop at once; hil run asks for "
        f"{LOST_MASTER_S:g})",
    )
    p.add_argument(
        "--faults",
        type=Path,
        metavar="FILE.toml",
        help="a fault plan ([[faults]] tables) applied after the scenario's (docs/faults.md)",
    )
    p.add_argument(
        "--no-faults",
        action="store_true",
        help="apply no fault plan, not even the scenario's own (hil run's fault-free reference "
        "run)",
    )
    p.add_argument(
        "--pace-file",
        type=Path,
        metavar="PATH",
        help="lockstep: wait before a SYNC while the recorder given the same file says it is "
        "behind the bus (hil run does this in lockstep)",
    )
    add_recording_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.core.faults import with_fault_file
    from hil.processes.emulator import Emulator
    from hil.transport.bus import open_bus

    stop, scenario, variant, spec = start_child(args, "emulate")
    bus_config = bus_config_of(args, scenario)
    if args.bitrate is None:
        args.bitrate = bus_config.bitrate
    variant = with_fault_file(variant, args.faults, scenario.name)
    if args.no_faults:  # hil run's fault-free reference run
        variant = dataclasses.replace(variant, faults=())
    if not args.bitrate > 0:
        raise ConfigError(f"--bitrate (={args.bitrate}) must be > 0")
    if not 0 <= args.lost_master_s <= 60:
        raise ConfigError(f"--lost-master-s (={args.lost_master_s}) must be in [0, 60] s")
    if not 0 < args.sync_watchdog < float("inf"):
        raise ConfigError(
            f"--sync-watchdog (={args.sync_watchdog}) must be a number of seconds > 0"
        )
    with open_bus(spec) as bus:
        emu = Emulator(
            variant,
            bus,
            args.mode,
            sync_watchdog_s=args.sync_watchdog,
            poll_us=args.poll_us,
            bus_config=bus_config,
        )
        emu.pipeline = not args.no_pipeline
        ids = emu.ids
        log.info(
            "plant %s on %s (%s): drives %s, encoders %s",
            variant.plant.mechanism,
            spec,
            args.mode,
            list(ids.drives),
            list(ids.encoders),
        )

        def ready() -> None:
            log.info("ready: nodes booted on %s", spec)
            if args.process_file:  # as it serves the bus (realtime: its SCHED_FIFO granted)
                from hil.processes.clock import process_settings

                write_json_atomic(args.process_file, process_settings())
            if args.ready_file:
                info = {
                    "pid": os.getpid(),
                    "bus": str(spec),
                    "mode": args.mode,
                    "drives": list(ids.drives),
                    "encoders": list(ids.encoders),
                    "master": ids.master,
                }
                write_json_atomic(args.ready_file, info)

        if args.truth:
            emu.record_to(args.truth)
        recording = _recording(args, scenario.name, variant, emu)
        if not wait_for_file(args.after, stop):  # stopped before it was let go: nothing ran
            return 0
        if args.pace_file is not None and args.mode == "lockstep":
            from hil.processes.pacing import PaceFlag

            try:  # the recorder created it before it was ready
                emu.pace = PaceFlag(args.pace_file, create=False)
                log.info("paced by the recorder: %s", args.pace_file)
            except OSError as err:
                log.warning("not paced by the recorder: %s", err)
        try:
            emu.run(stop, on_ready=ready)
            if args.lost_master_s > 0:  # a clean stop: the drives' reaction to a lost master
                emu.run_out_lost_master(args.lost_master_s)
        finally:
            loads = emu.bus_loads(args.bitrate)
            late = [k for k, c in enumerate(loads) if not c.fits]
            if late:
                log.warning(
                    "%d cycle(s) would not fit their period on a %.0f bit/s wire (first: %s)",
                    len(late),
                    args.bitrate,
                    late[:5],
                )
            if args.mode == "realtime" and emu.physics_load > 0.5:
                log.warning(
                    "the physics took %.0f %% of real time: too little left to serve the bus on "
                    "time (use --mode lockstep, or a larger plant.max_step)",
                    100 * emu.physics_load,
                )
            log.info(
                "stopped: %d cycles from t = 0, %d truth rows, physics at %.0f %% of real time",
                emu.sync_count,
                len(emu.truth),
                100 * emu.physics_load,
            )
            if emu.paced_syncs:
                log.info(
                    "waited %.3g s for the recorder (behind the bus) before %d SYNCs",
                    emu.paced_s,
                    emu.paced_syncs,
                )
            if args.truth:
                try:
                    emu.write_truth(args.truth)
                except OSError as err:  # a full disk: the rows written as it went stay
                    log.error("truth not written: %s", err)
                    raise HilError(f"truth not written to {args.truth}: {err}") from err
                emu.write_faults(fault_log_path(args.truth))
                sidecar_path(args.truth).write_text(
                    json.dumps(
                        {
                            "cycles": emu.sync_count,
                            "mode": args.mode,
                            "physics_load": emu.physics_load,
                            "recorder_wait_s": emu.paced_s,
                            "recorder_waits": emu.paced_syncs,
                            "bitrate": args.bitrate,
                            "bits": [c.bits for c in loads],
                            "frames": [c.frames for c in loads],
                            "cycles_not_fitting": late,
                        }
                    )
                    + "\n"
                )
            if recording is not None:  # the bus load from the first cycle after t = 0 on
                first = max(0, len(loads) - emu.sync_count)
                recording.close([c.load_pct for c in loads[first:]])
    return 0


class _Recording:
    """The emulator's rerun recording: the truth rows as they come
    (see :mod:`hil.results.rerun_recording`)."""

    def __init__(self, args: argparse.Namespace, scenario: str, variant: Any, emu: Any) -> None:

        from hil.results.rerun_recording import (
            BatchSender,
            TruthLog,
            drive_names,
            open_for_process,
        )

        plant, n = emu.plant, emu.plant.n
        mech = plant.mechanism
        self.rec = open_for_process(args, scenario, variant, mech, emu.x[:n].copy())
        self.log = TruthLog(
            self.rec, mech, drive_names(mech), plant.servo, emu.period, q0=emu.x[:n].copy()
        )
        truth = emu.truth

        def send_new(max_rows: int | None) -> bool:  # rows below its length exist in all columns
            a, end = self.log.sent, len(truth)
            b = end if max_rows is None else min(end, a + max_rows)
            if b > a:
                c = truth.columns(a, b)
                self.log.send(c["q"], c["qd"], c["current"], c["tau"])
            return b < end

        self.sender = BatchSender(send_new)
        if args.viewer:
            self.sender.start()

    def close(self, bus_load_pct: list[float]) -> None:
        from hil.results.rerun_recording import close_recording, flush_recording

        try:
            self.sender.close(lambda: flush_recording(self.rec))
            self.log.send_bus_load(bus_load_pct)
            self.log.finish()
        finally:
            close_recording(self.rec)


def _recording(
    args: argparse.Namespace, scenario: str, variant: Any, emu: Any
) -> _Recording | None:
    if not (args.rrd or args.viewer):
        return None
    return _Recording(args, scenario, variant, emu)
