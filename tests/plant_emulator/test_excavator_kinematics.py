"""Closed-loop kinematics of the excavator: loop solution, velocity coefficients, their
derivatives along the motion, the inverse of the tip pose, and the singularity errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from hil.core.errors import ModelError, SingularityError
from plant_emulator.mechanisms.excavator import Excavator
from plant_emulator.mechanisms.excavator_kinematics import ExcavatorLinkage

H = 1e-6  # central-difference step (rad)


@pytest.fixture(scope="module")
def exc() -> Excavator:
    return Excavator()


def workspace_samples(exc: Excavator, n: int, seed: int = 0) -> list[np.ndarray]:
    """Configurations for random tip poses inside the digging box."""
    rng = np.random.default_rng(seed)
    lo, hi = exc.tip_box[:, 0], exc.tip_box[:, 1]
    return [exc.inverse_tip(lo + (hi - lo) * rng.random(3)) for _ in range(n)]


def test_loop_residuals_vanish_in_the_workspace(exc: Excavator) -> None:
    for q in [exc.home, *workspace_samples(exc, 20)]:
        assert np.max(np.abs(exc.loop_residuals(q))) < 1e-12


def test_joints_close_both_loops(exc: Excavator) -> None:
    lk = exc.linkage
    o1, b, c, o4, p, d, o6, e, f, t = exc.joints(exc.home)
    np.testing.assert_allclose(o1, lk.o1)
    np.testing.assert_allclose(o4, lk.o4)
    np.testing.assert_allclose(o6, lk.o6)
    lengths = {
        "l1": (o1, b), "l2": (b, c), "l3": (p, c), "l4": (o4, p), "l5": (c, d),
        "l6": (o6, e), "l7": (e, f), "l8": (d, f), "tip": (d, t),
    }  # fmt: skip
    for name, (u, v) in lengths.items():
        assert math.hypot(*(v - u)) == pytest.approx(getattr(lk, name), abs=1e-12), name
    # the bend between link 2 and link 5 is φ (clockwise)
    a2 = math.atan2(*(c - b)[::-1])
    a5 = math.atan2(*(d - c)[::-1])
    assert math.remainder(a2 - a5 - lk.phi, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)


def test_velocity_coefficients_match_finite_differences(exc: Excavator) -> None:
    lk = exc.linkage
    for q in [exc.home, *workspace_samples(exc, 8, seed=1)]:
        J = lk.motion(q, np.zeros(3)).jacobian
        fd = np.column_stack([
            np.angle(np.exp(1j * (lk.angles(q + H * e) - lk.angles(q - H * e)))) / (2 * H)
            for e in np.eye(3)
        ])  # fmt: skip
        np.testing.assert_allclose(J, fd, atol=1e-7)


def test_paper_coefficients_closed_form(exc: Excavator) -> None:
    """A, B, C, D against the closed-form expressions of the five-bar (by hand, see module)."""
    lk = exc.linkage
    q = workspace_samples(exc, 1, seed=2)[0]
    t1, t2, t3, t4 = lk.angles(q)[:4]
    k = exc.velocity_coefficients(q)
    assert k["A"] == pytest.approx(-lk.l1 * math.sin(t3 - t1) / (lk.l2 * math.sin(t3 - t2)))
    assert k["B"] == pytest.approx(lk.l4 * math.sin(t3 - t4) / (lk.l2 * math.sin(t3 - t2)))
    assert k["D"] == pytest.approx(lk.l1 * math.sin(t2 - t1) / (lk.l3 * math.sin(t2 - t3)))
    assert k["C"] == pytest.approx(-lk.l4 * math.sin(t2 - t4) / (lk.l3 * math.sin(t2 - t3)))
    assert set(k) == {"A", "B", "C", "D", "E", "G", "H", "I", "M", "N"}


def test_convective_terms_are_the_derivative_of_the_coefficients(exc: Excavator) -> None:
    """θ̈ at q̈ = 0 equals (d/dt of the velocity coefficients) q̇ = d/dh J(q + h q̇) q̇."""
    lk = exc.linkage
    rng = np.random.default_rng(3)
    for q in workspace_samples(exc, 8, seed=3):
        qd = rng.normal(size=3)
        acc = lk.motion(q, qd).convective
        Jp = lk.motion(q + H * qd, np.zeros(3)).jacobian
        Jm = lk.motion(q - H * qd, np.zeros(3)).jacobian
        fd = (Jp - Jm) @ qd / (2 * H)
        np.testing.assert_allclose(acc, fd, atol=1e-6 * max(1.0, float(np.max(np.abs(fd)))))


def test_tip_jacobian_matches_finite_differences(exc: Excavator) -> None:
    for q in workspace_samples(exc, 4, seed=4):
        fd = np.column_stack([
            (exc.tip_pose(q + H * e) - exc.tip_pose(q - H * e)) / (2 * H) for e in np.eye(3)
        ])  # fmt: skip
        np.testing.assert_allclose(exc.tip_jacobian(q), fd, atol=1e-7)


def test_inverse_tip_round_trips_from_joint_space(exc: Excavator) -> None:
    for q in [exc.home, *workspace_samples(exc, 30, seed=5)]:
        pose = exc.tip_pose(q)
        np.testing.assert_allclose(exc.inverse_tip(pose), q, atol=1e-10)
        np.testing.assert_allclose(exc.inverse_tip(pose, q_guess=q), q, atol=1e-10)


def test_inverse_tip_round_trips_over_the_digging_box(exc: Excavator) -> None:
    lo, hi = exc.tip_box[:, 0], exc.tip_box[:, 1]
    for x in np.linspace(lo[0], hi[0], 5):
        for y in np.linspace(lo[1], hi[1], 4):
            for a in np.linspace(lo[2], hi[2], 4):
                pose = np.array([x, y, a])
                q = exc.inverse_tip(pose)
                np.testing.assert_allclose(exc.tip_pose(q), pose, atol=1e-12)


def test_inverse_tip_unwraps_to_the_guess(exc: Excavator) -> None:
    q = exc.home
    guess = q + np.array([2 * math.pi, -2 * math.pi, 0.0]) + 0.01
    np.testing.assert_allclose(
        exc.inverse_tip(exc.tip_pose(q), q_guess=guess),
        q + np.array([2 * math.pi, -2 * math.pi, 0.0]),
        atol=1e-10,
    )


def test_inverse_tip_out_of_reach_is_a_clear_error(exc: Excavator) -> None:
    with pytest.raises(SingularityError, match=r"unreachable.*boom's reach"):
        exc.inverse_tip(np.array([3.0, 0.0, -math.pi / 2]))
    with pytest.raises(ModelError, match="shape"):
        exc.inverse_tip(np.array([0.7, -0.3]))


def test_unassemblable_five_bar_is_named(exc: Excavator) -> None:
    # B and P on top of each other: couplers 2 and 3 cannot meet
    q = np.array([math.pi / 2, -math.pi / 2, exc.home[2]])
    with pytest.raises(SingularityError, match=r"cannot be assembled: the five-bar loop"):
        exc.mass_matrix(q)
    for method in (exc.bias, exc.kinetic_energy):
        with pytest.raises(SingularityError, match="five-bar"):
            method(q, np.zeros(3))
    with pytest.raises(SingularityError, match="five-bar"):
        exc.bodies(q)


def test_unassemblable_bucket_loop_is_named(exc: Excavator) -> None:
    lk = exc.linkage
    d = exc.joints(exc.home)[5]
    # crank 6 pointing straight at D: E is too close to D for coupler 7 and the lug to meet
    t5 = math.atan2(d[1] - lk.o6[1], d[0] - lk.o6[0])
    assert math.dist(d, lk.o6) - lk.l6 < lk.l7 - lk.l8
    q = np.array([exc.home[0], exc.home[1], t5])
    with pytest.raises(SingularityError, match=r"cannot be assembled: the bucket loop"):
        exc.tip_pose(q)


def _angle_at_c(exc: Excavator, t1: float, t4: float) -> float:
    """Angle between couplers 2 and 3 at C by the law of cosines (independent of the model)."""
    lk = exc.linkage
    b = lk.o1 + lk.l1 * np.array([math.cos(t1), math.sin(t1)])
    p = lk.o4 + lk.l4 * np.array([math.cos(t4), math.sin(t4)])
    d = math.dist(b, p)
    return math.acos(np.clip((lk.l2**2 + lk.l3**2 - d**2) / (2 * lk.l2 * lk.l3), -1.0, 1.0))


def test_margin_of_the_five_bar_singularity(exc: Excavator) -> None:
    """Turning link 4 towards B folds couplers 2 and 3 onto each other; within the stated margin
    (5°) of that the model raises, just outside it does not."""
    lk = exc.linkage
    t1 = exc.home[0]
    b = lk.o1 + lk.l1 * np.array([math.cos(t1), math.sin(t1)])
    # |B - P| falls monotonically from home to the crank angle pointing at B, where the
    # couplers cannot meet any more (angle at C clipped to 0)
    t4_fold = math.atan2(b[1] - lk.o4[1], b[0] - lk.o4[0]) % (2 * math.pi)
    assert _angle_at_c(exc, t1, t4_fold) == 0.0
    margin = exc.design.margin

    def at(angle: float) -> float:
        return brentq(lambda t4: _angle_at_c(exc, t1, t4) - angle, exc.home[1], t4_fold)

    inside = np.array([t1, at(margin - math.radians(1)), exc.home[2]])
    with pytest.raises(SingularityError, match=r"within the margin 5 deg.*couplers 2 and 3"):
        exc.mass_matrix(inside)
    # just outside the margin: assemblable for some bucket crank angle, finite, not in workspace
    t4 = at(margin + math.radians(1))
    found = 0
    for t5 in np.linspace(-math.pi, math.pi, 361):
        q = np.array([t1, t4, t5])
        try:
            M = exc.mass_matrix(q)
        except SingularityError as err:
            errors = str(err)
            assert "bucket" in errors  # only the bucket loop may fail here
            continue
        found += 1
        assert np.all(np.isfinite(M))
        assert not exc.in_workspace(q)
        with pytest.raises(SingularityError, match="s23 transmission angle 6 deg"):
            exc.check_workspace(q)
    assert found > 0


def test_margin_of_the_bucket_singularity(exc: Excavator) -> None:
    """Turning the bucket crank until coupler 7 and the lug align (|D − E| = l7 + l8)."""
    lk = exc.linkage
    d = exc.joints(exc.home)[5]

    def angle_at_f(t5: float) -> float:
        e = lk.o6 + lk.l6 * np.array([math.cos(t5), math.sin(t5)])
        r = math.dist(d, e)
        return math.acos(np.clip((lk.l7**2 + lk.l8**2 - r**2) / (2 * lk.l7 * lk.l8), -1, 1))

    # |D - E| grows monotonically from home to the crank pointing away from D, where coupler 7
    # and the lug cannot reach any more (angle at F clipped to π)
    hi = math.atan2(d[1] - lk.o6[1], d[0] - lk.o6[0]) + math.pi
    assert angle_at_f(hi) == pytest.approx(math.pi)
    t5 = brentq(lambda t: angle_at_f(t) - (math.pi - math.radians(3)), exc.home[2], hi)
    with pytest.raises(SingularityError, match=r"within the margin.*coupler 7 aligned with the"):
        exc.bias(np.array([exc.home[0], exc.home[1], t5]), np.zeros(3))


def test_non_finite_state_raises_instead_of_nan(exc: Excavator) -> None:
    for bad in (math.nan, math.inf):
        q = exc.home.copy()
        q[1] = bad
        with pytest.raises(SingularityError, match="not finite"):
            exc.mass_matrix(q)
    with pytest.raises(ModelError, match=r"qd=.*not finite"):
        exc.bias(exc.home, np.array([0.0, math.nan, 0.0]))


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("l3", -0.1, "l3"),
        ("l5", math.nan, "l5"),
        ("o4", (0.0, math.inf), r"o4\[1\]"),
        ("branch_bucket", 0, "branch_bucket"),
        ("margin", 1.0, "margin"),
    ],
)
def test_linkage_parameters_are_validated(key: str, value: object, match: str) -> None:
    kw: dict[str, object] = {
        "o1": (0.0, 0.0), "o4": (0.0, 0.33), "o6": (0.0, 0.11),
        "l1": 0.34, "l2": 0.89, "l3": 0.44, "l4": 0.32, "l5": 0.92, "phi": 2.27,
        "l6": 0.35, "l7": 0.86, "l8": 0.11, "beta": 2.13, "tip": 0.2,
        "branch_five_bar": -1, "branch_bucket": -1, "margin": 0.087,
    }  # fmt: skip
    ExcavatorLinkage(**kw)  # type: ignore[arg-type]
    kw[key] = value
    with pytest.raises(ModelError, match=match):
        ExcavatorLinkage(**kw)  # type: ignore[arg-type]
