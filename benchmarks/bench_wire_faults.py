"""Benchmark: what a fault plan costs a lockstep run.

Runs ``hil run SCENARIO --mode lockstep`` (no offline run, no recording, no fault-free reference
run beside it) ``--repeat`` times each, interleaved:

* healthy: no plan;
* empty plan: an empty ``--faults`` file (the healthy run's code path: no injector; its ratio is
  the noise floor of the measurement);
* idle plan: a plan whose only fault (a drive fault) lies after the run's end: the emulator
  builds the fault injector and every hook runs (each frame a node sends, each SYNC, each
  integrated interval), nothing is ever applied: what the plan machinery itself costs;
* lossy: 2 % of node 1's TPDOs lost, every frame of it 300 µs exponential jitter;

and prints per variant the median of the control loop's wall time per simulated second (the
report's ``realtime_factor`` inverted: the loop only, not the processes' start-up) and of the
whole command's wall time, with the ratios to the healthy run side by side (every variant with
``[control] on_fault = "continue"``, so that each runs its whole duration). The issue's targets
(issue 16, item 2): lossy <= 1.5x, a plan that injects nothing <= 1.02x (empty and idle plan),
both on the loop's ratio. ``--no-reference`` on every run: with a plan ``hil run`` would also run
the fault-free reference run after it, a second run of its own (what ``--no-reference`` saves),
not a cost of the plan.

On a shared machine the loop's ratios move by several per cent from run to run (the empty plan,
the healthy run's own code, shows how much), more than the 2 % to resolve. So it also measures
where a plan's time goes, in one process: the emulator's SYNC cycle (serve the SYNC, its burst
on python-can's in-process ``virtual`` bus, serve the cycle's RPDO), per variant, interleaved,
the median of ``--cycles`` cycles in each of 31 rounds, then the least of them (the machine's
other load only adds time); in lockstep
the loop waits for that cycle, so its difference to the healthy one is what the plan adds to each
cycle of the loop, printed also as a share of the healthy loop's wall time per cycle.

Usage: ``python benchmarks/bench_wire_faults.py [--scenario scenarios/motor_step.toml]
[--duration 1.0] [--repeat 5] [--cycles 300]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["main"]

REPO = Path(__file__).resolve().parents[1]
LOSSY = """
[[faults]]
kind = "drop"
node = 1
frames = "tpdo"
at_s = 0.0
probability = 0.02

[[faults]]
kind = "delay"
node = 1
frames = "all"
at_s = 0.0
delay_us = 0
jitter = "exponential"
jitter_us = 300
"""


#: rounds of the in-process measurement
ROUNDS = 31
#: issue 16's targets, on the loop's ratio to the healthy run
TARGETS = {"empty plan": 1.02, "idle plan": 1.02, "lossy": 1.5}


def _idle(duration: float) -> str:
    """A plan whose only fault starts a second after the run's end."""
    return f'[[faults]]\nkind = "drive_fault"\nnode = 1\nat_s = {duration + 1.0!r}\ncode = 0x2310\n'


def _one(
    scenario: Path, duration: float, plan: str | None, tmp: Path, i: int
) -> tuple[float, float]:
    out = tmp / f"run{i}"
    cmd = [sys.executable, "-m", "hil", "run", str(scenario), "--mode", "lockstep"]
    cmd += ["--duration", repr(duration), "--out", str(out), "--no-offline", "--no-recording"]
    cmd += ["--quiet", "--no-reference"]
    if plan is not None:
        faults = tmp / f"plan{i}.toml"
        faults.write_text(plan)
        cmd += ["--faults", str(faults)]
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=REPO, capture_output=True, check=False)
    wall = time.perf_counter() - t0
    report = json.loads((out / "report.json").read_text())
    factor = float(report.get("realtime_factor") or 0.0)
    return (1.0 / factor if factor > 0 else float("nan")), wall


