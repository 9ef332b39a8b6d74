"""Golden lockstep runs: what every shipped scenario and variant puts on the bus and reports.

A lockstep run is deterministic, so its frames and figures are a fingerprint of the bench's
behaviour. This module runs ``hil run --mode lockstep`` for every shipped scenario and variant (at
a short duration, so the whole set fits CI) and reduces each run to

- ``frames``: per COB-ID (``"0x181"``; extended ids with an ``x`` suffix), the number of frames
  and the SHA-256 of their flags, DLCs and data in the order of the frames log (timestamps left
  out: they are wall-clock time);
- ``figures``: the report's deterministic figures (cycles, metrics, estimator RMS, modelled bus
  load, frame counts, drive scaling, verdicts, outcome, and the offline run's metrics); timing
  figures measured on the wall clock are left out.

``tests/test_golden.py`` compares a fresh run with ``tests/data/golden_runs.json``. A change that
is meant to move the figures or the frames writes the file again, in its own commit, saying why::

    python tests/golden.py --write           # every case (a few minutes)
    python tests/golden.py --check           # compare, print the differences
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

REPO = Path(__file__).resolve().parent.parent
GOLDEN = REPO / "tests" / "data" / "golden_runs.json"
#: run length of each case (s): the scenario's own, cut to this (the gymnast's 10 s would cost CI
#: a minute per variant; its frames over 0.5 s already carry every path of the loop)
MAX_DURATION_S = 0.5
#: figures compared to this relative tolerance (the frames are compared exactly). Not tighter:
#: numpy picks its SIMD kernels of sin, cos, exp by the CPU's features, and the offline run's
#: figures (a float integration of thousands of steps) moved by 1e-8 between two x86-64 hosts
REL_TOL = 1e-6


@dataclass(frozen=True)
class Case:
    scenario: Path
    variant: str

    @property
    def name(self) -> str:
        return f"{self.scenario.stem}:{self.variant}"


def _toml(path: Path) -> dict[str, Any]:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    return tomllib.loads(path.read_text())


def shipped_scenarios() -> list[Path]:
    return [*sorted((REPO / "scenarios").glob("*.toml")), REPO / "examples" / "joint_pd.toml"]


def cases() -> list[Case]:
    """Every shipped scenario with each of its variants (the scenario itself without any)."""
    out: list[Case] = []
    for path in shipped_scenarios():
        doc = _toml(path)
        names = [v["name"] for v in doc.get("variants", [])] or [""]
        out.extend(Case(path, name) for name in names)
    return out


def _duration(path: Path) -> float:
    doc = _toml(path)
    return min(float(doc["control"]["duration_s"]), MAX_DURATION_S)


def frame_digests(log: Path) -> dict[str, dict[str, Any]]:
    """Per COB-ID: ``{"frames": count, "sha256": digest of flags, DLC and data in order}``."""
    hashes: dict[str, Any] = {}
    counts: dict[str, int] = {}
    for msg in can.LogReader(str(log)):
        key = f"0x{msg.arbitration_id:03X}" + ("x" if msg.is_extended_id else "")
        flags = (msg.is_remote_frame << 0) | (msg.is_error_frame << 1) | (msg.is_fd << 2)
        h = hashes.setdefault(key, hashlib.sha256())
        h.update(bytes([flags, msg.dlc]) + bytes(msg.data))
        counts[key] = counts.get(key, 0) + 1
    return {k: {"frames": counts[k], "sha256": hashes[k].hexdigest()} for k in sorted(hashes)}


def normalised_error(text: str | None) -> str | None:
    """A run's error without what differs between equal runs: the bus channel (a fresh one per
    run) and the wall-clock speed figures of the processes' log lines."""
    if text is None:
        return None
    text = re.sub(r"hil-[0-9a-f]{8}", "hil-*", text)
    return re.sub(r"physics at [0-9.]+ % of real time", "physics at * % of real time", text)


_WALL_CLOCK = ("timing", "latency", "lateness", "compute", "realtime", "wall")
#: the bus-load figures of the report group the frames log by SYNC, and frames of two senders
#: reach the recorder in the order the OS delivers them (a drive's heartbeat can fall on either
#: side of the next SYNC: 31.2 % on one run, 37.1 % on the next); the golden file keeps the
#: emulator's own account of the wire instead (``wire``: deterministic in lockstep)
_FRAMES_LOG_ORDER = ("bus_load",)


