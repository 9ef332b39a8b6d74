"""The sweep file (hil/core/sweep.py): its checks name the file and the key, its points, and the
scenario each point runs (the variant flattened, the dotted keys set, the seeds on the faults)."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from hil.core.config import load_scenario
from hil.core.errors import ConfigError
from hil.core.sweep import Point, load_sweep, point_scenario, set_dotted

REPO = Path(__file__).resolve().parents[3]
GYMNAST = REPO / "scenarios" / "gymnast_case1.toml"


def _sweep(tmp_path: Path, body: str, scenario: Path = GYMNAST) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(f'scenario = "{scenario}"\n{body}')
    return path


@pytest.mark.parametrize(
    ("body", "names"),
    [
        ('[axes]\n"control.rate_hz" = []\n', 'axes."control.rate_hz": is empty'),
        ('[axes]\n"contrl.rate_hz" = [1.0]\n', "axes.\"contrl.rate_hz\": 'contrl' is not"),
        ('[axes]\n"faults.delay_us" = [1.0]\n', 'axes."faults.delay_us": a fault\'s key'),
        ('[axes]\n"control.rate_hz" = { start = 1, stop = 2 }\n', "num (=None)"),
        ('[axes]\n"control.rate_hz" = [1.0, 1.0]\n', "has a value twice"),
        ('seeds = [1, 1]\n[axes]\n"control.rate_hz" = [1.0]\n', "seeds: has a seed twice"),
        ('colour = 1\n[axes]\n"control.rate_hz" = [1.0]\n', "colour: unknown key"),
        ('samples = 0\n[axes]\n"control.rate_hz" = [1.0]\n', "samples: (=0)"),
        ('[set]\n"control.rate_hz" = 1.0\n[axes]\n"control.rate_hz" = [1.0]\n', "also in [set]"),
        ("", "axes: is required"),
    ],
)
def test_a_bad_sweep_file_is_named_with_its_key(tmp_path: Path, body: str, names: str) -> None:
    path = _sweep(tmp_path, body)
    with pytest.raises(ConfigError) as err:
        load_sweep(path)
    assert str(path) in str(err.value)
    assert names in str(err.value)


def test_a_missing_scenario_is_named(tmp_path: Path) -> None:
    path = _sweep(tmp_path, '[axes]\n"control.rate_hz" = [1.0]\n', tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match=r"scenario: .*no such file"):
        load_sweep(path)


def test_the_grid_is_every_combination_once_per_seed_the_nominal_first(tmp_path: Path) -> None:
    path = _sweep(
        tmp_path,
        "seeds = [7, 8]\n[axes]\n"
        '"control.rate_hz" = [1000.0, 500.0, 250.0]\n'
        '"faults.0.delay_us" = { start = 0, stop = 300, num = 4 }\n',
    )
    sweep = load_sweep(path)
    assert sweep.axis("faults.0.delay_us").values == (0, 100, 200, 300)  # integers stay so
    points = sweep.points()
    assert len(points) == 3 * 4 * 2
    combos = [(p.values["control.rate_hz"], p.values["faults.0.delay_us"], p.seed) for p in points]
    assert combos == list(itertools.product((1000.0, 500.0, 250.0), (0, 100, 200, 300), (7, 8)))
    assert points[0].values == sweep.nominal
    assert len({p.name for p in points}) == len(points)


def test_samples_are_distinct_points_of_the_grid_drawn_reproducibly(tmp_path: Path) -> None:
    body = 'samples = 7\nsample_seed = 3\n[axes]\n"control.rate_hz" = [1000.0, 500.0, 250.0]\n'
    body += '"controller.params.R" = [[1, 1, 1], [2, 2, 2], [5, 5, 5], [9, 9, 9]]\n'
    sweep = load_sweep(_sweep(tmp_path, body))
    points = sweep.points()
    assert len(points) == 7
    assert points[0].values == sweep.nominal
    grid = [
        {"control.rate_hz": r, "controller.params.R": q}
        for r in (1000.0, 500.0, 250.0)
        for q in ([1, 1, 1], [2, 2, 2], [5, 5, 5], [9, 9, 9])
    ]
    keys = [repr(sorted(p.values.items())) for p in points]
    assert len(set(keys)) == 7  # without replacement: no run twice
    for p in points:
        assert dict(p.values) in grid
    again = load_sweep(_sweep(tmp_path, body)).points()
    assert [p.values for p in again] == [p.values for p in points]
    other = load_sweep(_sweep(tmp_path, body.replace("sample_seed = 3", "sample_seed = 4")))
    assert [p.values for p in other.points()] != [p.values for p in points]
    with pytest.raises(ConfigError, match=r"samples: \(=13\) is more than the grid's 12"):
        load_sweep(_sweep(tmp_path, body.replace("samples = 7", "samples = 13")))


def test_a_point_is_the_variant_flattened_with_its_keys_and_seed(tmp_path: Path) -> None:
    import tomli_w

    body = (
        'variant = "servo_paper"\nseeds = [11]\n'
        '[set]\n"control.duration_s" = 2.0\n'
        '[axes]\n"faults.0.delay_us" = [0.0, 400.0]\n"design.drive.gear_ratio" = [50.0, 45.0]\n'
        '[[faults]]\nkind = "delay"\nat_s = 0.0\nnode = 1\nframes = "tpdo"\njitter = "uniform"\n'
        "jitter_us = 0.0\n"
    )
    sweep = load_sweep(_sweep(tmp_path, body))
    point = Point(3, {"faults.0.delay_us": 400.0, "design.drive.gear_ratio": 45.0}, 11)
    doc = point_scenario(sweep, point)
    path = tmp_path / "point.toml"
    path.write_text(tomli_w.dumps(doc))
    scenario = load_scenario(path)
    (v,) = scenario.variants
    assert v.name == "servo_paper"
    assert v.labels == {"case": 1, "drives": "servo", "gain": "paper"}
    assert v.controller.params["gain"] == "paper"  # the variant's own override is kept
    assert v.control.duration_s == 2.0
    (fault,) = v.faults
    assert fault.kind == "delay"
    assert fault.params["delay_us"] == 400.0
    assert fault.seed == 11
    assert v.design is not None
    assert {d.gear_ratio for d in v.design.drives} == {45.0}
    assert {d.gear_ratio for d in v.plant.drives} == {50.0}  # the plant itself is left alone


def test_a_relative_controller_file_is_made_absolute(tmp_path: Path) -> None:
    (tmp_path / "laws").mkdir()
    scenario = tmp_path / "mine.toml"
    scenario.write_text(
        GYMNAST.read_text().replace('class = "lqr"', 'class = "laws/mine.py:Law"', 1)
    )
    sweep = load_sweep(_sweep(tmp_path, '[axes]\n"control.rate_hz" = [1000.0]\n', scenario))
    doc = point_scenario(sweep, sweep.points()[0])
    assert doc["controller"]["class"] == f"{(tmp_path / 'laws' / 'mine.py').resolve()}:Law"


def test_keys_that_do_not_fit_the_scenario_are_named() -> None:
    data = {"faults": [{"kind": "delay"}], "control": {"rate_hz": 1.0}}
    with pytest.raises(ConfigError, match=r"w: faults.2: no such entry \(the list has 1"):
        set_dotted(data, "faults.2.delay_us", 5.0, "w")
    with pytest.raises(ConfigError, match=r"w: control.rate_hz: \(=1.0\) is not a table"):
        set_dotted(data, "control.rate_hz.x", 5.0, "w")
    set_dotted(data, "design.drive.motor.J", 2e-3, "w")
    assert data["design"] == {"drive": {"motor": {"J": 2e-3}}}


def test_seeds_without_faults_are_refused(tmp_path: Path) -> None:
    sweep = load_sweep(_sweep(tmp_path, 'seeds = [1]\n[axes]\n"control.rate_hz" = [1000.0]\n'))
    with pytest.raises(ConfigError, match="seeds: the variant has no"):
        point_scenario(sweep, sweep.points()[0])
