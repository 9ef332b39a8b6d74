"""``hil check``: validate a scenario without running it, and name every problem with its key.

Beyond what loading checks (unknown keys, types, units' ranges, NaN), it builds every variant's
plant and controller (so model parameters and controller parameters are checked too) and models the
bus schedule of one SYNC cycle at the scenario's rate on the bus file's wire (``[bus]`` or
``--bus-config FILE``: its node ids, master, heartbeat period and bitrate; 1 Mbit/s and the
bench's ids without one): the frames of the run's
bus plan (:meth:`hil.processes.bus_plan.BusPlan.cycle_frames`: the SYNC, each drive's RPDO and
TPDO, each encoder's TPDO, as the controller maps them), plus heartbeats, with worst-case bit
stuffing. A cycle that cannot fit its period is a problem; a worst-case mean over 80 % is noted
(the report of a run gives the load of the frames actually sent).
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.core.config import BusConfig, Scenario, Variant, load_bus_config, load_scenario
from hil.core.errors import HilError
from hil.core.faults import check_mode, check_targets, with_fault_file
from hil.processes.bus_plan import BusPlan, NodeIds
from hil.transport.bus_timing import frame_bits, schedule_cycle

__all__ = ["CheckResult", "check_scenario", "register"]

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


def _check_variant(v: Variant, result: CheckResult, bus: BusConfig) -> None:
    from controllers.build import build_controller
    from plant_emulator.build import build_plant

    try:
        plant = build_plant(v.plant)
        build_controller(v.controller, plant)
        if v.design is not None:  # the controller's side: the design model ([design] over [plant])
            try:
                build_controller(v.controller, build_plant(v.design))
            except HilError as err:
                raise HilError(f"[design] over [plant]: {err}") from err
    except HilError as err:
        result.problems.append(f"variant {v.name!r}: {err}")
        return
    period = v.control.period_s
    mech = plant.mechanism
    try:
        ids = NodeIds.for_mechanism(bus, mech.joint_names, mech.actuated, mech.passive)
    except HilError as err:
        result.problems.append(f"variant {v.name!r}: {err}")
        return
    plan = BusPlan(ids, period, bus)
    bitrate = bus.bitrate
    wire = f"{bitrate / 1e6:g} Mbit/s" if bitrate >= 1e6 else f"{bitrate / 1e3:g} kbit/s"
    result.problems += check_targets(
        v.faults,
        list(plan.nodes.all),
        mech.joint_names,
        drive_ids=plan.nodes.drives,
        source=f"variant {v.name!r}: ",
    )
    frames = plan.cycle_frames()
    sched = schedule_cycle(frames, bitrate=bitrate, period=period, worst_case=True)
    # heartbeats: every node and the master once per ~HEARTBEAT_MS, staggered
    hb_bits = frame_bits(plan.heartbeat_frame(), worst_case=True)
    nodes = len(plan.nodes.all) + 1
    hb_period = plan.heartbeat_ms / 1000
    mean_pct = 100 * (sched.bus_time + nodes * hb_bits / bitrate * period / hb_period) / period
    peak_pct = 100 * (sched.bus_time + HEARTBEATS_PER_CYCLE * hb_bits / bitrate) / period
    result.notes.append(
        f"variant {v.name!r}: {len(frames)} frames per SYNC cycle at "
        f"{v.control.rate_hz:g} Hz, worst-case load {peak_pct:.1f} % of the period "
        f"(mean {mean_pct:.1f} %) on a {wire} wire; drives {list(ids.drives)}, encoders "
        f"{list(ids.encoders)}, master {ids.master}"
    )
    if peak_pct > 100.0:
        result.problems.append(
            f"variant {v.name!r}: control.rate_hz = {v.control.rate_hz:g}: one SYNC cycle needs "
            f"{peak_pct:.0f} % of its period on a {wire} wire (worst-case stuffing, heartbeats)"
        )
    elif mean_pct > MEAN_LOAD_LIMIT_PCT:
        result.notes.append(
            f"variant {v.name!r}: with worst-case stuffing in every frame the mean load would be "
            f"{mean_pct:.0f} % (> {MEAN_LOAD_LIMIT_PCT:.0f} %); a run's report gives the load of "
            "the frames actually sent"
        )


def check_scenario(
    path: Path,
    bus_config: Path | None = None,
    faults: Path | None = None,
    mode: str = "lockstep",
) -> CheckResult:
    """Every problem of the scenario at ``path``, each naming its key; with the bus file
    ``bus_config`` in place of the scenario's ``[bus]``, and the fault plan ``faults`` (a
    ``--faults`` file) appended to each variant's; for a run of clock ``mode`` (a ``stall``
    is refused in lockstep; ``delay``, ``babble``, ``overrun`` in realtime)."""
    result = CheckResult(path)
    try:
        scenario: Scenario = load_scenario(path, collect=result.problems)
        bus = load_bus_config(bus_config) if bus_config is not None else scenario.bus
    except HilError as err:
        result.problems.append(str(err))
        return result
    variants = list(scenario.variants)
    if faults is not None:
        try:
            variants = [with_fault_file(v, faults, scenario.name) for v in variants]
        except HilError as err:
            result.problems.append(str(err))
    for v in variants:
        result.problems += [f"variant {v.name!r}: {p}" for p in check_mode(v.faults, mode)]
        _check_variant(v, result, BusConfig() if bus is None else bus)
    result.problems = _once(result.problems, [v.name for v in scenario.variants])
    return result


#: how a problem names its variant: in the file's name (loading) or first (building)
_VARIANT = re.compile(r" \(variant '([^']*)'\)|^variant '([^']*)': ")


def _once(problems: list[str], variants: list[str]) -> list[str]:
    """Each problem once: one that several variants share (it is in the file's common part, or
    in each of their overrides alike) is named once, with the variants it is in where these are
    not all of them."""
    groups: dict[str, list[str]] = {}
    for p in problems:
        m = _VARIANT.search(p)
        key = _VARIANT.sub("", p, count=1) if m else p
        names = groups.setdefault(key, [])
        if m and (name := m.group(1) or m.group(2)) not in names:
            names.append(name)
    out = []
    for key, names in groups.items():
        if not names or set(names) == set(variants):
            out.append(key)
        else:
            s = "s" if len(names) > 1 else ""
            out.append(f"{key} (variant{s} {', '.join(map(repr, names))})")
    return out


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=help_text)
    p.add_argument("scenario", type=Path, nargs="+", help="scenario file(s)")
    p.add_argument(
        "--bus-config",
        type=Path,
        metavar="FILE",
        help="the bus file (a TOML [bus] table) in place of the scenarios' own [bus]",
    )
    p.add_argument(
        "--faults",
        type=Path,
        metavar="FILE.toml",
        help="also check this fault plan, as hil run --faults would append it (docs/faults.md)",
    )
    p.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="the clock of the run to check for (default lockstep, hil run's): a stall fault "
        "is realtime only; delay, babble and overrun are lockstep only",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    status = 0
    for path in args.scenario:
        result = check_scenario(path, args.bus_config, args.faults, args.mode)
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
