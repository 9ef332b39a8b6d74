"""Speed targets (issues 6 and 17), measured by real ``hil run`` processes on the loopback bus.
Prints figures.

    python benchmarks/bench_run.py [--quick] [--sections 0,1,2,3,4] [--memory]

0. end to end (issue 17): ``hil run scenarios/gymnast_case1.toml --duration 10`` with the default
   outputs (the offline run, the plots, frames.blf, the .rrd files), command to exit (target
   <= 8 s, aim 5), and the report's ``phases_s`` (where that time went); the lockstep loop's
   factor for that run and for its servo_coupled variant (target >= 4x real time, aim 8x), and
   for the motor step ``--duration 5`` (target >= 6x); the recorder's lost frames. A first run,
   not counted, warms the caches (numba's, the offline cache, the page cache); one more with
   ``--no-offline-cache`` gives the command's time where the offline run runs again.
   ``readme_figures.py --only speed --write`` puts these figures in the README.
   ``--memory``: a 600 s lockstep gymnast run, the largest peak resident set of its processes
   (target < 1 GiB; ``getrusage(RUSAGE_CHILDREN)``: the largest descendant waited for);

1. lockstep speed: the gymnast (Case 1, coupled LQR) at 1 kHz, control-loop time against
   simulated time (the factor; target >= 2, aim 5), with the default lockstep polling and with
   --poll-us 0 (each wait sleeps), alternating run by run;
2. lockstep control: both gymnast cases at 1 kHz and at 200 Hz converge (servo drives, this
   bench's LQR), and the fuzzy-PID motor step at 1 kHz meets paper 000's targets; lockstep runs
   are deterministic (two runs, identical frames);
3. realtime at 1 kHz: SYNC lateness p99 of the bench against the machine's own baseline (a bare
   fixed-rate loop with the same scheduling settings, run just before), as a ratio (aim <= 1.5);
4. bus: every shipped scenario's modelled load at its rate (mean < 80 %, every cycle < 100 %).

This machine is shared and noisy: each figure is the median of the repeats, measured side by side.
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

import can

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "scenarios"


def run(scenario: str, out: Path, *args: str) -> dict[str, Any]:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil",
            "run",
            str(SCENARIOS / scenario),
            "--out",
            str(out),
            "--json",
            "--quiet",
            "--no-offline",
            *args,
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=900,
    )
    return json.loads(proc.stdout)


def timed(scenario: str, out: Path, *args: str) -> tuple[dict[str, Any], float]:
    """``hil run`` with the default outputs; its report and the command's wall time (s)."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [
            *(sys.executable, "-m", "hil", "run", str(SCENARIOS / scenario)),
            *("--out", str(out), "--json", "--quiet", *args),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=1800,
    )
    took = time.perf_counter() - t0
    if not proc.stdout.strip():
        raise SystemExit(f"hil run {scenario} {' '.join(args)}: no report\n{proc.stderr}")
    return json.loads(proc.stdout), took


def _median(values: list[float]) -> str:
    return f"{statistics.median(values):.2f} (runs: {', '.join(f'{v:.2f}' for v in values)})"


def _lost(report: dict[str, Any]) -> int:
    """Frames a run's recorder lost: the kernel's drops (datagrams: on loopback a lockstep burst
    is one) or its senders' sequence gaps (frames), the larger (hil.results.frames_log)."""
    rec = report.get("recorder") or {}
    return max(int(rec.get("kernel_drops") or 0), int(rec.get("sequence_gaps") or 0))


#: issue 17's targets: the command's wall time (s, at most) and each loop's factor (at least)
E2E_TARGET_S = 8.0
LOOP_TARGETS = {"gymnast_case1": 4.0, "servo_coupled": 4.0, "motor_step": 6.0}


