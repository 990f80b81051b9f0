"""F1, mean ± SD across participants, the HS timing inclusion / N/I rule, percent reductions."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from gaittools.metrics import (
    NOT_INTERPRETABLE,
    f1_score,
    group_mean_sd,
    percent_reduction,
    timing_error_group,
)


def test_f1_hand_computed():
    assert f1_score(10, 0, 0) == 1.0
    assert f1_score(0, 3, 4) == 0.0
    assert f1_score(8, 2, 2) == pytest.approx(16 / 20)
    assert f1_score(1, 1, 1) == 0.5  # exactly the inclusion boundary
    assert f1_score(np.int64(3), 1, 0) == pytest.approx(6 / 7)


@pytest.mark.parametrize("tp, fp, fn, match", [(0, 0, 0, "F1 undefined"), (-1, 0, 0, "tp: expected a non-negative integer"),
                                               (1, 0.5, 0, "fp: expected"), (1, 0, True, "fn: expected")])
def test_f1_bad_counts(tp, fp, fn, match):
    with pytest.raises(ValueError, match=match):
        f1_score(tp, fp, fn)


def test_group_mean_sd_uses_sample_sd():
    g = group_mean_sd([2.0, 4.0, 6.0])
    assert g == {"mean": 4.0, "sd": 2.0, "n": 3}  # ddof = 1: sqrt((4 + 0 + 4) / 2)
    assert group_mean_sd([2.0, 4.0, 6.0], ddof=0)["sd"] == pytest.approx(math.sqrt(8 / 3))
    assert group_mean_sd([3.5]) == {"mean": 3.5, "sd": None, "n": 1}
    with pytest.raises(ValueError, match="no participant values"):
        group_mean_sd([])
    with pytest.raises(ValueError, match="non-finite participant value"):
        group_mean_sd([1.0, np.nan])


def test_timing_inclusion_rule_f1_at_least_half():
    timing = [20.0, 30.0, 100.0, 40.0]
    f1 = [0.9, 0.5, 0.49, 0.7]
    g = timing_error_group(timing, f1)
    assert g["included"] == [True, True, False, True]
    assert g["n"] == 3 and g["status"] == "ok"
    assert g["mean"] == pytest.approx(30.0)
    assert g["sd"] == pytest.approx(10.0)


def test_timing_not_interpretable_with_fewer_than_two():
    g = timing_error_group([25.0, 80.0, np.nan], [0.8, 0.3, 0.0])
    assert g["n"] == 1 and g["status"] == NOT_INTERPRETABLE == "N/I"
    assert g["mean"] is None and g["sd"] is None
    g = timing_error_group([np.nan, np.nan], [0.0, 0.0])
    assert g["n"] == 0 and g["status"] == "N/I"
    g = timing_error_group([25.0, 35.0], [0.8, 0.6])
    assert g["n"] == 2 and g["status"] == "ok" and g["mean"] == pytest.approx(30.0)


def test_timing_bad_input():
    with pytest.raises(ValueError, match="mismatched lengths: timing_ms=2, f1=1"):
        timing_error_group([1.0, 2.0], [0.9])
    with pytest.raises(ValueError, match="F1 >= min_f1 has no finite timing"):
        timing_error_group([np.nan, 2.0], [0.9, 0.9])


def test_percent_reduction_is_mean_of_participant_wise_reductions():
    before = pd.Series({"S01": 10.0, "S02": 20.0, "S03": 4.0})
    after = pd.Series({"S02": 5.0, "S01": 8.0, "S03": 4.2})  # order does not matter
    r = percent_reduction(before, after)
    per = {"S01": 20.0, "S02": 75.0, "S03": -5.0}
    assert r["per_participant"] == pytest.approx(per)
    assert r["mean_pct"] == pytest.approx(np.mean(list(per.values())))
    assert r["min_pct"] == pytest.approx(-5.0) and r["max_pct"] == pytest.approx(75.0)
    assert r["n"] == 3
    # not the reduction of the group means
    assert r["mean_pct"] != pytest.approx(100 * (before.mean() - after.mean()) / before.mean())


def test_percent_reduction_inputs():
    r = percent_reduction({"S01": 2.0, "S02": 4.0}, {"S01": 1.0, "S02": 1.0})
    assert r["mean_pct"] == pytest.approx(62.5)
    r = percent_reduction([2.0, 4.0], [1.0, 1.0])
    assert r["mean_pct"] == pytest.approx(62.5)
    with pytest.raises(ValueError, match="different participants"):
        percent_reduction({"S01": 1.0}, {"S02": 1.0})
    with pytest.raises(ValueError, match="before: must be > 0"):
        percent_reduction({"S01": 0.0}, {"S01": 1.0})
    with pytest.raises(ValueError, match="after: non-finite value"):
        percent_reduction({"S01": 1.0}, {"S01": np.nan})
    with pytest.raises(ValueError, match="no participants"):
        percent_reduction({}, {})
