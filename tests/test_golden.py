"""Every shipped scenario and variant, run in lockstep, puts the same frames on the bus and reports
the same figures as recorded in ``tests/data/golden_runs.json`` (see ``tests/golden.py``).

A change that moves code must leave these alone; a change meant to move a figure or a frame writes
the file again (``python tests/golden.py --write``) in a commit that says why.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from typing import Any

import pytest


def _load_golden() -> Any:
    """``tests/golden.py``, a script beside the tests (not a package on the path)."""
    spec = importlib.util.spec_from_file_location(
        "hil_tests_golden", Path(__file__).with_name("golden.py")
    )
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


golden_runs = _load_golden()
CASES = golden_runs.cases()


@pytest.fixture(scope="module")
def golden() -> dict[str, object]:
    return dict(json.loads(golden_runs.GOLDEN.read_text()))


def test_every_shipped_scenario_and_variant_has_a_golden_run(golden: dict[str, object]) -> None:
    assert sorted(golden) == sorted(c.name for c in CASES)


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_lockstep_run_matches_its_golden_frames_and_figures(
    tmp_path: Path, golden: dict[str, object], case: Any
) -> None:
    got = golden_runs.run_case(case, tmp_path / "run")
    want = golden[case.name]
    diff = list(golden_runs.differences(want, got, case.name))
    assert not diff, "\n".join(diff[:30])
