"""What recording a run to rerun costs, measured side by side.

Part 1, per control cycle (µs), the same content each way (every scalar of the emulator and the
controller, the mechanism drawn every 5 ms of simulated time), from an offline trace:

- ``entity by entity``: ``set_time`` then one ``log`` call per entity, every cycle, as a loop
  would log if it logged as it goes (this cost lands inside the loop);
- ``columns, once``: :class:`~hil.results.rerun_recording.TruthLog` /
  :class:`~hil.results.rerun_recording.ControllerLog`
  sending the whole run with ``send_columns`` (after the loop: nothing inside it);
- ``columns, batches of 250``: the same in batches of 250 cycles, as the live-viewer thread
  sends them (off the loop's thread).

Part 2, short ``hil run`` commands, alternated so that the machine's drift hits all alike
(medians of ``--repeat`` runs), each with ``--no-recording``, with the recording (files), and
with the recording streamed live (``--viewer-url`` to a headless ``rerun --save`` server on
127.0.0.1): a lockstep gymnast run (wall time of the command; the loop's time, estimated as
cycles x the median RPDO latency, SYNC to the cycle's last RPDO; RPDO latency p50/p99), and a
realtime motor step (SYNC lateness p99, deadline misses, missing TPDOs: the timing targets of
``hil run`` hold with recording on).

Usage: ``python benchmarks/bench_recording.py [--repeat N] [--part 1|2|all] [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import rerun as rr

from hil.core.config import load_scenario
from hil.processes.offline import run_variant
from hil.results.drawing import drawing
from hil.results.rerun_recording import (
    CYCLE,
    DRAW_PERIOD_S,
    SIM_TIME,
    ControllerLog,
    TruthLog,
    close_recording,
    drive_names,
    start_rerun,
)
from plant_emulator.build import build_plant

__all__ = ["main"]

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "scenarios"


def _entity_by_entity(rec: rr.RecordingStream, variant: Any, tr: Any) -> float:
    """Seconds to log ``tr`` one cycle at a time, one call per entity."""
    plant = build_plant(variant.plant)
    mech = plant.mechanism
    names, drives = mech.joint_names, drive_names(mech)
    period = variant.control.period_s
    every = max(1, round(DRAW_PERIOD_S / period))
    t0 = time.perf_counter()
    for k in range(len(tr.t)):
        rec.set_time(SIM_TIME, duration=k * period)
        rec.set_time(CYCLE, sequence=k)
        for j, name in enumerate(names):
            rec.log(f"joints/{name}/position_true", rr.Scalars(tr.q_true[k, j]))
            rec.log(f"joints/{name}/velocity_true", rr.Scalars(tr.qd_true[k, j]))
            rec.log(f"joints/{name}/position", rr.Scalars(tr.q_meas[k, j]))
            rec.log(f"joints/{name}/velocity_kf", rr.Scalars(tr.v_kf[k, j]))
            rec.log(f"joints/{name}/velocity_fd", rr.Scalars(tr.v_fd[k, j]))
        for i, d in enumerate(drives):
            rec.log(f"drives/{d}/torque_cmd", rr.Scalars(tr.tau_cmd[k, i]))
            rec.log(f"drives/{d}/torque_meas", rr.Scalars(tr.tau_meas[k, i]))
        for s, i in enumerate(plant.servo):
            rec.log(f"drives/{drives[i]}/current", rr.Scalars(tr.current[k, s]))
        rec.log("timing/compute_us", rr.Scalars(tr.compute_s[k] * 1e6))
        if k % every == 0:
            dr = drawing(mech, tr.q_true[k])
            rec.log("mechanism/links", rr.LineStrips2D(dr.links))
            rec.log("mechanism/joints", rr.Points2D(dr.joints))
            if dr.tool:
                rec.log("mechanism/bucket", rr.LineStrips2D(dr.tool))
            if dr.tip is not None:
                rec.log("mechanism/tip", rr.Points2D([dr.tip]))
    return time.perf_counter() - t0


def _columns(rec: rr.RecordingStream, variant: Any, tr: Any, batch: int | None) -> float:
    """Seconds to send ``tr`` with the bench's column loggers, at once or in batches."""
    plant = build_plant(variant.plant)
    mech = plant.mechanism
    period = variant.control.period_s
    t0 = time.perf_counter()
    truth = TruthLog(rec, mech, drive_names(mech), plant.servo, period, q0=tr.q_true[0])
    ctl = ControllerLog(rec, mech.joint_names, drive_names(mech), period)
    m = len(tr.t)
    step = batch or m
    for a in range(0, m, step):
        b = min(m, a + step)
        truth.send(tr.q_true[a:b], tr.qd_true[a:b], tr.current[a:b])
        ctl.send(
            tr.q_meas[a:b],
            tr.v_kf[a:b],
            tr.v_fd[a:b],
            tr.tau_cmd[a:b],
            tr.tau_meas[a:b],
            timing={"compute_us": tr.compute_s[a:b] * 1e6},
        )
    truth.finish()
    return time.perf_counter() - t0


