"""The velocity estimate over the bus (lockstep, real processes): the torque-input filter beats
the finite difference, with the exact design model and with its rotor inertia 20 % off through
``[design]``; the report's estimator keys and the design keys that differ.

Each run is short (0.3 s of the motor step's ``pid_zn`` variant, the one whose finite
difference is the best of the shipped motor variants), to keep this within CI's budget; the
table of every scenario and variant is ``benchmarks/estimator_over_the_bus.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[3]
MOTOR = REPO / "scenarios" / "motor_step.toml"


def _run(scenario: Path, out: Path) -> tuple[int, dict[str, Any]]:
    p = subprocess.run(
        [
            *(sys.executable, "-m", "hil", "run", str(scenario), "--variant", "pid_zn"),
            *("--mode", "lockstep", "--duration", "0.3", "--out", str(out)),
            *("--no-recording", "--json", "--quiet"),
        ],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=REPO,
    )
    assert p.stdout.strip(), p.stderr[-3000:]
    return p.returncode, json.loads(p.stdout)


@pytest.mark.parametrize("scale", [None, 1.2])
def test_the_estimate_beats_the_finite_difference_over_the_bus(
    tmp_path: Path, scale: float | None
) -> None:
    scenario = tmp_path / "motor.toml"
    text = MOTOR.read_text()
    if scale is not None:  # the controller believes the rotor heavier than it is
        text += f"\n[design.drive.motor]\nJ = {scale * 19e-4!r}\n"
    scenario.write_text(text)
    _, report = _run(scenario, tmp_path / "run")
    assert report["outcome"] == "ok", report.get("error")
    (e,) = report["estimator"]
    assert e["ratio"] == pytest.approx(e["kalman_rms_rad_s"] / e["finite_difference_rms_rad_s"])
    assert e["ratio"] <= (0.3 if scale is None else 0.5), e
    assert e["nis_mean"] > 0.0
    assert 0.0 <= e["nis_in_bounds_pct"] <= 100.0
    assert e["chatter_nm"] > 0.0
    (off,) = [x for x in report["offline"]["estimator"] if x["variant"] == "pid_zn"]
    assert off["ratio"] <= (0.3 if scale is None else 0.5)
    md = (tmp_path / "run" / "report.md").read_text()
    assert "| joint | Kalman | finite difference | ratio | ratio offline | NIS mean" in md
    if scale is None:
        assert report["design_keys"] == []
        assert 0.5 < e["nis_mean"] < 2.0  # consistent with the exact model
        assert "design model" not in md
    else:
        assert report["design_keys"] == ["design.drive.motor.J"]
        assert "`design.drive.motor.J`" in md
