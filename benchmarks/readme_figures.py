"""The README's offline and lockstep tables, computed by the bench itself.

    python benchmarks/readme_figures.py           # print the two tables
    python benchmarks/readme_figures.py --write   # rewrite them in README.md
    python benchmarks/readme_figures.py --check   # exit 1, with a diff, where README.md differs

Every figure of the two tables is computed here: the offline table from the offline runs of the
shipped scenarios (:func:`hil.processes.offline.simulate`, every variant), the lockstep table
from real ``hil run`` processes on the loopback bus (lockstep, so deterministic: the same figures
on every machine at the printed precision), each beside the offline run of its variant. The
paper's column is the papers' text. The tables sit in README.md between ``<!-- readme_figures:
NAME -->`` and ``<!-- /readme_figures:NAME -->``; nothing else of the README is touched. Speed and
realtime figures depend on the machine: they come from ``benchmarks/bench_run.py`` and are not
written or checked here.

    python benchmarks/readme_figures.py --only sweeps --write   # the shipped sweeps' margins
    python benchmarks/readme_figures.py --only speed --write    # bench_run.py's end to end

The sweeps table (the margins of ``sweeps/*.toml``, by ``hil sweep``; lockstep, so the same on
every machine) takes minutes of runs: it is written and checked only when named with ``--only
sweeps``, never by a bare ``--check`` (CI's). So is the speed table (``--only speed``): section 0 of
``benchmarks/bench_run.py`` (a 10 s gymnast run end to end, its phases, the lockstep loops'
factors; medians of three), with the machine it ran on: its figures are that machine's, written
by this script, never typed. ``--write`` also copies the gymnast delay sweep's
plot of every figure against the delay (the staircase) to docs/sweep_gymnast_delay.png.
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# isort: off
import hil  # noqa: F401  (first: it pins the BLAS kernel before numpy loads, hil/__init__.py)

# isort: on
import numpy as np

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
SCENARIOS = REPO / "scenarios"
TABLES = ("offline", "lockstep")
#: written and checked only when named (``--only sweeps``): minutes of runs, not for CI
SLOW_TABLES = ("sweeps", "speed")
SWEEPS = REPO / "sweeps"
#: the shipped sweeps, and the ``hil sweep`` arguments of each beyond --out
SHIPPED_SWEEPS = {
    "gymnast_delay": ("--refine", "faults.0.delay_us", "--tolerance", "10"),
    "motor_gains": ("--refine", "controller.params.fuzzy.Ku", "--tolerance", "0.01"),
}
#: the staircase of the gymnast's delay sweep, copied from its sweep.md's plots (--write)
STAIRCASE_PNG = REPO / "docs" / "sweep_gymnast_delay.png"
#: the variants of motor_step_disturbance.toml, in the README's order
DISTURBANCE_VARIANTS = ("fuzzy_pid", "fuzzy", "pid_zn")


def _g(x: float | None, unit: str = "") -> str:
    """Three significant digits (the README's precision), or a dash."""
    if x is None:
        return "—"
    return f"{x:.3g}{unit}"


def _find(metrics: list[dict[str, Any]], **match: Any) -> dict[str, Any]:
    found = [m for m in metrics if all(m.get(k) == v for k, v in match.items())]
    if len(found) != 1:
        raise SystemExit(f"readme_figures: {len(found)} metrics match {match}")
    return found[0]


def _settled(m: dict[str, Any]) -> str:
    return _g(m["settling_time_s"], " s") if m["converged"] else "does not settle"


# -- the offline table ------------------------------------------------------------------------
def _offline(scenario: str) -> tuple[list[dict[str, Any]], Any]:
    from hil.core.config import load_scenario
    from hil.processes.offline import simulate

    sc = load_scenario(SCENARIOS / f"{scenario}.toml")
    report, _ = simulate(sc)
    return report["metrics"], sc


def _lqr_gain_error() -> float:
    """Largest relative difference of the LQR gain designed on the gymnast against paper 001's
    printed K (Q = diag(100·4, 10·4), R = I)."""
    from controllers.lqr import PAPER_K, PAPER_Q, PAPER_R, gain, linearize
    from plant_emulator.mechanisms.gymnast import Gymnast

    mech = Gymnast()
    A, B = linearize(mech, np.asarray(mech.home, dtype=float))
    return float(np.max(np.abs(gain(A, B, PAPER_Q, PAPER_R) / PAPER_K - 1)))


def offline_table() -> str:
    motor, motor_sc = _offline("motor_step")
    g1, sc1 = _offline("gymnast_case1")
    g2, _ = _offline("gymnast_case2")
    fp = _find(motor, variant="fuzzy_pid")
    zn = _find(motor, variant="pid_zn")
    fz = _find(motor, variant="fuzzy")
    spec = motor_sc.spec
    limits = (
        spec["overshoot_pct_max"],
        spec["rise_time_s_max"],
        spec["steady_state_error_pct_max"],
    )
    met = (
        fp["overshoot_pct"] <= limits[0]
        and fp["rise_time_s"] <= limits[1]
        and fp["steady_state_error_pct"] <= limits[2]
    )
    paper1, paper2 = _find(g1, variant="ideal_paper"), _find(g2, variant="ideal_paper")
    servo = [_find(g, variant="servo_paper") for g in (g1, g2)]
    duration = sc1.variants[0].control.duration_s
    if not any(m["converged"] for m in servo):
        servo_text = f"does not settle within {duration:g} s (either case)"
    else:
        servo_text = f"Case 1: {_settled(servo[0])}, Case 2: {_settled(servo[1])}"
    coupled = [_find(g, variant="servo_coupled") for g in (g1, g2)]

    def balance(m: dict[str, Any]) -> str:
        if not m["converged"]:
            return f"does not settle, max {_g(m['max_abs_torque_nm'], ' N·m')}"
        return f"converges, settled {_settled(m)}, max {_g(m['max_abs_torque_nm'], ' N·m')}"

    rows = [
        ("000, fuzzy-PID, motor step", "overshoot", "16.7 %", _g(fp["overshoot_pct"], " %")),
        ("", "rise time (0–100 %)", "0.019 s", _g(fp["rise_time_s"], " s")),
        ("", "settling time (2 %)", "0.225 s", _g(fp["settling_time_s"], " s")),
        ("", "steady-state error", "0 %", _g(fp["steady_state_error_pct"], " %")),
        (
            "",
            "design targets",
            "≤ 20 %, ≤ 0.025 s, ≤ 2 %",
            "met" if met else "**not met**",
        ),
        (
            "000, PID tuned by Ziegler–Nichols",
            "overshoot",
            "worse than fuzzy-PID",
            f"{_g(zn['overshoot_pct'], ' %')} (rise {_g(zn['rise_time_s'], ' s')})",
        ),
        (
            "000, fuzzy alone",
            "steady-state error",
            "not zero",
            f"{_g(fz['steady_state_error_pct'], ' %')} (overshoot {_g(fz['overshoot_pct'], ' %')})",
        ),
        (
            "001, linearisation at the handstand",
            "A, B",
            "printed",
            "equal to every printed digit (tests/plant_emulator/test_gymnast.py)",
        ),
        (
            "001, LQR gain (Q = diag(100·4, 10·4), R = I)",
            "K",
            "printed",
            f"within {_lqr_gain_error():.2g} (relative)",
        ),
        (
            "001, Case 1, ideal drives, paper's K",
            "balance",
            "converges (Fig. 2–4)",
            balance(paper1),
        ),
        (
            "001, Case 2, ideal drives, paper's K",
            "balance",
            "converges (Fig. 5–7)",
            balance(paper2),
        ),
        ("001 on paper 000's servo drives (N = 50), paper's K", "balance", "—", servo_text),
        (
            "same drives, this bench's LQR on the coupled plant",
            "balance",
            "—",
            f"Case 1: {_settled(coupled[0])}, Case 2: {_settled(coupled[1])}",
        ),
    ]
    return _markdown(("paper", "quantity", "paper", "this bench"), rows)


# -- the lockstep table -----------------------------------------------------------------------
def _bus_run(scenario: str, variant: str, *extra: str) -> dict[str, Any]:
    """``hil run`` (lockstep, loopback) of one variant; its report (it must be ok)."""
    with tempfile.TemporaryDirectory(prefix="readme-figures-") as tmp:
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "hil",
                "run",
                str(SCENARIOS / f"{scenario}.toml"),
                *("--variant", variant, "--mode", "lockstep", "--bus", "loopback:readme"),
                *("--out", str(Path(tmp) / "run"), "--no-recording", "--json", "--quiet"),
                *extra,
            ],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=600,
            check=False,
        )
        # the emulator's own account of the wire, cycle by cycle (the frames of each SYNC cycle
        # as it served them: deterministic in lockstep, unlike the grouping of the frames log,
        # whose frames reach the recorder in the order the OS delivers them)
        wire = json.loads((Path(tmp) / "run" / "truth.npz.json").read_text())
    if not r.stdout.strip():
        raise SystemExit(f"readme_figures: hil run {scenario} {variant} failed:\n{r.stderr}")
    report: dict[str, Any] = json.loads(r.stdout)
    report["wire"] = wire
    if report["outcome"] != "ok":
        raise SystemExit(f"readme_figures: hil run {scenario} {variant}: {report['error']}")
    return report


