"""Fuzzy-PID dual mode (paper 000): Table 1, inference, sign convention, switching, Z-N tuning."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.base import JointStates, PlantInfo
from controllers.fuzzy_pid import (
    LABELS,
    RULES,
    FuzzyParams,
    FuzzyPIDController,
    fuzzy_inference,
    memberships,
)
from controllers.pid import ultimate_gain, ziegler_nichols
from hil.core.errors import ConfigError

# Paper 000, Table 1, transcribed row by row (e from NB to PB; columns ec from NB to PB)
TABLE1 = """
PB PB PB PB PM PS Z
PB PB PM PM PS Z  Z
PB PM PM PS Z  Z  NS
PM PS PS Z  NS NS NM
PS Z  Z  NS NM NM NB
Z  Z  NS NM NM NB NB
Z  NS NM NB NB NB NB
"""


def test_rules_are_table1_exactly() -> None:
    expected = tuple(tuple(line.split()) for line in TABLE1.strip().splitlines())
    assert expected == RULES
    assert len(RULES) == 7
    assert all(len(r) == 7 for r in RULES)
    assert LABELS == ("NB", "NM", "NS", "Z", "PS", "PM", "PB")


def test_memberships_are_triangles_summing_to_one() -> None:
    for x in np.linspace(-4, 4, 81):
        mu = memberships(float(x))
        assert mu.sum() == pytest.approx(1.0)
        assert np.count_nonzero(mu) <= 2
    assert memberships(-1.0)[2] == 1.0  # NS peaks at -1
    assert memberships(-0.5)[2] == pytest.approx(0.5)


def test_inference_at_label_centres_returns_the_rule() -> None:
    for i in range(7):
        for j in range(7):
            assert fuzzy_inference(i - 3.0, j - 3.0) == pytest.approx(
                LABELS.index(RULES[i][j]) - 3.0
            )


def _info() -> PlantInfo:
    return PlantInfo(("shaft",), (0,), np.array([100.0]), np.array([1.17]))


def _states(t: float, y: float) -> JointStates:
    return JointStates(t, np.array([y]), np.zeros(1), np.zeros(1))


def test_sign_convention_is_negative_feedback() -> None:
    """e = y − r: below the reference the command is positive, above it negative."""
    p = FuzzyParams()
    assert p.fuzzy_u(-1.0, 0.0) > 0
    assert p.fuzzy_u(+1.0, 0.0) < 0
    c = FuzzyPIDController(_info(), mode="fuzzy", reference={"kind": "step", "value": 1.0})
    c.reset(_states(0, 0.0))
    assert c.step(_states(0, 0.0), 1e-3).torque[0] > 0


def test_dual_mode_switches_at_e0_without_a_bump() -> None:
    c = FuzzyPIDController(_info(), mode="fuzzy_pid", reference={"kind": "step", "value": 1.0})
    c.reset(_states(0, 0.0))
    dt = 1e-3
    ys = np.linspace(0.5, 0.8, 31)  # crosses |e| = 0.3 at y = 0.7
    outs = []
    for k, y in enumerate(ys):
        cmd = c.step(_states(k * dt, float(y)), dt)
        outs.append((cmd.torque[0], cmd.signals["pid_mode_0"]))
    modes = [m for _, m in outs]
    k_switch = modes.index(1.0)
    assert ys[k_switch] > 0.7 - 1e-9
    assert all(m == 0.0 for m in modes[:k_switch])
    assert all(m == 1.0 for m in modes[k_switch:])
    # no bump: the first PID output is the last fuzzy output decayed by one step of the offset
    jump = abs(outs[k_switch][0] - outs[k_switch - 1][0])
    typical = np.median(np.abs(np.diff([o for o, _ in outs[:k_switch]])))
    assert jump < 5 * typical + 1e-3 * abs(outs[k_switch - 1][0]) + 0.2


def test_ultimate_gain_matches_routh_hurwitz() -> None:
    """For K/(s (s² + a s + b)) the P loop oscillates at ω = √b with Ku = a b / K."""
    K, a, b = 61579.0, 71.0, 7204.7
    ug = ultimate_gain([K], [1.0, a, b, 0.0])
    assert ug.Ku == pytest.approx(a * b / K, rel=1e-4)
    assert ug.Tu == pytest.approx(2 * np.pi / np.sqrt(b), rel=1e-4)
    zn = ziegler_nichols(ug)
    assert zn["kp"] == pytest.approx(0.6 * ug.Ku)
    assert zn["ki"] == pytest.approx(zn["kp"] / (ug.Tu / 2))
    assert zn["kd"] == pytest.approx(zn["kp"] * ug.Tu / 8)


@pytest.mark.parametrize(
    ("fuzzy", "match"),
    [
        ({"Ke": -1.0}, "Ke"),
        ({"e_universe": [1.0, 2.0]}, "e_universe"),
        ({"output": "sideways"}, "output"),
        ({"e0": float("nan")}, "e0"),
    ],
)
def test_bad_parameters_name_the_culprit(fuzzy: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        FuzzyPIDController(_info(), fuzzy=fuzzy)


@pytest.mark.parametrize(("mode", "y"), [("fuzzy", 0.0), ("pid", 0.9)])
def test_a_clock_that_did_not_move_does_not_raise(mode: str, y: float) -> None:
    """A measured period of 0 between two samples: the error's rate is infinite (numpy's
    division, as the law gave on arrays), not a ZeroDivisionError in the loop; the command
    that comes of it is for the caller's checks (a fuzzy one saturates, a PID one is not
    finite)."""
    c = FuzzyPIDController(_info(), mode=mode, reference={"kind": "step", "value": 1.0})
    c.reset(_states(0, y))
    c.step(_states(0.0, y), 1e-3)
    with np.errstate(divide="ignore", invalid="ignore"):
        cmd = c.step(_states(1e-3, y + 0.01), 0.0)
    if mode == "fuzzy":
        assert np.isfinite(cmd.torque).all()
    else:
        assert not np.isfinite(c._u[0])  # the PID's derivative term
