"""Does the bench stall its own realtime loop on the file system? ``hil run`` in realtime (the
motor step at 250 Hz, the frames log, the records, the progress and events files written as the
loop goes) beside ``--busy`` busy processes (a compile job on the host); the longest gap between
two SYNCs in the frames log (receive stamps) and the cycles that missed their deadline, per run.

Give ``--tree`` a second checkout (``git worktree add /tmp/old REV``) to compare it with this one:
the two run in alternation, ``--repeats`` times each, and the medians are printed side by side.

    python benchmarks/bench_file_stall.py --busy 2 --repeats 4 --tree /tmp/old

Before :mod:`hil.results.background_writes` the loops made their file writes themselves.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

from drives import cob_ids

HERE = Path(__file__).resolve().parents[1]


def _busy(stop_at: float) -> None:
    while time.monotonic() < stop_at:
        pass


def _one_run(tree: Path, out: Path, rate: float, duration: float) -> tuple[float, int, str]:
    """(longest SYNC gap s, deadline misses, outcome) of one realtime run of ``tree``'s bench."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    done = subprocess.run(
        [
            *(sys.executable, "-m", "hil", "run", str(tree / "scenarios" / "motor_step.toml")),
            *("--mode", "realtime", "--rate", str(rate), "--duration", str(duration)),
            *("--bus", "loopback:filestall", "--out", str(out), "--no-recording"),
            *("--no-offline", "--plots", "none", "--json", "--quiet", "--force"),
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=tree,
        timeout=300,
        check=False,
    )
    report = json.loads(done.stdout) if done.stdout.strip() else {}
    with can.LogReader(str(out / "frames.blf")) as reader:
        syncs = np.array([m.timestamp for m in reader if m.arbitration_id == cob_ids.SYNC])
    gap = float(np.diff(syncs).max()) if len(syncs) > 1 else float("nan")
    misses = int(report.get("deadline_misses", -1))
    return gap, misses, str(report.get("outcome", f"exit {done.returncode}"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--busy", type=int, default=2, help="busy processes beside the run")
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--rate", type=float, default=250.0)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--tree", type=Path, action="append", default=[], help="another checkout")
    args = ap.parse_args()
    trees = [HERE, *(t.resolve() for t in args.tree)]
    results: dict[Path, list[tuple[float, int, str]]] = {t: [] for t in trees}
    with tempfile.TemporaryDirectory() as d:
        for r in range(args.repeats):
            for tree in trees:
                stop_at = time.monotonic() + 600
                busy = [
                    multiprocessing.Process(target=_busy, args=(stop_at,), daemon=True)
                    for _ in range(args.busy)
                ]
                for p in busy:
                    p.start()
                out = Path(d) / f"{r}-{trees.index(tree)}"
                try:
                    results[tree].append(_one_run(tree, out, args.rate, args.duration))
                finally:
                    for p in busy:
                        p.kill()
                        p.join()
    period_ms = 1e3 / args.rate
    print(
        f"hil run motor_step --mode realtime --rate {args.rate:g} --duration {args.duration:g} "
        f"beside {args.busy} busy processes, {args.repeats} runs each (period {period_ms:g} ms)"
    )
    for tree, runs in results.items():
        gaps = [g * 1e3 for g, _, _ in runs]
        print(
            f"  {tree}: longest SYNC gap median {statistics.median(gaps):.1f} ms (runs: "
            + ", ".join(f"{g:.1f}" for g in gaps)
            + "); deadline misses: "
            + ", ".join(str(m) for _, m, _ in runs)
            + "; outcomes: "
            + ", ".join(o for _, _, o in runs)
        )


if __name__ == "__main__":
    main()