def measure_end_to_end(tmp: Path, repeats: int) -> dict[str, Any]:
    """Section 0's figures: the command's wall times, the phases, the three loops' factors (each
    a list, run by run, side by side), the frames the recorder lost; and one run with
    ``--no-offline-cache`` (the offline run run again). A first run, not counted, warms the
    caches (the numba cache, the offline cache, the page cache): the issue's "warm caches"."""
    timed("gymnast_case1.toml", tmp / "warm", "--duration", "10")
    walls: list[float] = []
    phases: dict[str, list[float]] = {}
    loops: dict[str, list[float]] = {k: [] for k in LOOP_TARGETS}
    lost = 0
    for i in range(repeats):  # the three side by side, run by run
        r, took = timed("gymnast_case1.toml", tmp / f"e2e{i}", "--duration", "10")
        walls.append(took)
        for k, v in r.get("phases_s", {}).items():
            phases.setdefault(k, []).append(v)
        loops["gymnast_case1"].append(r["realtime_factor"])
        lost += _lost(r)
        r, _ = timed(
            "gymnast_case1.toml",
            tmp / f"e2e_sc{i}",
            "--variant",
            "servo_coupled",
            "--duration",
            "10",
        )
        loops["servo_coupled"].append(r["realtime_factor"])
        r, _ = timed("motor_step.toml", tmp / f"e2e_motor{i}", "--duration", "5")
        loops["motor_step"].append(r["realtime_factor"])
        lost += _lost(r)
    r, cold = timed(
        "gymnast_case1.toml", tmp / "e2e_cold", "--duration", "10", "--no-offline-cache"
    )
    return {
        "walls": walls,
        "phases": phases,
        "loops": loops,
        "lost": lost,
        "cold_wall": cold,
        "cold_offline": r.get("phases_s", {}).get("offline"),
    }


def end_to_end(tmp: Path, repeats: int, memory: bool) -> None:
    print("0. end to end, gymnast Case 1 --duration 10, default outputs (command to exit)")
    f = measure_end_to_end(tmp, repeats)
    print(
        f"   hil run, command to exit: median {_median(f['walls'])} s  "
        f"(target <= {E2E_TARGET_S:g}, aim 5)"
    )
    for k, v in f["phases"].items():
        print(f"     {k:14s} {_median(v)} s")
    print(
        f"   with --no-offline-cache (the offline run run again): {f['cold_wall']:.2f} s, of "
        f"which offline {f['cold_offline']:.2f} s"
    )
    for k, v in f["loops"].items():
        print(
            f"   loop factor {k:14s} median {_median(v)} x real time  "
            f"(target >= {LOOP_TARGETS[k]:g})"
        )
    print(f"   frames the recorder lost, all runs: {f['lost']}")
    if memory:
        import resource

        r, took = timed("gymnast_case1.toml", tmp / "memory", "--duration", "600", "--no-offline")
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB -> MiB
        print(
            f"   600 s lockstep gymnast ({took:.0f} s, {r['outcome']}): largest peak resident set "
            f"of a process {peak:.0f} MiB  (target < 1024)"
        )


def frames(path: Path) -> dict[int, list[bytes]]:
    """Each COB-ID's sequence of data: what one sender sent, in its order (the interleaving of
    two senders in the recorder's log is not part of a run's result)."""
    out: dict[int, list[bytes]] = {}
    with can.LogReader(str(path)) as reader:
        for m in reader:
            out.setdefault(m.arbitration_id, []).append(bytes(m.data))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="shorter runs, one repeat")
    ap.add_argument("--sections", default="0,1,2,3,4", help="which sections (default: all)")
    ap.add_argument("--memory", action="store_true", help="section 0: the 600 s memory run too")
    args = ap.parse_args()
    repeats = 1 if args.quick else 3
    sections = {int(x) for x in args.sections.split(",")}
    tmp = Path(tempfile.mkdtemp(prefix="bench_run_"))
    if 0 in sections:
        end_to_end(tmp, repeats, args.memory)
    if 1 in sections:
        speed(tmp, repeats, args.quick)
    if 2 in sections:
        control(tmp)
    if 3 in sections:
        realtime(tmp, repeats, args.quick)
    if 4 in sections:
        bus(tmp)
    print(f"(run directories under {tmp})")
    return 0


