"""The summaries: which variant rejects a load better (:func:`disturbance_comparison`)."""

from __future__ import annotations

from typing import Any

import pytest

from hil.results.summary import disturbance_comparison


def _rec(peak: float, recovery: float | None, fault: int = 0, joint: str = "q1") -> dict[str, Any]:
    return {"fault": fault, "joint": joint, "peak_deviation": peak, "recovery_time_s": recovery}


def test_the_variant_best_by_both_figures_rejects_better() -> None:
    c = disturbance_comparison(
        {"a": [_rec(0.3, 0.2)], "b": [_rec(-0.1, 0.1)], "c": [_rec(0.2, 0.15)]}
    )
    assert c["by_peak_deviation"] == "b"  # |−0.1| is the smallest
    assert c["by_recovery_time"] == "b"
    assert c["better"] == "b"
    assert c["variants"]["b"] == {"peak_deviation_rad": 0.1, "recovery_time_s": 0.1}
    assert c["text"].startswith("b rejects the load better")


def test_figures_that_disagree_name_no_better_variant() -> None:
    c = disturbance_comparison({"a": [_rec(0.1, 0.3)], "b": [_rec(0.2, 0.1)]})
    assert (c["by_peak_deviation"], c["by_recovery_time"], c["better"]) == ("a", "b", None)
    assert "a has the smallest peak deviation, b the fastest recovery" in c["text"]


def test_a_variant_that_never_recovers_ranks_last_and_every_joint_counts() -> None:
    c = disturbance_comparison(
        {
            "stuck": [_rec(0.05, None)],
            "slow": [_rec(0.1, 0.1, joint="q1"), _rec(0.3, 0.4, joint="q2")],
        }
    )
    assert c["by_recovery_time"] == "slow"
    assert c["variants"]["slow"] == {"peak_deviation_rad": 0.3, "recovery_time_s": 0.4}
    assert c["variants"]["stuck"]["recovery_time_s"] is None


def test_only_the_named_fault_is_compared_and_a_missing_record_is_named() -> None:
    recs = {"a": [_rec(0.1, 0.1, fault=0), _rec(9.0, 9.0, fault=1)], "b": [_rec(0.2, 0.2)]}
    assert disturbance_comparison(recs, fault=0)["variants"]["a"]["peak_deviation_rad"] == 0.1
    with pytest.raises(ValueError, match="variant 'b' has no disturbance record"):
        disturbance_comparison(recs, fault=1)
    with pytest.raises(ValueError, match="no variant"):
        disturbance_comparison({})
