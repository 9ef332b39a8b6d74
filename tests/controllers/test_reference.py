"""References: the tip path through the excavator's inverse kinematics, and its errors."""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import pytest

from controllers.reference import TipPathReference, make_reference, tip_path
from hil.core.errors import ConfigError, ModelError
from plant_emulator.mechanisms import Excavator
from plant_emulator.mechanisms.shaft import Shaft


@pytest.fixture(scope="module")
def exc() -> Excavator:
    return Excavator()


#: a short dig inside the digging box (tip x, y in m, bucket angle in rad) and its times (s)
TIMES = [0.0, 0.2, 0.45, 0.6]
POSES = [
    [0.86, -0.27, -1.30],
    [0.84, -0.38, -1.45],
    [0.68, -0.42, -1.75],
    [0.64, -0.33, -2.05],
]


@pytest.mark.parametrize("interpolation", ["pchip", "linear"])
def test_tip_path_round_trips_through_tip_pose(exc: Excavator, interpolation: str) -> None:
    ref = tip_path(exc, TIMES, POSES, interpolation=interpolation, sample_period=1e-3)
    assert isinstance(ref, TipPathReference)
    # the path passes through its waypoints
    np.testing.assert_allclose(ref.pose(np.array(TIMES)), POSES, atol=1e-12)
    # at the inverse-kinematics samples the joint table reproduces the path exactly ...
    got = np.array([exc.tip_pose(q) for q in ref.values])
    np.testing.assert_allclose(got, ref.pose(ref.times), atol=1e-9)
    # ... and in between (joint angles interpolated linearly) to well below the encoder's step
    t_mid = (ref.times[:-1] + ref.times[1:]) / 2
    mid = np.array([exc.tip_pose(ref(t)) for t in t_mid])
    want = ref.pose(t_mid)
    assert np.max(np.hypot(*(mid[:, :2] - want[:, :2]).T)) < 1e-5  # m
    assert np.max(np.abs(mid[:, 2] - want[:, 2])) < 1e-5  # rad
    # held at both ends
    np.testing.assert_allclose(ref.pose(-1.0), POSES[0])
    np.testing.assert_allclose(exc.tip_pose(ref(10.0)), POSES[-1], atol=1e-9)


def test_tip_path_is_continuous_in_joint_space(exc: Excavator) -> None:
    ref = tip_path(exc, TIMES, POSES)
    steps = np.abs(np.diff(ref.values, axis=0))
    # 1 ms samples of a path whose joint speeds stay below a few rad/s: no branch jumps
    assert np.max(steps) < 5e-3


def test_make_reference_builds_a_tip_path_for_the_controlled_joints(exc: Excavator) -> None:
    spec = {"kind": "tip_path", "times": TIMES, "waypoints": POSES, "sample_period": 2e-3}
    full = make_reference(dict(spec), 3, mechanism=exc)
    part = make_reference(dict(spec), 2, mechanism=exc, joints=[0, 2])
    assert isinstance(full, TipPathReference)
    np.testing.assert_allclose(part(0.3), full(0.3)[[0, 2]])
    np.testing.assert_allclose(np.diff(full.times[:3]), [2e-3, 2e-3])


def test_unreachable_waypoint_names_the_key_and_index(exc: Excavator) -> None:
    poses = [*POSES[:2], [1.6, -0.3, -1.5], *POSES[3:]]
    with pytest.raises(ConfigError, match=r"reference\.waypoints\[2\].*out of reach"):
        tip_path(exc, TIMES, poses)


def test_waypoint_outside_the_workspace_names_the_key_and_index(exc: Excavator) -> None:
    # turn the bucket crank from home until the bucket loop is assemblable but closer than the
    # workspace margin to its singularity; that configuration's tip pose is then a bad waypoint
    q_bad = None
    for d in np.radians(np.arange(20.0, 27.0, 0.05)):
        q = exc.home + np.array([0.0, 0.0, d])
        try:
            pose = exc.tip_pose(q)
            exc.inverse_tip(pose)
        except ModelError:
            break
        if not exc.in_workspace(q):
            q_bad = q
            break
    assert q_bad is not None
    poses = [POSES[0], list(exc.tip_pose(q_bad)), *POSES[2:]]
    with pytest.raises(ConfigError, match=r"reference\.waypoints\[1\].*outside the workspace"):
        tip_path(exc, TIMES, poses)


