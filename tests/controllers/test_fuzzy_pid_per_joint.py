"""Fuzzy-PID parameters per joint: one value for all joints or a list with one per joint."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from controllers.base import JointStates, PlantInfo
from controllers.fuzzy_pid import FuzzyPIDController, per_joint
from hil.core.errors import ConfigError

JOINTS = ("a", "b", "c")


def _info() -> PlantInfo:
    return PlantInfo(JOINTS, (0, 1, 2), np.full(3, 1000.0), np.array([18.7, 14.0, 14.0]))


def test_per_joint_splits_lists_and_shares_scalars_and_pairs() -> None:
    out = per_joint(
        {
            "Ke": 1.0,
            "e0": [0.1, 0.2, 0.3],
            "e_universe": [-1.0, 2.0],
            "ec_universe": [[-1.0, 1.0], [-2.0, 2.0], [-3.0, 3.0]],
            "ec_mode": ["derivative", "difference", "derivative"],
        },
        JOINTS,
        "fuzzy",
        frozenset({"e_universe", "ec_universe"}),
    )
    assert [d["Ke"] for d in out] == [1.0, 1.0, 1.0]
    assert [d["e0"] for d in out] == [0.1, 0.2, 0.3]
    assert [d["e_universe"] for d in out] == [[-1.0, 2.0]] * 3
    assert [d["ec_universe"] for d in out] == [[-1.0, 1.0], [-2.0, 2.0], [-3.0, 3.0]]
    assert [d["ec_mode"] for d in out] == ["derivative", "difference", "derivative"]


@pytest.mark.parametrize(
    ("fuzzy", "pid", "match"),
    [
        ({"e0": [0.1, 0.2]}, {}, r"fuzzy\.e0 needs one value or 3 \(one per joint: a, b, c\)"),
        ({"e_universe": [[-1, 1]] * 4}, {}, r"fuzzy\.e_universe needs one value or 3"),
        ({}, {"kp": [1.0, 2.0, 3.0, 4.0]}, r"pid\.kp needs one value or 3"),
        ({"e0": [0.1, -0.2, 0.3]}, {}, r"fuzzy\.e0 .* must be a finite number >= 0 \(joint b\)"),
        ({"e_universe": [[-1, 1], [1, 2], [-1, 1]]}, {}, r"e_universe .*\(joint b\)"),
    ],
)
def test_bad_per_joint_values_name_the_key_and_joint(
    fuzzy: dict[str, Any], pid: dict[str, Any], match: str
) -> None:
    with pytest.raises(ConfigError, match=match):
        FuzzyPIDController(_info(), fuzzy=fuzzy, pid=pid)


def _run(c: FuzzyPIDController, ys: np.ndarray) -> np.ndarray:
    dt = 1e-3
    c.reset(JointStates(0.0, ys[0], np.zeros(3), np.zeros(3)))
    return np.array(
        [
            c.step(JointStates(k * dt, y, np.zeros(3), np.zeros(3)), dt).torque
            for k, y in enumerate(ys)
        ]
    )


def _positions() -> np.ndarray:
    t = np.arange(400) * 1e-3
    # each joint approaches its reference (1 rad) through both modes: fuzzy, then PID
    return np.column_stack([1 - np.exp(-t / tau) for tau in (0.05, 0.08, 0.12)])


def test_lists_of_equal_values_behave_exactly_like_scalars() -> None:
    scalars = {"e0": 0.2, "e_universe": [-0.5, 0.5], "ec_universe": [-3.0, 3.0]}
    lists = {k: [v, v, v] for k, v in scalars.items()}
    ref = {"kind": "step", "value": 1.0}
    a = FuzzyPIDController(_info(), reference=ref, fuzzy=scalars, pid={"kp": 5.0, "ki": 50.0})
    b = FuzzyPIDController(
        _info(), reference=ref, fuzzy=lists, pid={"kp": [5.0] * 3, "ki": [50.0] * 3}
    )
    ys = _positions()
    np.testing.assert_array_equal(_run(a, ys), _run(b, ys))


def test_each_joint_uses_its_own_parameters() -> None:
    ref = {"kind": "step", "value": 1.0}
    fuzzy = {
        "e0": [0.2, 0.0, 10.0],
        "e_universe": [[-0.5, 0.5], [-1.0, 1.0], [-0.5, 0.5]],
        "transfer": ["decay", "decay", "none"],
    }
    pid = {"kp": [5.0, 7.0, 9.0], "ki": 0.0, "kd": 0.0}
    c = FuzzyPIDController(_info(), reference=ref, fuzzy=fuzzy, pid=pid)
    assert [p.e0 for p in c.fuzzy_params] == [0.2, 0.0, 10.0]
    assert [p.kp for p in c.pids] == [5.0, 7.0, 9.0]
    # joint c is always within e0 (PID: -kp e, no bumpless transfer), joint b never (fuzzy, with
    # its own universe)
    y = np.array([0.6, 0.6, 0.6])  # e = y - r = -0.4 rad
    c.reset(JointStates(0.0, y, np.zeros(3), np.zeros(3)))
    cmd = c.step(JointStates(0.0, y, np.zeros(3), np.zeros(3)), 1e-3)
    assert cmd.signals["pid_mode_2"] == 1.0
    assert cmd.signals["pid_mode_1"] == 0.0
    assert cmd.torque[2] == pytest.approx(9.0 * 0.4 * 14.0)
    assert cmd.torque[1] == pytest.approx(c.fuzzy_params[1].fuzzy_u(-0.4, 0.0) * 14.0)
    assert c.fuzzy_params[1].fuzzy_u(-0.4, 0.0) < c.fuzzy_params[0].fuzzy_u(-0.4, 0.0)