def _offline_metrics(report: dict[str, Any]) -> list[dict[str, Any]]:
    return list((report.get("offline") or {}).get("metrics", []))


def _offline_estimator(report: dict[str, Any]) -> list[dict[str, Any]]:
    return list((report.get("offline") or {}).get("estimator", []))


def lockstep_table() -> str:
    motor = _bus_run("motor_step", "fuzzy_pid")
    gym = {
        (case, rate): _bus_run(
            f"gymnast_case{case}",
            "servo_coupled",
            *(() if rate == 1000 else ("--rate", str(rate), "--no-offline")),
        )
        for case in (1, 2)
        for rate in (1000, 200)
    }
    step = _bus_run("excavator_step", "fuzzy_pid")
    dig = _bus_run("excavator_dig", "fuzzy_pid")
    loaded = {
        v: _bus_run("motor_step_disturbance", v, "--no-reference", "--no-offline")
        for v in DISTURBANCE_VARIANTS
    }

    def step_figures(m: dict[str, Any]) -> str:
        return " / ".join(
            [
                _g(m["overshoot_pct"], " %"),
                _g(m["rise_time_s"], " s"),
                _g(m["settling_time_s"], " s"),
                _g(m["steady_state_error_pct"], " %"),
            ]
        )

    def overshoots(metrics: list[dict[str, Any]]) -> str:
        return (
            " / ".join(
                _g(_find(metrics, joint=j)["overshoot_pct"]) for j in ("theta1", "theta4", "theta5")
            )
            + " %"
        )

    def worst_ratio(estimator: list[dict[str, Any]]) -> str:
        """The largest Kalman / finite-difference RMS ratio of a run's joints (issue 14's
        target: at most 0.3 over the bus)."""
        ratios = [e["ratio"] for e in estimator if e.get("ratio") is not None]
        return f"{max(ratios):.2f}" if ratios else "—"

    def load(r: dict[str, Any]) -> str:
        """Mean and busiest SYNC cycle of the run's cycles from t = 0 on, by the emulator's
        timing model of a 1 Mbit/s wire (:mod:`hil.transport.bus_load`)."""
        wire = r["wire"]
        bits = np.asarray(wire["bits"][-wire["cycles"] :], dtype=float)
        pct = 100 * bits / (wire["bitrate"] * r["period_s"])
        return f"{pct.mean():.0f} / {pct.max():.0f} %"

    def rejection() -> str:
        """Paper 000's claim put to the test: each variant's peak deviation and recovery under
        the load of motor_step_disturbance.toml, and which rejects it better
        (:func:`hil.results.summary.disturbance_comparison`)."""
        from hil.results.summary import disturbance_comparison

        c = disturbance_comparison({v: r["disturbance"] for v, r in loaded.items()})
        figures = ", ".join(
            f"{_g(c['variants'][v]['peak_deviation_rad'], ' rad')} / "
            f"{_g(c['variants'][v]['recovery_time_s'], ' s')}"
            for v in DISTURBANCE_VARIANTS
        )
        best = c["better"] or f"{c['by_peak_deviation']} (peak), {c['by_recovery_time']} (recovery)"
        return f"{figures}; better: {best}"

    rows = [
        (
            "motor step, fuzzy-PID",
            "overshoot / rise / settling / sse",
            step_figures(_find(_offline_metrics(motor), kind="step")),
            step_figures(_find(motor["metrics"], kind="step")),
        )
    ]
    for case in (1, 2):
        off = _find(_offline_metrics(gym[case, 1000]), kind="balance")
        rows.append(
            (
                f"gymnast Case {case}, coupled LQR",
                "settled (1 kHz / 200 Hz)",
                _settled(off),
                " / ".join(
                    _settled(_find(gym[case, rate]["metrics"], kind="balance"))
                    for rate in (1000, 200)
                ),
            )
        )
    rows += [
        (
            "excavator step, fuzzy-PID (θ1, θ4, θ5)",
            "overshoot",
            overshoots(_offline_metrics(step)),
            overshoots(step["metrics"]),
        ),
        (
            "excavator dig, fuzzy-PID",
            "tip error RMS",
            _g(1e3 * _find(_offline_metrics(dig), kind="tracking")["rms_error_m"], " mm"),
            _g(1e3 * _find(dig["metrics"], kind="tracking")["rms_error_m"], " mm"),
        ),
        (
            "velocity estimate: Kalman / finite-difference RMS, worst joint",
            "motor, excavator step, excavator dig, gymnast",
            ", ".join(worst_ratio(_offline_estimator(r)) for r in (motor, step, dig, gym[1, 1000])),
            ", ".join(worst_ratio(r["estimator"]) for r in (motor, step, dig, gym[1, 1000])),
        ),
        (
            "modelled bus load at 1 Mbit/s (mean / busiest cycle)",
            "motor, excavator, gymnast",
            "—",
            ", ".join(load(r) for r in (motor, step, gym[1, 1000])),
        ),
        (
            "motor step under half the rated torque, 0.4–0.6 s (paper 000: fuzzy-PID rejects "
            "it better, untested)",
            "peak deviation / recovery into ±2 %: fuzzy-PID, fuzzy, Z-N PID",
            "—",
            rejection(),
        ),
    ]
    return _markdown(("scenario", "figure", "offline", "over the bus"), rows)