def report_figures(report: Mapping[str, Any]) -> dict[str, Any]:
    """The deterministic figures of a lockstep run's ``report.json``."""
    log = report["frames_log"]
    return {
        "outcome": report["outcome"],
        "error": normalised_error(report["error"]),
        "cycles": report["cycles"],
        "metrics": report["metrics"],
        "estimator": report["estimator"],
        "deadline_misses": report["deadline_misses"],
        "missing_frames": report["missing_frames"],
        # (not its cycles_not_fitting: the grouping by SYNC, see _FRAMES_LOG_ORDER; the wire's own
        # count is under "wire")
        "frames_log": {k: log[k] for k in ("frames", "sync", "tpdo_per_node")},
        "drive_scaling": report["drive_scaling"],
        "verdicts": [
            v
            for v in report["verdicts"]
            if not any(w in v["target"] for w in (*_WALL_CLOCK, *_FRAMES_LOG_ORDER))
        ],
        "offline_metrics": (report.get("offline") or {}).get("metrics"),
        "offline_estimator": (report.get("offline") or {}).get("estimator"),
    }


def run_case(case: Case, out: Path) -> dict[str, Any]:
    """Run one case with ``hil run`` (lockstep, no recording) into ``out``; its fingerprint."""
    cmd = [sys.executable, "-m", "hil", "run", str(case.scenario), "--mode", "lockstep"]
    if case.variant:
        cmd += ["--variant", case.variant]
    cmd += ["--duration", repr(_duration(case.scenario)), "--no-recording", "--quiet"]
    cmd += ["--out", str(out), "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO, check=False)
    if not (out / "report.json").exists():
        raise RuntimeError(f"{case.name}: no report (exit {done.returncode}):\n{done.stderr}")
    report = json.loads((out / "report.json").read_text())
    wire = json.loads((out / "truth.npz.json").read_text())
    return {
        "exit": done.returncode,
        "frames": frame_digests(out / "frames.blf"),
        "figures": report_figures(report),
        # the emulator's account of the wire, cycle by cycle (its modelled bits per SYNC cycle)
        "wire": {
            "cycles": wire["cycles"],
            "bits_sha256": hashlib.sha256(json.dumps(wire["bits"]).encode()).hexdigest(),
            "cycles_not_fitting": wire["cycles_not_fitting"],
        },
    }


def differences(want: Any, got: Any, where: str = "") -> Iterator[str]:
    """Every place where ``got`` differs from ``want`` (floats to :data:`REL_TOL`)."""
    if isinstance(want, dict) and isinstance(got, dict):
        for k in sorted(set(want) | set(got)):
            if k not in got:
                yield f"{where}.{k}: missing"
            elif k not in want:
                yield f"{where}.{k}: new ({got[k]!r})"
            else:
                yield from differences(want[k], got[k], f"{where}.{k}")
    elif isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            yield f"{where}: {len(want)} entries -> {len(got)}"
        for k, (a, b) in enumerate(zip(want, got, strict=False)):
            yield from differences(a, b, f"{where}[{k}]")
    elif _number(want) and _number(got) and (isinstance(want, float) or isinstance(got, float)):
        if not (want == got or math.isclose(want, got, rel_tol=REL_TOL, abs_tol=1e-12)):
            yield f"{where}: {want!r} -> {got!r}"
    elif want != got:
        yield f"{where}: {want!r} -> {got!r}"


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", action="store_true", help=f"write {GOLDEN.relative_to(REPO)}")
    g.add_argument("--check", action="store_true", help="compare with it")
    p.add_argument("cases", nargs="*", help="only these (scenario:variant)")
    args = p.parse_args(argv)
    todo = [c for c in cases() if not args.cases or c.name in args.cases]
    golden = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        for k, case in enumerate(todo):
            got = run_case(case, Path(tmp) / f"run{k}")
            frames = sum(f["frames"] for f in got["frames"].values())
            print(f"{case.name}: exit {got['exit']}, {frames} frames", flush=True)
            if args.write:
                golden[case.name] = got
            elif case.name not in golden:
                print("  not in the golden file")
                bad += 1
            else:
                diff = list(differences(golden[case.name], got, case.name))
                bad += bool(diff)
                for d in diff[:20]:
                    print(f"  {d}")
    if args.write:
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(json.dumps(golden, indent=1, sort_keys=True) + "\n")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
