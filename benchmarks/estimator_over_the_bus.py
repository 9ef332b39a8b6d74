"""Issue-14 targets over the bus: the velocity estimate of every shipped scenario and variant in
lockstep (real ``hil run`` processes on the loopback bus), against the finite difference.

    python benchmarks/estimator_over_the_bus.py [--scenario NAME ...] [--duration S]
                                                [--inertia 1.0,0.8,1.2] [--model torque_input]

Per scenario, variant, design model and joint it prints the RMS error of the Kalman estimate
and of the finite difference against the emulator's true velocity (rad/s), their ratio, the
filter's normalised innovation squared (mean, share inside its 95 % χ² bounds) and the torque
command chatter (step-to-step RMS, N·m); then, per design model, the median and the largest
ratio over every joint. ``--inertia`` scales the design model's inertias (the controller's side
only: the drives' rotor ``J`` and the links' moments of inertia ``I``; the emulated plant stays
as shipped) by each factor in turn, through a ``[design]`` table written into a copy of the
scenario. Targets (issue 14): every ratio <= 0.3 at the nominal model, <= 0.5 with the inertias
20 % off either way. ``--model constant_velocity`` gives the old filter's figures beside them.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from hil.core.config import load_scenario, scenario_dir
from plant_emulator.build import build_plant
from plant_emulator.drive import ServoDrive

REPO = Path(__file__).resolve().parents[1]


def design_table(path: Path, scale: float) -> str:
    """A ``[design]`` table (TOML text) with the plant's inertias times ``scale``: every servo
    drive's rotor ``J`` and, for a linkage, the links' moments of inertia ``I``."""
    v = load_scenario(path).variants[0]
    plant = build_plant(v.plant)
    lines = []
    Js = {d.motor.J for d in plant.drives if isinstance(d, ServoDrive)}
    if len(Js) == 1:
        lines += ["[design.drive.motor]", f"J = {scale * Js.pop()!r}"]
    if v.plant.mechanism == "shaft":
        inertia = float(v.plant.mechanism_params.get("inertia", 0.0))
        if inertia:
            lines += ["[design.mechanism_params]", f"inertia = {scale * inertia!r}"]
    else:
        inertias = [scale * float(x) for x in plant.mechanism.body_inertia[:, 1]]
        lines += ["[design.mechanism_params]", f"I = {inertias!r}"]
    return "\n".join(lines) + "\n"


def run(path: Path, variant: str, out: Path, duration: float | None) -> dict[str, Any]:
    args = [sys.executable, "-m", "hil", "run", str(path), "--variant", variant]
    args += ["--mode", "lockstep", "--out", str(out), "--json", "--quiet", "--no-recording"]
    if duration is not None:
        args += ["--duration", str(duration)]
    p = subprocess.run(args, capture_output=True, text=True, cwd=REPO, timeout=3600)
    if not p.stdout.strip():
        raise RuntimeError(f"{path.name} {variant}: no report\n{p.stderr[-2000:]}")
    report: dict[str, Any] = json.loads(p.stdout)
    return report


#: the closed-loop figures printed beside the estimator's
LOOP_KEYS = (
    "overshoot_pct",
    "rise_time_s",
    "settling_time_s",
    "steady_state_error_pct",
    "converged",
    "max_abs_torque_nm",
    "rms_error_m",
)


def _loop(report: dict[str, Any]) -> str:
    """The run's closed-loop figures in one line, and the verdicts that failed."""
    parts = []
    for m in report.get("metrics", []):
        who = m.get("joint") or m.get("quantity") or m.get("kind")
        figs = ", ".join(
            f"{k} {m[k]:.4g}" if isinstance(m[k], float) else f"{k} {m[k]}"
            for k in LOOP_KEYS
            if k in m
        )
        parts.append(f"{who}: {figs}")
    failed = [v["target"] for v in report.get("verdicts", []) if not v.get("pass")]
    return "; ".join(parts) + (f" | failed: {', '.join(failed)}" if failed else "")


def _f(x: float | None, fmt: str = ".4f") -> str:
    return "—" if x is None else format(x, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", action="append", help="scenario name (default: all shipped)")
    ap.add_argument("--variant", action="append", help="variant name (default: all)")
    ap.add_argument("--duration", type=float, help="run length (s; default: the scenario's)")
    ap.add_argument("--inertia", default="1.0,0.8,1.2", help="design inertia factors")
    ap.add_argument("--model", help="[estimator] model to run (default: the scenario's)")
    args = ap.parse_args()
    names = args.scenario or sorted(p.stem for p in scenario_dir().glob("*.toml"))
    scales = [float(s) for s in args.inertia.split(",")]
    ratios: dict[float, list[float]] = {s: [] for s in scales}
    print(
        f"{'scenario':15s} {'variant':14s} {'inertia':>7s} {'joint':10s} {'kalman':>8s} "
        f"{'fin.diff':>8s} {'ratio':>6s} {'NIS':>6s} {'in 95%':>6s} {'chatter':>8s} outcome\n"
        "(each run: its closed-loop figures, then its joints)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            src = scenario_dir() / f"{name}.toml"
            for scale in scales:
                text = src.read_text()
                if args.model:  # the [estimator] table's model line (every shipped one has it)
                    text = re.sub(
                        r'^model = "\w+"', f'model = "{args.model}"', text, count=1, flags=re.M
                    )
                if scale != 1.0:
                    text += "\n" + design_table(src, scale)
                path = Path(tmp) / f"{name}.toml"
                path.write_text(text)
                for v in load_scenario(path).variants:
                    if args.variant and v.name not in args.variant:
                        continue
                    out = Path(tmp) / f"{name}-{v.name}-{scale}"
                    rep = run(path, v.name, out, args.duration)
                    print(f"{name:15s} {v.name:14s} {scale:7.2f} closed loop: {_loop(rep)}")
                    for e in rep.get("estimator", []):
                        if e.get("ratio") is not None:
                            ratios[scale].append(e["ratio"])
                        print(
                            f"{name:15s} {v.name:14s} {scale:7.2f} {e['joint']:10s} "
                            f"{_f(e['kalman_rms_rad_s'])} {_f(e['finite_difference_rms_rad_s'])} "
                            f"{_f(e.get('ratio'), '6.3f')} {_f(e.get('nis_mean'), '6.2f')} "
                            f"{_f(e.get('nis_in_bounds_pct'), '6.1f')} "
                            f"{_f(e.get('chatter_nm'), '8.3f')} {rep.get('outcome')}",
                            flush=True,
                        )
    for scale, r in ratios.items():
        if r:
            print(
                f"design inertia x{scale:.2f}: Kalman / finite difference over {len(r)} joints: "
                f"median {statistics.median(r):.3f}, max {max(r):.3f}"
            )


if __name__ == "__main__":
    main()