def per_cycle(scenario: str, repeat: int, out: Path) -> None:
    sc = load_scenario(SCENARIOS / scenario)
    v = sc.variants[0]
    tr = run_variant(v).trace
    m = len(tr.t)
    ways = {
        "entity by entity (in the loop)": lambda rec: _entity_by_entity(rec, v, tr),
        "columns, once (after the loop)": lambda rec: _columns(rec, v, tr, None),
        "columns, batches of 250 (thread)": lambda rec: _columns(rec, v, tr, 250),
    }
    results: dict[str, list[float]] = {k: [] for k in ways}
    for r in range(repeat):
        for name, fn in ways.items():  # alternated, one file each
            rec = rr.RecordingStream("bench_recording", recording_id=f"bench-{r}")
            rec.save(str(out / f"bench_{r}.rrd"))
            took = fn(rec)
            t0 = time.perf_counter()
            close_recording(rec)  # the file sink's own work (encoding, writing), off the loop
            results[name].append((took + (time.perf_counter() - t0)) / m * 1e6)
            results.setdefault(name + " [send only]", []).append(took / m * 1e6)
    print(f"\n{scenario} ({v.name}): {m} cycles, {len(sc.variants[0].plant.drives)} drives")
    base = statistics.median(results["entity by entity (in the loop)"])
    print(f"{'way':<48}{'µs/cycle (median)':>20}{'vs entity by entity':>22}")
    for name, vals in results.items():
        med = statistics.median(vals)
        print(f"{name:<48}{med:>20.1f}{base / med:>21.1f}x")


def _hil_run(args: list[str]) -> tuple[float, dict[str, Any]]:
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "hil", "run", *args, "--json", "--quiet", "--no-offline"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    wall = time.perf_counter() - t0
    if not out.stdout.strip():
        raise SystemExit(f"hil run {' '.join(args)} failed:\n{out.stderr}")
    return wall, json.loads(out.stdout)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def runs(repeat: int, out: Path, duration: float, rt_rate: float) -> None:
    port = _free_port()
    server = start_rerun(port, "--save", str(out / "live.rrd"))
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        configs = {
            "no recording": ["--no-recording"],
            "recording (files)": [],
            "recording + live viewer": ["--viewer-url", url],
        }
        # lockstep: the gymnast (four nodes); realtime: the motor step (one drive) at --rt-rate
        # (a 2-core shared host does not keep 1 kHz deadlines over the loopback bus even with
        # no recording: its TPDOs take about 1 ms to come back)
        for mode, scenario, more in (
            ("lockstep", "gymnast_case1", []),
            ("realtime", "motor_step", ["--rate", str(rt_rate)]),
        ):
            scen = str(SCENARIOS / f"{scenario}.toml")
            rows: dict[str, list[tuple[float, dict[str, Any]]]] = {k: [] for k in configs}
            for r in range(repeat):
                for name, extra in configs.items():
                    d = out / f"{mode}-{r}-{name.split()[0]}"
                    args = [scen, "--mode", mode, "--duration", str(duration), "--out", str(d)]
                    args += more
                    rows[name].append(_hil_run([*args, *extra]))
            print(
                f"\nhil run {scenario} --mode {mode} --duration {duration} {' '.join(more)} "
                f"(median of {repeat})"
            )
            print(
                f"{'recording':<26}{'wall s':>8}{'loop s':>8}{'RPDO p50 µs':>13}"
                f"{'RPDO p99 µs':>13}{'SYNC late p99':>15}{'misses':>8}{'missing':>9}"
            )
            for name, got in rows.items():
                rep = [x for _, x in got]

                def med(f: Any, rep: list[dict[str, Any]] = rep) -> float:
                    return float(statistics.median(f(x) for x in rep))

                loop = med(lambda x: x["cycles"] * x["timing"]["rpdo_latency_us"]["p50"] * 1e-6)
                if mode == "realtime":
                    loop = rep[0]["cycles"] * rep[0]["period_s"]  # the wall clock paces it
                print(
                    f"{name:<26}{statistics.median(w for w, _ in got):>8.2f}{loop:>8.2f}"
                    f"{med(lambda x: x['timing']['rpdo_latency_us']['p50']):>13.0f}"
                    f"{med(lambda x: x['timing']['rpdo_latency_us']['p99']):>13.0f}"
                    f"{med(lambda x: x['timing']['sync_lateness_us']['p99']):>15.0f}"
                    f"{med(lambda x: x['deadline_misses']):>8.0f}"
                    f"{med(lambda x: x['missing_frames']):>9.0f}"
                )
    finally:
        os.killpg(server.pid, signal.SIGTERM)  # the wrapper and the viewer binary it started
        server.wait(10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--repeat", type=int, default=3, help="repeats of each measurement")
    ap.add_argument("--quick", action="store_true", help="one repeat, part 1 only")
    ap.add_argument("--duration", type=float, default=2.0, help="hil run duration (s)")
    ap.add_argument("--rt-rate", type=float, default=250.0, help="realtime run's rate (Hz)")
    ap.add_argument("--part", choices=("1", "2", "all"), default="all", help="what to measure")
    args = ap.parse_args()
    repeat = 1 if args.quick else args.repeat
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        if args.part in ("1", "all"):
            for scenario in ("excavator_step.toml", "gymnast_case1.toml"):
                per_cycle(scenario, repeat, out)
        if args.part in ("2", "all") and not args.quick:
            runs(repeat, out, args.duration, args.rt_rate)
    return 0


if __name__ == "__main__":
    sys.exit(main())
