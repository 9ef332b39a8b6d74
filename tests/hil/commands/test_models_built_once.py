"""One source of truth: a ``hil run`` builds its plant and its law once and hands them down; the
report, the plots and the recording read what the run wrote (``hil report`` builds no law).

Counted in the process that runs ``hil run`` (the supervisor, the offline run, the recording and
the report); the emulator and the controller are separate processes and build their own.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from controllers.base import Controller
from hil.cli import main
from plant_emulator.plant import CoupledPlant

REPO = Path(__file__).resolve().parents[3]


@pytest.fixture
def built(monkeypatch: pytest.MonkeyPatch) -> Counter[str]:
    """How many plants and laws this process constructs."""
    counts: Counter[str] = Counter()
    plant_init, law_init = CoupledPlant.__init__, Controller.__init__

    def count_plant(self: CoupledPlant, *args: Any, **kwargs: Any) -> None:
        counts["plant"] += 1
        plant_init(self, *args, **kwargs)

    def count_law(self: Controller, *args: Any, **kwargs: Any) -> None:
        counts["law"] += 1
        law_init(self, *args, **kwargs)

    monkeypatch.setattr(CoupledPlant, "__init__", count_plant)
    monkeypatch.setattr(Controller, "__init__", count_law)
    return counts


@pytest.mark.parametrize("scenario", ["motor_step.toml", "excavator_dig.toml"])
def test_hil_run_builds_plant_and_law_once_then_the_report_builds_neither(
    tmp_path: Path, built: Counter[str], scenario: str
) -> None:
    out = tmp_path / "run"
    args = [str(REPO / "scenarios" / scenario), "--duration", "0.05", "--out", str(out)]
    assert main(["run", *args, "--quiet"]) in (0, 3)
    assert (out / "report.json").exists()
    assert (out / "plots").is_dir()
    assert (out / "offline.rrd").exists()
    # the offline run's law is the only law here; the plant serves offline run, recording, report
    assert dict(built) == {"plant": 1, "law": 1}
    built.clear()
    assert main(["report", str(out)]) == 0
    assert dict(built) == {"plant": 1}  # the model for the drawings; the law's reference is read