def _emulator_cycle(scenario: Path, plans: dict[str, str | None], cycles: int) -> dict[str, float]:
    """Per variant, the emulator's lockstep SYNC cycle in this process (s): the least over
    :data:`ROUNDS` rounds of the median cycle of each round, the variants interleaved in every
    round."""
    import dataclasses

    import can
    import tomllib

    from drives.trace import parse_frame
    from hil.core.config import load_scenario
    from hil.core.faults import parse_faults
    from hil.testing import released_lockstep_emulator

    base = load_scenario(scenario).variants[0]
    buses: list[can.BusABC] = []

    def cycle_of(plan: str | None) -> Any:
        faults: tuple[Any, ...] = ()
        if plan:
            faults, problems = parse_faults(tomllib.loads(plan)["faults"], "plan", scenario.stem)
            assert not problems, problems
        # the next SYNC releases the plant
        emu, master = released_lockstep_emulator(dataclasses.replace(base, faults=faults))
        buses.extend((emu.bus, master))
        sync = parse_frame("080#")
        rpdos = [parse_frame(f"{0x200 + n:03X}#0F000000") for n in emu.ids.drives]

        def cycle() -> None:
            emu.serve(sync)
            while master.recv(0.0) is not None:
                pass
            for m in rpdos:
                emu.serve(m)

        return cycle

    # the first emulator built in a process runs its cycles markedly slower than the next ones,
    # whatever its plan (measured: 190 against 130 us): one built first and never timed
    cycle_of(None)
    runs = {name: cycle_of(plan) for name, plan in plans.items()}
    rounds: dict[str, list[float]] = {name: [] for name in plans}
    for _ in range(ROUNDS):
        for name, cycle in runs.items():
            times = []
            for _ in range(cycles):
                t0 = time.perf_counter()
                cycle()
                times.append(time.perf_counter() - t0)
            rounds[name].append(statistics.median(times))
    for bus in buses:
        bus.shutdown()
    # the least loaded round of each: the machine's other load only ever adds time
    return {name: min(r) for name, r in rounds.items()}


def _continuing(text: str) -> str:
    """The scenario's text with ``[control] on_fault = "continue"``."""
    lines = [ln for ln in text.splitlines() if not ln.replace(" ", "").startswith("on_fault=")]
    i = lines.index("[control]")
    lines.insert(i + 1, 'on_fault = "continue"')
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "motor_step.toml")
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument(
        "--in-process-only", action="store_true", help="only the emulator's cycle in one process"
    )
    args = ap.parse_args(argv)
    variants = {
        "healthy": None,
        "empty plan": "",
        "idle plan": _idle(args.duration),
        "lossy": LOSSY,
    }
    text = args.scenario.read_text()
    loop: dict[str, list[float]] = {k: [] for k in variants}
    whole: dict[str, list[float]] = {k: [] for k in variants}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        # on_fault = "continue": every variant runs its whole duration (a lossy plan's incidents,
        # a late TPDO taken for a duplicate node, would otherwise end it early)
        scenario = tmp / args.scenario.name
        scenario.write_text(_continuing(text))
        emulator = _emulator_cycle(scenario, variants, args.cycles)
        n = 0
        for _ in range(0 if args.in_process_only else args.repeat):
            for name, plan in variants.items():  # interleaved: the machine's drift hits each
                a, b = _one(scenario, args.duration, plan, tmp, n)
                n += 1
                loop[name].append(a)
                whole[name].append(b)
    loop_cycle = None
    if not args.in_process_only:
        base_loop = statistics.median(loop["healthy"])
        base_whole = statistics.median(whole["healthy"])
        print(
            f"{args.scenario.name}, lockstep, {args.duration} s simulated, median of {args.repeat}"
        )
        print(
            f"{'variant':<12} {'loop s/sim s':>13} {'ratio':>7} {'paired':>7} {'target':>7} "
            f"{'command s':>10} {'ratio':>7}"
        )
        for name in variants:
            lo, wh = statistics.median(loop[name]), statistics.median(whole[name])
            # each repetition's loop over the healthy run's of that repetition (drift cancels)
            paired = statistics.median(
                a / b for a, b in zip(loop[name], loop["healthy"], strict=True)
            )
            target = f"<={TARGETS[name]:.2f}" if name in TARGETS else ""
            print(
                f"{name:<12} {lo:>13.3f} {lo / base_loop:>7.3f} {paired:>7.3f} {target:>7} "
                f"{wh:>10.2f} {wh / base_whole:>7.3f}"
            )
        from hil.core.config import load_scenario

        period = load_scenario(args.scenario).variants[0].control.period_s
        loop_cycle = base_loop * period  # the healthy loop's wall time per cycle (s)
    print(
        f"\nthe emulator's SYNC cycle in one process (least of {ROUNDS} rounds' medians of "
        f"{args.cycles})"
        + ("" if loop_cycle is None else f", beside the healthy loop's {loop_cycle * 1e6:.0f} us")
    )
    print(f"{'variant':<12} {'us/cycle':>9} {'added us':>9} {'of the loop':>12}")
    for name in variants:
        added = emulator[name] - emulator["healthy"]
        share = "" if loop_cycle is None else f"{added / loop_cycle:.1%}"
        print(f"{name:<12} {emulator[name] * 1e6:>9.1f} {added * 1e6:>9.1f} {share:>12}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