def speed(tmp: Path, repeats: int, quick: bool) -> None:
    print("1. lockstep speed, gymnast Case 1 at 1 kHz (control loop vs simulated time)")
    factors: dict[str, list[float]] = {"polling (default)": [], "--poll-us 0 (sleep)": []}
    for i in range(repeats):  # the two side by side, alternating, on the same machine
        for label, extra in zip(factors, ([], ["--poll-us", "0"]), strict=True):
            r = run(
                "gymnast_case1.toml",
                tmp / f"speed{i}{len(extra)}",
                "--variant",
                "servo_coupled",
                "--duration",
                "3" if quick else "5",
                *extra,
            )
            factors[label].append(r["realtime_factor"])
    for label, fs in factors.items():
        print(
            f"   {label:20s} factor: median {statistics.median(fs):.2f} x real time  (runs: "
            f"{', '.join(f'{f:.2f}' for f in fs)})"
        )
    print("   target >= 2, aim 5")


def control(tmp: Path) -> None:
    print("2. lockstep control figures")
    for case in (1, 2):
        for rate in (1000, 200):
            r = run(
                f"gymnast_case{case}.toml",
                tmp / f"g{case}_{rate}",
                "--variant",
                "servo_coupled",
                "--rate",
                str(rate),
            )
            (m,) = r["metrics"]
            print(
                f"   gymnast Case {case} at {rate:4d} Hz: converged {m['converged']}, "
                f"settled {m['settling_time_s']} s, max |tau| {m['max_abs_torque_nm']:.0f} N*m"
            )
    r = run("motor_step.toml", tmp / "motor_a")
    (m,) = r["metrics"]
    print(
        f"   motor step fuzzy-PID at 1 kHz: overshoot {m['overshoot_pct']:.1f} % (<= 20), rise "
        f"{m['rise_time_s']:.4f} s (<= 0.025), "
        f"steady-state error {m['steady_state_error_pct']:.2f} % (<= 2)"
    )
    r2 = run("motor_step.toml", tmp / "motor_b")
    same = frames(tmp / "motor_a" / "frames.blf") == frames(tmp / "motor_b" / "frames.blf")
    print(
        f"   determinism: two lockstep runs give identical frames: {same} "
        f"({r['frames_logged']} and {r2['frames_logged']} frames)"
    )


def realtime(tmp: Path, repeats: int, quick: bool) -> None:
    print("3. realtime at 1 kHz, motor step: SYNC lateness (us)")
    ratios = []
    for i in range(repeats):
        r = run(
            "motor_step.toml",
            tmp / f"rt{i}",
            "--mode",
            "realtime",
            "--duration",
            "1" if quick else "2",
        )
        bench = r["timing"]["sync_lateness_us"]
        base = r["baseline"]["sync_lateness_us"]
        ratios.append(bench["p99"] / base["p99"] if base["p99"] else float("nan"))
        print(
            f"   run {i}: baseline p50/p99/max "
            f"{base['p50']:.0f}/{base['p99']:.0f}/{base['max']:.0f}, "
            f"bench {bench['p50']:.0f}/{bench['p99']:.0f}/{bench['max']:.0f}, deadline misses "
            f"{r['deadline_misses']}, missing frames {r['missing_frames']}, granted "
            f"{json.dumps(r['realtime_settings'])}"
        )
    print(f"   p99 ratio bench/baseline: median {statistics.median(ratios):.2f} (aim <= 1.5)")


def bus(tmp: Path) -> None:
    print("4. modelled bus load at 1 Mbit/s, every shipped scenario at its rate (lockstep)")
    for path in sorted(SCENARIOS.glob("*.toml")):
        r = run(path.name, tmp / f"bus_{path.stem}", "--duration", "1")
        b = r["bus_load_pct"]
        ok = b["mean"] < 80 and b["max"] < 100
        print(
            f"   {path.stem:16s} mean {b['mean']:5.1f} %  busiest cycle {b['max']:5.1f} %  "
            f"{'ok' if ok else 'OVER'}"
        )


if __name__ == "__main__":
    sys.exit(main())
