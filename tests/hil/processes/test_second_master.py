"""A second master against one running ``hil emulate``: the plant is held again for it, and the
lost-master watchdog waits for its first SYNC (all as separate OS processes over loopback)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .conftest import MOTOR_STEP, REPO, EmulatorProcess, spec_of


def control(spec: str, out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            *(sys.executable, "-m", "hil", "control", str(MOTOR_STEP)),
            *("--bus", spec, "--duration", "0.2", "--out", str(out)),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


def test_each_master_finds_the_plant_held_at_its_initial_state(
    start_emulator: Callable[..., EmulatorProcess], tmp_path: Path
) -> None:
    spec = spec_of("loopback")
    emu = start_emulator(MOTOR_STEP, spec)
    runs = []
    for k in range(2):
        out = tmp_path / f"control{k}.npz"
        done = control(str(spec), out)
        assert done.returncode == 0, done.stderr
        with np.load(out) as c:
            runs.append({name: c[name] for name in ("t", "position", "torque_cmd")})
    err = emu.stop()
    assert "no SYNC for" not in err  # the watchdog never ran during the second start-up
    assert err.count("a new master; the plant is held again") == 1
    # lockstep: the second master's run is the first one's, from the same initial state
    first, second = runs
    assert len(first["t"]) == len(second["t"]) == 200
    np.testing.assert_array_equal(first["position"], second["position"])
    np.testing.assert_array_equal(first["torque_cmd"], second["torque_cmd"])
    truth = emu.truth()
    starts = np.flatnonzero(truth["t"] == 0.0)
    assert len(starts) == 2  # two runs from t = 0 in the truth
    np.testing.assert_array_equal(truth["q"][starts[0]], truth["q"][starts[1]])
    assert truth["synced"].all()  # no period ran without a SYNC
