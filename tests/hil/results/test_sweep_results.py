"""A sweep's margins and tables (hil/results/sweep.py), on rows made by hand: each margin is read
on its axis's line through the nominal point, on each side, every seed counted."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from hil.results.sweep import margins, row_of, write_tables


def _row(d: float, j: float, passed: bool, seed: int | None = None) -> dict[str, Any]:
    return {"axis.d": d, "axis.j": j, "seed": seed, "passed": passed, "point": f"p{d}-{j}-{seed}"}


NOMINAL = {"d": 0.0, "j": 0.0}


def test_the_margin_is_the_last_value_before_the_first_failure_on_the_nominal_line() -> None:
    rows = [
        _row(0.0, 0.0, True),
        _row(100.0, 0.0, True),
        _row(200.0, 0.0, False),
        _row(300.0, 0.0, True),  # passes again: not monotone
        _row(500.0, 0.0, False),
        # off the line (j not nominal): ignored for d's margin, even where it would change it
        _row(100.0, 100.0, False),
        _row(200.0, 100.0, True),
        _row(0.0, 100.0, True),
    ]
    (up,) = margins(rows, "d", NOMINAL)
    assert (up.side, up.last_pass, up.first_fail, up.passes_again) == ("up", 100.0, 200.0, [300.0])
    assert "not monotone" in up.describe()
    (j_up,) = margins(rows, "j", NOMINAL)
    assert (j_up.last_pass, j_up.first_fail) == (100.0, None)
    assert j_up.describe().startswith(">= 100.0")


def test_every_seed_must_pass_and_both_sides_have_a_margin() -> None:
    rows = [
        _row(1.0, 0.0, True, 1),
        _row(1.0, 0.0, True, 2),
        _row(2.0, 0.0, True, 1),
        _row(2.0, 0.0, False, 2),  # one seed fails: 2.0 fails
        _row(0.5, 0.0, True, 1),
        _row(0.5, 0.0, True, 2),
        _row(0.25, 0.0, False, 1),
        _row(0.25, 0.0, True, 2),
    ]
    found = {m.side: m for m in margins(rows, "d", {"d": 1.0, "j": 0.0})}
    assert (found["up"].last_pass, found["up"].first_fail) == (1.0, 2.0)
    assert (found["down"].last_pass, found["down"].first_fail) == (0.5, 0.25)


def test_a_failing_nominal_point_leaves_every_margin_undefined() -> None:
    rows = [_row(0.0, 0.0, False), _row(100.0, 0.0, True)]
    (m,) = margins(rows, "d", NOMINAL)
    assert m.last_pass is None
    assert "nominal value 0.0 fails" in m.describe()


def test_a_crashed_point_is_a_row_with_its_error() -> None:
    row = row_of(
        {"d": 5.0},
        None,
        "p0001",
        {"report": None, "error": "hil run was killed by SIGKILL", "exit_status": -9},
    )
    assert (row["outcome"], row["passed"], row["error"]) == (
        "failed",
        False,
        "hil run was killed by SIGKILL",
    )
    assert row["axis.d"] == 5.0


def test_the_tables_hold_every_row_and_column(tmp_path: Path) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    report = {
        "outcome": "ok",
        "metrics": [
            {"kind": "step", "joint": "shaft", "controller": "c", "overshoot_pct": 12.5, "case": 1}
        ],
        "verdicts": [
            {"target": "overshoot_pct_max", "value": 12.5, "pass": True},
            {"target": "deadline_misses_max", "value": 0, "pass": True},
        ],
    }
    rows = [
        row_of({"Q": [1, 2]}, 3, "p0000", {"report": report, "exit_status": 0}, labels=["case"]),
        row_of({"Q": [4, 5]}, 3, "p0001", {"report": None, "error": "boom", "exit_status": 1}),
    ]
    assert "metric.step.shaft.case" not in rows[0]  # a label, not a figure
    write_tables(tmp_path, rows, ["Q"])
    table = pq.read_table(tmp_path / "sweep.parquet").to_pylist()
    assert [r["axis.Q"] for r in table] == [[1, 2], [4, 5]]
    assert table[0]["metric.step.shaft.overshoot_pct"] == 12.5
    assert table[1]["metric.step.shaft.overshoot_pct"] is None
    assert table[0]["verdict.overshoot_pct_max"] is True
    assert table[0]["value.deadline_misses_max"] == 0
    assert [r["outcome"] for r in table] == ["ok", "failed"]
    assert table[1]["error"] == "boom"
    csv_lines = (tmp_path / "sweep.csv").read_text().splitlines()
    assert csv_lines[0].split(",")[:3] == ["axis.Q", "seed", "outcome"]
    assert csv_lines[1].startswith('"[1, 2]",3,ok')
