"""``benchmarks/readme_figures.py``: its tables go between the README's markers, nowhere else.

The figures themselves are checked by running the script with ``--check`` (CI, ``.ci/run``): it
runs every shipped scenario, minutes of work; here only the README plumbing is tested.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[2]


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "readme_figures", REPO / "benchmarks" / "readme_figures.py"
    )
    assert spec is not None
    assert spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_tables_replace_only_their_blocks() -> None:
    rf = _script()
    text = (
        "intro\n"
        "<!-- readme_figures:offline (written by x) -->\n| old |\n"
        "<!-- /readme_figures:offline -->\n"
        "middle\n"
        "<!-- readme_figures:lockstep (written by x) -->\n| old |\n"
        "<!-- /readme_figures:lockstep -->\nend\n"
    )
    new = rf.with_tables(text, {"offline": "| a |\n| b |", "lockstep": "| c |"})
    assert new == text.replace("| old |", "| a |\n| b |", 1).replace("| old |", "| c |", 1)
    assert rf.with_tables(new, {"offline": "| a |\n| b |", "lockstep": "| c |"}) == new


def test_a_missing_block_is_an_error() -> None:
    rf = _script()
    with pytest.raises(SystemExit, match="no block for the lockstep table"):
        rf.with_tables(
            "<!-- readme_figures:offline x -->\n\n<!-- /readme_figures:offline -->",
            {"lockstep": "t"},
        )


def test_the_readme_has_both_blocks() -> None:
    rf = _script()
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    for name in rf.TABLES + rf.SLOW_TABLES:
        assert rf._block(name).search(readme), name
