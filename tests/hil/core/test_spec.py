"""``[spec] recovered_within_s``: the slowest recovery of a report's incidents, judged."""

from __future__ import annotations

from typing import Any

import pytest

from hil.core.errors import ConfigError
from hil.core.spec import check_spec, slowest_recovery, verdicts


def _report(recovered: list[tuple[int, float]], incidents: int = 2) -> dict[str, Any]:
    return {
        "incidents": [{"node": 1, "cause": "emcy"} for _ in range(incidents)],
        "recovered": [{"incident": i, "after_s": a} for i, a in recovered],
    }


def test_recovered_within_s_judges_the_slowest_recovery() -> None:
    spec = check_spec({"recovered_within_s": 0.1}, "scenario.toml")
    (v,) = verdicts(spec, _report([(0, 0.02), (1, 0.08)]))
    assert (v["target"], v["value"], v["pass"]) == ("recovered_within_s", 0.08, True)
    (v,) = verdicts(spec, _report([(0, 0.02), (1, 0.12)]))
    assert (v["value"], v["pass"]) == (0.12, False)


def test_an_incident_not_recovered_fails_recovered_within_s() -> None:
    report = _report([(0, 0.02)])
    assert slowest_recovery(report) is None
    (v,) = verdicts({"recovered_within_s": 1.0}, report)
    assert (v["value"], v["pass"]) == (None, False)


def test_no_incident_passes_and_a_run_without_nodes_is_not_judged() -> None:
    (v,) = verdicts({"recovered_within_s": 0.0}, _report([], incidents=0))
    assert (v["value"], v["pass"]) == (0.0, True)
    assert verdicts({"recovered_within_s": 0.1}, {"metrics": []}) == []  # offline: no incidents


def test_recovered_within_s_must_be_a_number() -> None:
    with pytest.raises(ConfigError, match=r"spec\.recovered_within_s: must be a finite number"):
        check_spec({"recovered_within_s": "soon"}, "scenario.toml")
