"""``hil record``: log every frame on a bus to a BLF/ASC file until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import os
import signal
import threading
from pathlib import Path
from typing import Any

from hil.processes.frames_recorder import record
from hil.results.rundir import sidecar_path
from hil.transport.bus import BusSpec, default_bus_spec

__all__ = ["register", "run"]


def register(subparsers: Any, name: str, help_text: str) -> None:
    """Add the ``record`` sub-command."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        name, help=help_text, description=help_text
    )
    parser.add_argument(
        "--bus",
        metavar="INTERFACE:CHANNEL",
        help="bus to record (default: socketcan:vcan0 where it exists, else loopback:hil)",
    )
    parser.add_argument(
        "--out", required=True, type=Path, metavar="FILE", help="log file, .blf or .asc"
    )
    parser.add_argument(
        "--ready-file",
        type=Path,
        metavar="PATH",
        help="written (JSON) once the recorder listens, before frames should flow",
    )
    parser.add_argument(
        "--flush-interval",
        type=float,
        default=0.1,
        metavar="S",
        help="longest time a frame stays in memory before it reaches the file (default 0.1 s)",
    )
    parser.add_argument(
        "--idle",
        action="store_true",
        help="run at SCHED_IDLE (else nice 19) until stopped: the CPU is the bench's first "
        "(frames wait in the kernel's receive buffer, stamped on arrival); the drain at the end "
        "runs at the normal policy",
    )
    parser.add_argument(
        "--nice", type=int, default=0, metavar="N", help="run at this nice value (default 0)"
    )
    parser.add_argument(
        "--receive-buffer",
        type=int,
        metavar="BYTES",
        help="the socket receive buffer to ask for (default 64 MiB; the kernel doubles it): "
        "how far the recorder may fall behind the bus before the kernel drops frames",
    )
    parser.add_argument(
        "--pace-file",
        type=Path,
        metavar="PATH",
        help="say in this file (one byte, mapped) when the recorder is behind the bus, so that "
        "a lockstep emulator given the same file waits for it (hil run does this in lockstep)",
    )
    parser.add_argument(
        "--process-file",
        type=Path,
        metavar="PATH",
        help="write how the OS schedules this process (JSON) here once it runs",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Record until SIGINT/SIGTERM; exit 0 after a clean stop."""
    from hil.processes.clock import idle_priority, normal_priority, process_settings
    from hil.processes.supervisor import arm_orphan_exit, supervised
    from hil.results.rundir import write_json_atomic

    spec = BusSpec.parse(args.bus) if args.bus else default_bus_spec()
    stop = threading.Event()
    if args.nice:
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)
    if args.idle:
        print(f"hil record: scheduled at {idle_priority()}", flush=True)
    if args.process_file:
        write_json_atomic(args.process_file, process_settings())

    def on_signal(signum: int, frame: object) -> None:
        stop.set()
        normal_priority()  # the drain of what is queued must not wait for an idle machine
        arm_orphan_exit()

    # under a supervisor SIGINT stays ignored: the supervisor stops the recorder last
    signals = (signal.SIGTERM,) if supervised() is not None else (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.signal(sig, on_signal) for sig in signals}

    def on_ready() -> None:
        print(f"hil record: ready, listening on {spec}, writing {args.out}", flush=True)

    try:
        summary = record(
            spec,
            args.out,
            stop=stop,
            ready_file=args.ready_file,
            flush_interval=args.flush_interval,
            on_ready=on_ready,
            receive_buffer=args.receive_buffer,
            pace_file=args.pace_file,
        )
    finally:
        stop.set()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(summary.describe(), flush=True)
    print(f"summary: {sidecar_path(args.out)}", flush=True)
    return 0
