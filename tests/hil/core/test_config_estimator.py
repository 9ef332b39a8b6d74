"""The ``[estimator]`` and ``[design]`` tables: defaults, checks, the design model over [plant]."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.core.config import load_scenario
from hil.core.errors import ConfigError
from plant_emulator.build import build_plant

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"

BASE = """
name = "t"
[control]
rate_hz = 500.0
duration_s = 0.1
[plant]
mechanism = "shaft"
[plant.drive.motor]
J = 0.002
[controller]
class = "fuzzy_pid"
"""


def _load(tmp_path: Path, text: str) -> Any:
    """BASE with ``text``: after it (tables), before it (a top-level key)."""
    p = tmp_path / "s.toml"
    p.write_text(BASE + text if not text or text.lstrip().startswith("[") else text + BASE)
    return load_scenario(p)


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_scenario_uses_the_torque_input_model(path: Path) -> None:
    for v in load_scenario(path).variants:
        assert v.estimator.model == "torque_input"
        assert v.design is None
        assert v.design_keys == ()


def test_estimator_defaults_and_per_joint_values(tmp_path: Path) -> None:
    v = _load(tmp_path, "").variants[0]
    assert (v.estimator.model, v.estimator.backend) == ("torque_input", "fast")
    text = '[estimator]\nmodel = "constant_velocity"\nbias_std = [3.0]\n'
    v = _load(tmp_path, text).variants[0]
    assert v.estimator.model == "constant_velocity"
    assert v.estimator.bias_std == (3.0,)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        ('[estimator]\nmodel = "kalman"', r"estimator\.model: .*torque_input, constant_velocity"),
        ("[estimator]\nbias_std = -1.0", r"estimator\.bias_std"),
        ("[estimator]\nbias_std = [1.0, -2.0]", r"estimator\.bias_std: entries must be > 0"),
        ("[estimator]\nmodel_every = 0", r"estimator\.model_every"),
        ("[design.drive.motor]\nJ = -1.0", r"design\.drives\[0\]\.motor\.J"),
        ('[design]\nmechanism = "gymnast"', r"design\.mechanism"),
        ("[design]\nwhatever = 1", r"unknown key\(s\) design\.whatever"),
        ("design = 3", r"design: must be a table"),
    ],
)
def test_bad_estimator_and_design_tables_name_the_key(
    tmp_path: Path, edit: str, match: str
) -> None:
    with pytest.raises(ConfigError, match=match):
        _load(tmp_path, edit)


def test_the_design_table_applies_over_the_plant_and_variants_override_it(
    tmp_path: Path,
) -> None:
    sc = _load(
        tmp_path,
        """
[design.drive.motor]
J = 0.0024
[[variants]]
name = "nominal_design"
design.drive.motor.J = 0.002
[[variants]]
name = "heavy"
[[variants]]
name = "light_load"
design.mechanism_params = { inertia = 0.001 }
""",
    )
    nominal, heavy, light = sc.variants
    assert nominal.design is None
    assert nominal.design_keys == ()
    assert heavy.design_keys == ("design.drive.motor.J",)
    assert heavy.plant.drives[0].motor["J"] == 0.002  # the emulated plant is untouched
    assert build_plant(heavy.design_plant).drives[0].reflected_inertia == pytest.approx(0.0024)
    assert set(light.design_keys) == {"design.drive.motor.J", "design.mechanism_params.inertia"}
    assert build_plant(light.design_plant).mechanism.mass_matrix(np.zeros(1))[0, 0] == 0.001
