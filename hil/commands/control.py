"""``hil control [SCENARIO] [--bus ...]``: the controller process (CANopen master, SYNC)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from hil.commands._common import add_recording_arguments, add_scenario_arguments, start_child

__all__ = ["register"]

log = logging.getLogger("hil.control")


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=help_text)
    add_scenario_arguments(p)
    p.add_argument(
        "--out", type=Path, help="write the per-cycle records here (.npz, and .json beside)"
    )
    p.add_argument("--progress", type=Path, help="keep 'cycles_done cycles_planned' in this file")
    p.add_argument(
        "--no-delay-compensation",
        action="store_true",
        help="hand the law the positions as measured (no prediction over the PDO delay)",
    )
    add_recording_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.processes.bus_plan import NodeIds
    from hil.processes.controller import ControllerProcess
    from hil.transport.bus import open_bus
    from plant_emulator.build import build_plant

    stop, scenario, variant, spec = start_child(args, "control")
    design = build_plant(variant.plant)  # the design model, built once, handed down
    mech = design.mechanism
    ids = NodeIds.for_plant(len(mech.actuated), len(mech.passive))
    status = 0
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
        )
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
                proc.write(args.out)
            if recording is not None:
                recording.close()
    log.info("%d cycles, %s", proc.cycles_done, "ok" if status == 0 else f"failed: {proc.error}")
    return status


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

        def send_new() -> None:  # the loop appends ``missing`` last: rows below its length exist
            b = len(r.missing)
            if self.log is None:
                if b == 0 or proc.controller is None:
                    return
                tip_path = LawReference.of(proc.controller, np.zeros(0)).tip_path
                self.log = ControllerLog(
                    self.rec, mech.joint_names, drive_names(mech), proc.period, tip_path=tip_path
                )
            a = self.log.sent
            if b <= a:
                return
            timing = {name: np.array(getattr(r, name)[a:b]) for name in TIMING}
            timing["deadline_miss"] = np.array(r.deadline_miss[a:b], dtype=float)
            timing["missing_frames"] = np.array(r.missing[a:b], dtype=float)
            self.log.send(
                np.array(r.position[a:b]),
                np.array(r.velocity[a:b]),
                np.array(r.velocity_fd[a:b]),
                np.array(r.torque_cmd[a:b]),
                np.array(r.torque_meas[a:b]),
                statusword=np.array(r.states[a:b]),
                timing=timing,
                law=LawReference.of(proc.controller, np.arange(a, b) * proc.period, tip_path=False),
            )

        self.sender = BatchSender(send_new)
        if args.viewer:
            self.sender.start()

    def close(self) -> None:
        from hil.results.rerun_recording import close_recording

        try:
            self.sender.close()
        finally:
            close_recording(self.rec)