def test_path_leaving_the_workspace_between_good_waypoints_is_refused(exc: Excavator) -> None:
    a, b = [0.1, -0.9, -math.pi / 2], [0.6, 0.3, -math.pi / 2]
    for p in (a, b):  # each end alone is fine ...
        tip_path(exc, [0.0, 1.0], [p, p])
    # ... but the straight line between them crosses the hole of the crescent-shaped workspace
    with pytest.raises(
        ConfigError, match=r"from waypoints\[0\] to waypoints\[1\] leaves the workspace"
    ):
        tip_path(exc, [0.0, 1.0], [a, b], interpolation="linear")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"times": [0.0, 0.2, 0.2, 0.6]}, r"reference\.times"),
        ({"times": [0.0]}, r"reference\.times"),
        ({"waypoints": POSES[:3]}, r"reference\.waypoints"),
        ({"waypoints": [[0.8, -0.3]] * 4}, r"reference\.waypoints"),
        ({"waypoints": [[0.8, -0.3, float("nan")]] * 4}, r"reference\.waypoints"),
        ({"interpolation": "cubic"}, r"reference\.interpolation"),
        ({"sample_period": 0.0}, r"reference\.sample_period"),
        ({"sample_period": 0.5}, r"reference\.sample_period"),
    ],
)
def test_malformed_tip_paths_name_the_key(
    exc: Excavator, kwargs: dict[str, object], match: str
) -> None:
    args: dict[str, object] = {"times": TIMES, "waypoints": POSES, **kwargs}
    with pytest.raises(ConfigError, match=match):
        tip_path(exc, **args)  # type: ignore[arg-type]


def test_tip_path_needs_a_mechanism_with_a_tip() -> None:
    spec = {"kind": "tip_path", "times": TIMES, "waypoints": POSES}
    with pytest.raises(ConfigError, match="needs a mechanism with a tool tip"):
        make_reference(dict(spec), 1, mechanism=Shaft())
    with pytest.raises(ConfigError, match="needs a mechanism with a tool tip"):
        make_reference(dict(spec), 3)
    with pytest.raises(ConfigError, match="unknown key"):
        make_reference({**spec, "speed": 1.0}, 3, mechanism=Excavator())


def test_series_is_bit_identical_to_sample_by_sample(exc: Excavator) -> None:
    """``series(t)`` (what the recordings use) gives exactly what ``r(t)`` gives per sample."""
    from types import SimpleNamespace

    from controllers.base import Controller
    from controllers.reference import Reference, StepReference, TableReference
    from hil.results.references import LawReference

    t = np.concatenate([np.linspace(-0.1, 0.8, 251), [0.0, 0.2, 0.6, 10.0]])
    step = StepReference(value=np.array([0.3, -0.7]), initial=np.array([0.1, 0.0]), t0=0.2)
    table = TableReference(
        times=np.array([0.0, 0.1, 0.35, 0.6]),
        values=np.array([[0.0, 1.0], [0.4, 0.5], [-0.2, 0.25], [0.1, 0.0]]),
    )
    tip = tip_path(exc, TIMES, POSES)

    class Looped(Reference):  # the base class's default: one sample at a time
        def __call__(self, t: float) -> np.ndarray:
            return np.array([math.sin(t), t**2])

    for ref in (step, table, tip, Looped()):
        per_sample = np.array([np.asarray(ref(float(tk)), dtype=float) for tk in t])
        np.testing.assert_array_equal(ref.series(t), per_sample)
        joints = [0, 2] if ref is not tip else [0, 1, 2]
        law = SimpleNamespace(name="law", reference=ref, joints=joints)
        plain = SimpleNamespace(name="plain", reference=lambda tk, r=ref: r(tk), joints=joints)
        np.testing.assert_array_equal(
            LawReference.of(cast(Controller, law), t).series(3),
            LawReference.of(cast(Controller, plain), t).series(3),
        )
