"""``hil sweep`` in parallel (issue 18): a 16-point sweep with two workers against the same sweep
with one (the points one after another), measured side by side. Prints figures.

    python benchmarks/bench_sweep.py [--repeats 3] [--duration 0.5]

The sweep: paper 000's fuzzy-PID motor step (scenarios/motor_step.toml), its Ku x the control
rate, 4 x 4 points, each a lockstep ``hil run`` with ``--poll-us 0`` (as every sweep point is), on
the embedded Dask LocalCluster. The time is the whole ``hil sweep`` command, from start to exit
(the cluster's start and the tables, plots and sweep.md included). The two run alternately, each
repeat in a fresh directory; the figure is the median of the ratios two workers / one worker
(target <= 0.65 on a 2-core machine).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

SWEEP = """scenario = "{scenario}"
variant = "fuzzy_pid"

[set]
"control.duration_s" = {duration}

[axes]
"controller.params.fuzzy.Ku" = [0.4, 0.3, 0.5, 0.6]
"control.rate_hz" = [1000.0, 2000.0, 500.0, 250.0]
"""


def sweep_s(sweep: Path, out: Path, workers: int) -> float:
    """Wall time of one ``hil sweep`` (s); exits where the sweep did not run all its points."""
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "sweep", str(sweep), "--workers", str(workers), "--out",
         str(out), "--quiet"],
        capture_output=True,
        text=True,
        check=False,
    )  # fmt: skip
    wall = time.monotonic() - t0
    if proc.returncode not in (0, 3) or "16 runs" not in proc.stdout:
        raise SystemExit(f"bench_sweep: hil sweep --workers {workers} failed:\n{proc.stderr}")
    return wall


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--duration", type=float, default=0.5, help="each point's simulated s")
    args = p.parse_args(argv)
    print(f"bench_sweep: {os.cpu_count()} CPUs, 16 points of {args.duration:g} s each")
    ratios, one, two = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        sweep = Path(tmp) / "motor16.toml"
        sweep.write_text(
            SWEEP.format(scenario=REPO / "scenarios" / "motor_step.toml", duration=args.duration)
        )
        for i in range(args.repeats):
            t1 = sweep_s(sweep, Path(tmp) / f"one{i}", 1)
            t2 = sweep_s(sweep, Path(tmp) / f"two{i}", 2)
            one.append(t1)
            two.append(t2)
            ratios.append(t2 / t1)
            print(f"  repeat {i + 1}: one worker {t1:.1f} s, two workers {t2:.1f} s, "
                  f"ratio {t2 / t1:.2f}", flush=True)  # fmt: skip
    ratio = statistics.median(ratios)
    print(
        f"bench_sweep: median one worker {statistics.median(one):.1f} s, two workers "
        f"{statistics.median(two):.1f} s; two / one = {ratio:.2f} (target <= 0.65): "
        f"{'met' if ratio <= 0.65 else 'NOT met'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
