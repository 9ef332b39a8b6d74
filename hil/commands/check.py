"""``hil check``: validate a scenario without running it, and name every problem with its key.

Beyond what loading checks (unknown keys, types, units' ranges, NaN), it builds every variant's
plant and controller (so model parameters and controller parameters are checked too) and models the
bus schedule of one SYNC cycle at the scenario's rate on a 1 Mbit/s wire: the frames of the run's
bus plan (:meth:`hil.processes.bus_plan.BusPlan.cycle_frames`: the SYNC, each drive's RPDO and
TPDO, each encoder's TPDO, as the controller maps them), plus heartbeats, with worst-case bit
stuffing. A cycle that cannot fit its period is a problem; a worst-case mean over 80 % is noted
(the report of a run gives the load of the frames actually sent).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.core.config import Scenario, Variant, load_scenario
from hil.core.errors import HilError
from hil.processes.bus_plan import HEARTBEAT_MS, BusPlan, NodeIds
from hil.transport.bus_timing import frame_bits, schedule_cycle

__all__ = ["CheckResult", "check_scenario", "register"]

BITRATE = 1e6
MEAN_LOAD_LIMIT_PCT = 80.0
#: heartbeats in one SYNC cycle at worst: the nodes' periods are staggered
#: (:data:`hil.processes.bus_plan.NODE_HEARTBEAT_MS`), so they rarely share a cycle
HEARTBEATS_PER_CYCLE = 2


@dataclass
class CheckResult:
    path: Path
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _check_variant(v: Variant, result: CheckResult) -> None:
    from controllers.build import build_controller
    from plant_emulator.build import build_plant

    try:
        plant = build_plant(v.plant)
        build_controller(v.controller, plant)
    except HilError as err:
        result.problems.append(f"variant {v.name!r}: {err}")
        return
    period = v.control.period_s
    plan = BusPlan(
        NodeIds.for_plant(len(plant.mechanism.actuated), len(plant.mechanism.passive)), period
    )
    frames = plan.cycle_frames()
    sched = schedule_cycle(frames, bitrate=BITRATE, period=period, worst_case=True)
    # heartbeats: every node and the master once per ~HEARTBEAT_MS, staggered
    hb_bits = frame_bits(plan.heartbeat_frame(), worst_case=True)
    nodes = len(plan.nodes.all) + 1
    hb_period = HEARTBEAT_MS / 1000
    mean_pct = 100 * (sched.bus_time + nodes * hb_bits / BITRATE * period / hb_period) / period
    peak_pct = 100 * (sched.bus_time + HEARTBEATS_PER_CYCLE * hb_bits / BITRATE) / period
    result.notes.append(
        f"variant {v.name!r}: {len(frames)} frames per SYNC cycle at "
        f"{v.control.rate_hz:g} Hz, worst-case load {peak_pct:.1f} % of the period "
        f"(mean {mean_pct:.1f} %) on a 1 Mbit/s wire"
    )
    if peak_pct > 100.0:
        result.problems.append(
            f"variant {v.name!r}: control.rate_hz = {v.control.rate_hz:g}: one SYNC cycle needs "
            f"{peak_pct:.0f} % of its period on a 1 Mbit/s wire (worst-case stuffing, heartbeats)"
        )
    elif mean_pct > MEAN_LOAD_LIMIT_PCT:
        result.notes.append(
            f"variant {v.name!r}: with worst-case stuffing in every frame the mean load would be "
            f"{mean_pct:.0f} % (> {MEAN_LOAD_LIMIT_PCT:.0f} %); a run's report gives the load of "
            "the frames actually sent"
        )


def check_scenario(path: Path) -> CheckResult:
    """Every problem of the scenario at ``path``, each naming its key."""
    result = CheckResult(path)
    try:
        scenario: Scenario = load_scenario(path, collect=result.problems)
    except HilError as err:
        result.problems.append(str(err))
        return result
    for v in scenario.variants:
        _check_variant(v, result)
    return result


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=help_text)
    p.add_argument("scenario", type=Path, nargs="+", help="scenario file(s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    status = 0
    for path in args.scenario:
        result = check_scenario(path)
        problems = list(dict.fromkeys(result.problems))
        for note in result.notes:
            print(f"{path}: {note}")
        if problems:
            status = 1
            print(f"{path}: {len(problems)} problem(s)")
            for p in problems:
                print(f"  - {p}")
        else:
            print(f"{path}: ok")
    return status
