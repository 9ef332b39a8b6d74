"""Fixtures of the hil tests: one short bus run shared by the tests that read a run directory; a
small real disk that fills up (``small_disk``)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]


def _hil_run(*args: str) -> dict[str, Any]:
    """``hil run ARGS --json --quiet`` in its own processes; the report (it must be ok)."""
    out = subprocess.run(
        [sys.executable, "-m", "hil", "run", *args, "--json", "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert out.stdout.strip(), out.stderr
    report = json.loads(out.stdout)
    assert report["outcome"] == "ok", report.get("error")
    return dict(report)


@pytest.fixture(scope="session")
def hil_run() -> Callable[..., dict[str, Any]]:
    """``hil_run(*args)``: run ``hil run ARGS --json --quiet``; returns its (ok) report."""
    return _hil_run


@pytest.fixture(scope="session")
def motor_bus_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    """A 0.2 s lockstep motor step over the loopback bus, with the offline run and recordings.

    Tests may read the run directory; a test that rebuilds files must rebuild them all.
    """
    out = tmp_path_factory.mktemp("motor_bus_run") / "run"
    report = _hil_run(
        str(REPO / "scenarios" / "motor_step.toml"), "--duration", "0.2", "--out", str(out)
    )
    return report, out


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 96 KiB tmpfs (as root), unmounted after the test."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
        check=False,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {r.stderr.strip() or r.returncode}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)
