"""The lockstep emulator integrates each period ahead, while the controller computes: the results
must be those of integrating at the SYNC, to the bit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from hil.transport.bus import run_bus_spec

from .conftest import GYMNAST, REPO, EmulatorProcess


def _run(tmp: Path, *emulate_args: str) -> dict[str, np.ndarray]:
    spec = run_bus_spec(None)
    variant = ("--variant", "servo_coupled")
    emu = EmulatorProcess(GYMNAST, spec, tmp, "lockstep", *variant, *emulate_args)
    try:
        subprocess.run(
            [
                *(sys.executable, "-m", "hil", "control", str(GYMNAST), *variant),
                *("--bus", str(spec), "--mode", "lockstep", "--duration", "0.3"),
                *("--out", str(tmp / "c.npz")),
            ],
            check=True,
            capture_output=True,
            cwd=REPO,
            timeout=120,
        )
    finally:
        emu.kill()
    with np.load(tmp / "c.npz") as data:
        return {k: data[k] for k in ("position", "velocity", "torque_cmd", "torque_meas")}


def test_pipelined_lockstep_equals_integrating_at_the_sync(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    ahead = _run(tmp_path / "a")
    at_sync = _run(tmp_path / "b", "--no-pipeline")
    assert len(ahead["position"]) == 300
    for key, value in ahead.items():
        np.testing.assert_array_equal(value, at_sync[key], err_msg=key)
