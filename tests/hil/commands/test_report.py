"""``hil report RUN_DIR``: the report and plots rebuilt from the run directory's files alone."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

from hil.commands.report import rebuild
from hil.core.config import load_scenario
from hil.core.errors import ConfigError
from hil.processes.offline import simulate
from hil.results.offline_report import write_run

REPO = Path(__file__).resolve().parents[3]
SCENARIOS = REPO / "scenarios"
REBUILT = ("report.json", "report.md", "bus_load_per_cycle.npy", "plots")


#: what a rebuilt report measures again: its own time and its plots' (the run's phases stay)
REMEASURED = ("report", "plots")


def _strip(report: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in report.items() if k != "run_dir"}
    out["phases_s"] = {k: v for k, v in out["phases_s"].items() if k not in REMEASURED}
    return out


def _markdown(path: Path) -> str:
    return "\n".join(
        line for line in path.read_text().splitlines() if "Where the wall time went" not in line
    )


def test_bus_run_rebuilt_from_its_files(motor_bus_run: Any, tmp_path: Path) -> None:
    report, out = motor_bus_run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    for name in REBUILT:  # everything the report step wrote goes
        target = copy / name
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    cli = subprocess.run(
        [sys.executable, "-m", "hil", "report", str(copy), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,  # nothing found from the working directory
    )
    assert cli.returncode == 0, cli.stderr
    again = json.loads(cli.stdout)
    assert _strip(again) == _strip(report)
    assert _strip(json.loads((copy / "report.json").read_text())) == _strip(
        json.loads((out / "report.json").read_text())
    )
    assert set(again["phases_s"]) == set(report["phases_s"])
    for p in report["plots"]:
        assert (copy / p["file"]).stat().st_size > 15_000
    assert _markdown(copy / "report.md") == _markdown(out / "report.md")


def test_a_missing_emulator_recording_is_written_from_the_truth(
    motor_bus_run: Any, tmp_path: Path
) -> None:
    """A ``hil run`` killed before it wrote ``emulator.rrd`` (it writes it after its processes
    end): ``hil report`` writes it from the emulator's truth records."""
    _, out = motor_bus_run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    (copy / "emulator.rrd").unlink()
    report = rebuild(copy)
    assert "not_written" not in report
    truth = np.load(copy / "truth.npz")
    rows = sum(
        c.num_rows
        for c in RrdReader(copy / "emulator.rrd").stream()
        if c.entity_path == "/joints/shaft/position_true" and not c.is_static
    )
    assert rows == len(truth["t"]) > 0
    before = (copy / "emulator.rrd").stat().st_mtime_ns
    rebuild(copy)  # there now: left as it is
    assert (copy / "emulator.rrd").stat().st_mtime_ns == before


def test_a_frames_log_with_lost_frames_fails_its_verdict(
    motor_bus_run: Any, tmp_path: Path
) -> None:
    """Every run with a recorder is judged on its log being whole: where the recorder's socket
    dropped frames (its sidecar says how many), ``frames_log_complete`` fails (``hil run`` exits
    3 then, as for any target that fails)."""
    report, out = motor_bus_run
    (complete,) = [v for v in report["verdicts"] if v["target"] == "frames_log_complete"]
    assert complete["pass"]
    assert complete["value"] == 0
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    sidecar = copy / "frames.blf.json"
    recorded = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({**recorded, "kernel_drops": 17}))
    cli = subprocess.run(
        [sys.executable, "-m", "hil", "report", str(copy), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert cli.returncode == 0, cli.stderr
    again = json.loads(cli.stdout)
    (lost,) = [v for v in again["verdicts"] if v["target"] == "frames_log_complete"]
    assert not lost["pass"]
    assert lost["value"] == 17
    assert "dropped 17 frames" in lost["reason"]
    assert any(f.startswith("frames_log_complete") for f in again["spec_failed"])


def test_offline_run_rebuilt_from_its_traces(tmp_path: Path) -> None:
    sc = load_scenario(SCENARIOS / "motor_step.toml")
    sc = dataclasses.replace(
        sc,
        variants=tuple(
            dataclasses.replace(v, control=dataclasses.replace(v.control, duration_s=0.1))
            for v in sc.variants[:1]
        ),
    )
    report, runs = simulate(sc)
    out = tmp_path / "off"
    write_run(out, report, runs, sc, recording=False)
    before = json.loads((out / "report.json").read_text())
    shutil.rmtree(out / "plots")
    (out / "report.md").unlink()
    again = rebuild(out, scenario_path=None)
    assert again["metrics"] == before["metrics"]
    assert again["estimator"] == before["estimator"]
    assert [p["file"] for p in again["plots"]] == [p["file"] for p in before["plots"]]
    for p in again["plots"]:
        assert (out / p["file"]).stat().st_size > 15_000
    assert "plots/fuzzy_pid/step_response.png" in (out / "report.md").read_text()


def test_a_directory_that_is_no_run_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"neither run\.json"):
        rebuild(tmp_path)
    (tmp_path / "run.json").write_text("[1, 2]")
    with pytest.raises(ConfigError, match=r"run\.json: not a JSON object"):
        rebuild(tmp_path)
    (tmp_path / "run.json").write_text(
        json.dumps({"scenario_path": str(SCENARIOS / "motor_step.toml"), "variant": "nope"})
    )
    with pytest.raises(ConfigError, match="variant 'nope' is not in"):
        rebuild(tmp_path)