# -- README.md --------------------------------------------------------------------------------
# -- the sweeps' margins (issue 18) --------------------------------------------------------------
def sweeps_table(keep: Path | None = None) -> str:
    """The margins of the shipped sweeps (``hil sweep`` on the embedded cluster, lockstep: the
    same on every machine). ``keep``: copy the gymnast delay sweep's staircase plot there."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="readme-sweeps-") as tmp:
        for name, extra in SHIPPED_SWEEPS.items():
            out = Path(tmp) / name
            r = subprocess.run(
                [sys.executable, "-m", "hil", "sweep", str(SWEEPS / f"{name}.toml"),
                 "--out", str(out), "--quiet", *extra],
                capture_output=True,
                text=True,
                cwd=REPO,
                timeout=3600,
                check=False,
            )  # fmt: skip
            if r.returncode not in (0, 3) or not (out / "sweep.json").exists():
                raise SystemExit(f"readme_figures: hil sweep {name} failed:\n{r.stderr}")
            sweep = json.loads((out / "sweep.json").read_text())
            points = len(sweep["points"]) + len(sweep.get("refined", []))
            for m in sweep["margins"]:
                rows.append(
                    (
                        f"`{name}` ({points} runs)",
                        f"`{m['axis']}` {'↑' if m['side'] == 'up' else '↓'}",
                        f"{m['nominal']:g}",
                        "nominal fails" if m["last_pass"] is None else f"{m['last_pass']:g}",
                        "none tested" if m["first_fail"] is None else f"{m['first_fail']:g}",
                        "; ".join(
                            (["refined by bisection"] if m["refined"] else [])
                            + (
                                [
                                    "not monotone: "
                                    + ", ".join(f"{v:g}" for v in m["passes_again"])
                                    + " pass again"
                                ]
                                if m["passes_again"]
                                else []
                            )
                        ),
                    )
                )
            if keep is not None and name == "gymnast_delay":
                png = out / "plots" / "against_faults_0_delay_us.png"
                keep.write_bytes(png.read_bytes())
    return _markdown(("sweep", "axis", "nominal", "passes up to", "first failing", "note"), rows)


def speed_table() -> str:
    """Section 0 of ``benchmarks/bench_run.py`` (medians of three, warm caches) as a table, and the
    machine, commit and day it was measured on."""
    import importlib.util
    import os
    import platform
    import statistics
    import time

    spec = importlib.util.spec_from_file_location("bench_run", REPO / "benchmarks" / "bench_run.py")
    assert spec is not None
    assert spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    with tempfile.TemporaryDirectory(prefix="readme-speed-") as tmp:
        f = bench.measure_end_to_end(Path(tmp), 3)
    med = statistics.median
    rows = [
        (
            "`hil run scenarios/gymnast_case1.toml --duration 10`, command to exit",
            f"{med(f['walls']):.1f} s",
            f"≤ {bench.E2E_TARGET_S:g} s",
        )
    ]
    rows += [
        (f"… of which {k.replace('_', '-')}", f"{med(v):.2f} s", "") for k, v in f["phases"].items()
    ]
    rows.append(
        (
            "the same with `--no-offline-cache` (the offline run run again), one run",
            f"{f['cold_wall']:.1f} s (offline {f['cold_offline']:.2f} s)",
            "",
        )
    )
    names = {
        "gymnast_case1": "lockstep loop, gymnast Case 1 (ideal drives)",
        "servo_coupled": "lockstep loop, gymnast `servo_coupled`",
        "motor_step": "lockstep loop, motor step `--duration 5`",
    }
    rows += [
        (names[k], f"{med(v):.2f}x real time", f"≥ {bench.LOOP_TARGETS[k]:g}x")
        for k, v in f["loops"].items()
    ]
    rows.append(("frames the recorder lost, all runs", str(f["lost"]), "0"))
    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        platform.processor() or "?",
    )
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO
    ).stdout.strip()
    where = (
        f"Measured on {len(os.sched_getaffinity(0))} CPUs ({cpu}), Python "
        f"{platform.python_version()}, commit {commit or '?'}, {time.strftime('%Y-%m-%d')}: "
        "medians of three runs, after one that warms the caches."
    )
    return _markdown(("figure", "measured", "target (issue 17)"), rows) + "\n\n" + where


def _markdown(header: tuple[str, ...], rows: Sequence[tuple[str, ...]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _block(name: str) -> re.Pattern[str]:
    return re.compile(
        rf"(<!-- readme_figures:{name} [^\n]*-->\n)(.*?)(\n<!-- /readme_figures:{name} -->)",
        re.DOTALL,
    )


def with_tables(readme: str, tables: dict[str, str]) -> str:
    """``readme`` with each table's block replaced (every block must be there)."""
    for name, table in tables.items():
        pattern = _block(name)
        if not pattern.search(readme):
            raise SystemExit(f"readme_figures: README.md has no block for the {name} table")
        readme = pattern.sub(lambda m: m.group(1) + table + m.group(3), readme)  # noqa: B023
    return readme


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    what = p.add_mutually_exclusive_group()
    what.add_argument("--write", action="store_true", help="rewrite the tables in README.md")
    what.add_argument("--check", action="store_true", help="fail where README.md differs")
    p.add_argument(
        "--only",
        choices=TABLES + SLOW_TABLES,
        help="just this table (sweeps: the shipped sweeps' margins; speed: bench_run.py's end to "
        "end on this machine; minutes of runs, only so)",
    )
    args = p.parse_args(argv)
    makers = {
        "offline": offline_table,
        "lockstep": lockstep_table,
        "sweeps": lambda: sweeps_table(STAIRCASE_PNG if args.write else None),
        "speed": speed_table,
    }
    names = [args.only] if args.only else list(TABLES)
    tables = {name: makers[name]() for name in names}
    if not (args.write or args.check):
        for name, table in tables.items():
            print(f"{name}:\n{table}\n")
        return 0
    old = README.read_text(encoding="utf-8")
    new = with_tables(old, tables)
    if args.write:
        if new != old:
            README.write_text(new, encoding="utf-8")
        print(f"readme_figures: {'rewrote' if new != old else 'unchanged:'} {', '.join(tables)}")
        return 0
    if new != old:
        diff = difflib.unified_diff(
            old.splitlines(), new.splitlines(), "README.md", "computed", lineterm=""
        )
        print("\n".join(diff))
        print("readme_figures: README.md's figures differ from the bench's (--write to update)")
        return 1
    print(f"readme_figures: README.md's {', '.join(tables)} figures are the bench's")
    return 0


if __name__ == "__main__":
    sys.exit(main())
