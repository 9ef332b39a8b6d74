"""What a law followed, recorded with the run (:class:`hil.results.references.LawReference`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controllers.build import build_controller
from hil.core.config import load_scenario
from hil.results.references import TIP_PATH_SAMPLES, LawReference
from plant_emulator.build import build_plant

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"


def _law(name: str, variant: int = 0) -> tuple[Any, Any]:
    v = load_scenario(SCENARIOS / name).variants[variant]
    plant = build_plant(v.plant)
    return build_controller(v.controller, plant), plant


def test_a_step_law_records_its_reference_initial_and_final_value(tmp_path: Path) -> None:
    law, _ = _law("motor_step.toml")
    t = np.arange(50) * 1e-3
    rec = LawReference.of(law, t)
    assert rec.name == "fuzzy_pid"
    assert rec.joints == (0,)
    assert rec.reference is not None
    np.testing.assert_array_equal(rec.reference[:, 0], [law.reference(tk)[0] for tk in t])
    assert rec.initial is not None
    assert rec.final is not None
    assert [(lv.joint, lv.initial, lv.final) for lv in rec.step_levels(np.zeros((50, 1)))] == [
        (0, 0.0, 1.0)
    ]
    assert rec.q_eq is None
    assert rec.tip_pose is None
    rec.save(tmp_path / "r.npz")
    back = LawReference.load(tmp_path / "r.npz")
    assert back is not None
    assert back.name == rec.name
    assert back.joints == rec.joints
    np.testing.assert_array_equal(back.reference, rec.reference)
    np.testing.assert_array_equal(back.series(1), rec.series(1))


def test_a_regulator_records_its_equilibrium_and_draws_it_near_the_motion() -> None:
    law, plant = _law("gymnast_case1.toml", 2)
    rec = LawReference.of(law, np.arange(3) * 1e-3)
    assert rec.reference is None
    assert rec.q_eq is not None
    np.testing.assert_array_equal(rec.q_eq, law.q_eq)
    assert rec.gain_name == law.gain_name
    q = np.tile(rec.q_eq - 2 * np.pi, (3, 1))  # a turn away: the same target, drawn there
    series = rec.series(plant.n, q)
    assert series is not None
    np.testing.assert_allclose(series, q, atol=1e-12)


def test_a_tip_path_records_the_target_pose_and_the_whole_path() -> None:
    law, _ = _law("excavator_dig.toml")
    t = np.linspace(0.0, 1.9, 20)
    rec = LawReference.of(law, t)
    assert rec.tip_pose is not None
    assert rec.tip_pose.shape == (20, 3)
    np.testing.assert_array_equal(rec.tip_pose, law.reference.pose(t))
    assert rec.tip_path is not None
    assert rec.tip_path.shape == (TIP_PATH_SAMPLES, 2)
    part = rec.rows(slice(5, 10))
    np.testing.assert_array_equal(part.tip_pose, rec.tip_pose[5:10])
    assert LawReference.of(law, t, tip_path=False).tip_path is None


def test_a_missing_or_broken_file_reads_as_none(tmp_path: Path) -> None:
    assert LawReference.load(tmp_path / "none.npz") is None
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    assert LawReference.load(tmp_path / "bad.npz") is None


def test_a_file_cut_short_reads_as_none_and_saving_leaves_no_part_behind(tmp_path: Path) -> None:
    """A zip cut short (what a process killed while writing left, as a second Ctrl-C of a run
    did: its report then failed with BadZipFile) reads as no record; saving goes through a
    temporary file, so the file is always whole."""
    law, _ = _law("motor_step.toml")
    LawReference.of(law, np.arange(200) * 1e-3).save(tmp_path / "r.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.npz"]
    whole = (tmp_path / "r.npz").read_bytes()
    assert LawReference.load(tmp_path / "r.npz") is not None
    (tmp_path / "cut.npz").write_bytes(whole[: len(whole) // 2])
    assert LawReference.load(tmp_path / "cut.npz") is None


@pytest.mark.parametrize("n", [0])
def test_an_empty_run_records_an_empty_reference(n: int) -> None:
    law, _ = _law("motor_step.toml")
    rec = LawReference.of(law, np.arange(n) * 1e-3)
    assert rec.reference is not None
    assert rec.reference.shape == (0, 1)
    assert rec.final is None
    assert rec.step_levels(np.zeros((0, 1))) == []
