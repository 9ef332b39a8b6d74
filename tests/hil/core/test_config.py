"""Scenario loading: every problem named with its file and key."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.core.config import load_scenario
from hil.core.errors import ConfigError

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"

BASE = """
name = "t"
[control]
rate_hz = 500.0
duration_s = 0.1
[plant]
mechanism = "shaft"
[controller]
class = "fuzzy_pid"
"""


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_scenarios_load(path: Path) -> None:
    sc = load_scenario(path)
    assert sc.variants
    assert sc.name == path.stem


def test_variants_merge_over_the_base() -> None:
    sc = load_scenario(SCENARIOS / "gymnast_case1.toml")
    by_name = {v.name: v for v in sc.variants}
    assert by_name["ideal_paper"].plant.drives[0].kind == "ideal"
    assert by_name["servo_paper"].plant.drives[0].kind == "servo"
    assert by_name["servo_paper"].plant.drives[0].gear_ratio == 50.0
    assert by_name["servo_coupled"].controller.params["gain"] == "design"
    assert by_name["servo_paper"].controller.params["gain"] == "paper"
    assert by_name["servo_paper"].controller.params["Q"][0] == 1000  # kept from the base


def test_minimal_scenario_defaults(tmp_path: Path) -> None:
    v = load_scenario(_write(tmp_path, BASE)).variants[0]
    assert v.control.cycles == 50
    assert v.plant.drives[0].kind == "servo"
    assert v.control.max_missing_cycles == 3
    assert v.control.on_fault == "stop"
    text = BASE.replace("rate_hz = 500.0", 'rate_hz = 500.0\non_fault = "recover"')
    assert load_scenario(_write(tmp_path, text)).variants[0].control.on_fault == "recover"


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        ("colour = 'red'\n" + BASE, r"unknown key\(s\) colour"),
        (BASE + "colour = 'red'\n", r"unknown key\(s\) controller\.colour"),
        (
            BASE.replace("rate_hz = 500.0", "rate_hz = 500.0\nrate = 3"),
            r"unknown key\(s\) control\.rate\b",
        ),
        (BASE.replace("rate_hz = 500.0", "rate_hz = nan"), r"control\.rate_hz: must be finite"),
        (BASE.replace("rate_hz = 500.0", "rate_hz = -5.0"), r"control\.rate_hz.*must be >= 1"),
        (
            BASE.replace("rate_hz = 500.0", "rate_hz = 500.0\nmax_missing_cycles = -1"),
            r"control\.max_missing_cycles.*must be >= 0",
        ),
        (
            BASE.replace("rate_hz = 500.0", "rate_hz = 500.0\nmax_missing_cycles = 2.5"),
            r"control\.max_missing_cycles: must be an integer",
        ),
        (
            BASE.replace("rate_hz = 500.0", 'rate_hz = 500.0\non_fault = "retry"'),
            r"control\.on_fault.*must be one of stop, continue, recover",
        ),
        (
            BASE.replace('mechanism = "shaft"', 'mechanism = "robot"'),
            r"plant\.mechanism.*must be one of",
        ),
        (
            BASE + "[plant.drive]\ngear_ratio = -2.0\n",
            r"plant\.drives\[0\]\.gear_ratio.*must be > 0",
        ),
        (BASE + "[plant.drive]\nmotor = { J = -1.0 }\n", r"plant\.drives\[0\]\.motor\.J"),
        (BASE + "[[variants]]\nname = 'a'\nplant.drive.kind = 'magic'\n", r"variant 'a'.*kind"),
        (
            BASE + "[[variants]]\nname = 'a'\n[[variants]]\nname = 'a'\n",
            r"variants\[1\]\.name: 'a' is used twice",
        ),
        ("name = [", "not valid TOML"),
    ],
)
def test_bad_scenarios_name_the_key(tmp_path: Path, edit: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        load_scenario(_write(tmp_path, edit))
    assert str(tmp_path / "s.toml") in str(err.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="scenario file not found"):
        load_scenario(tmp_path / "nope.toml")


def test_the_default_scenario_is_the_shipped_motor_step() -> None:
    """``hil run`` and ``hil simulate`` without a scenario find the shipped one."""
    from hil.core.config import default_scenario_path, scenario_dir

    assert scenario_dir() == SCENARIOS
    assert default_scenario_path() == SCENARIOS / "motor_step.toml"
    assert load_scenario(default_scenario_path()).name == "motor_step"
