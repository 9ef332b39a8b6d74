"""Every shipped scenario and variant, run in lockstep, puts the same frames on the bus and reports
the same figures as recorded in ``tests/data/golden_runs.json`` (see ``tests/golden.py``).

A change that moves code must leave these alone; a change meant to move a figure or a frame writes
the file again (``python tests/golden.py --write``) in a commit that says why.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from golden import GOLDEN, Case, cases, differences, run_case

CASES = cases()


@pytest.fixture(scope="module")
def golden() -> dict[str, object]:
    return dict(json.loads(GOLDEN.read_text()))


def test_every_shipped_scenario_and_variant_has_a_golden_run(golden: dict[str, object]) -> None:
    assert sorted(golden) == sorted(c.name for c in CASES)


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_lockstep_run_matches_its_golden_frames_and_figures(
    tmp_path: Path, golden: dict[str, object], case: Case
) -> None:
    got = run_case(case, tmp_path / "run")
    want = golden[case.name]
    diff = list(differences(want, got, case.name))
    assert not diff, "\n".join(diff[:30])
