"""``hil simulate [SCENARIO.toml] [--json] [--out DIR]``: an offline run (no bus).

The run directory gets ``report.json``, ``report.md``, a trace, a rerun recording and plots per
variant (``trace_<variant>.npz``, ``<variant>.rrd``, ``plots/<variant>/*.png``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["register"]


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=help_text)
    p.add_argument(
        "scenario", nargs="?", type=Path, help="scenario file (default: scenarios/motor_step.toml)"
    )
    p.add_argument(
        "--json", action="store_true", help="print the report as one JSON object on stdout"
    )
    p.add_argument(
        "--out", type=Path, help="run directory (default: runs/<scenario>-offline-<time>)"
    )
    p.add_argument(
        "--no-recording", action="store_true", help="write no rerun recordings (.rrd files)"
    )
    p.add_argument("--no-plots", action="store_true", help="draw no plots")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.core.config import default_scenario_path, load_scenario
    from hil.processes.offline import simulate
    from hil.results.offline_report import write_run
    from hil.results.summary import format_summary

    path = args.scenario or default_scenario_path()
    scenario = load_scenario(path)
    report, runs = simulate(scenario)
    out = args.out or Path("runs") / f"{scenario.name}-offline-{time.strftime('%Y%m%d-%H%M%S')}"
    report["run_dir"] = str(out)
    write_run(out, report, runs, scenario, recording=not args.no_recording, plots=not args.no_plots)
    if args.json:
        json.dump(report, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(format_summary(report))
    return 0
