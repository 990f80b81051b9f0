"""Circular error, cycle RMSE (%GC) and cycle R²: properties and hand-computed cases."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaittools.conventions import decode_phase, encode_phase
from gaittools.metrics import circular_error, cycle_r2, cycle_rmse_pct
from gaittools.metrics._phase import _circular_error

phase = st.floats(min_value=0.0, max_value=1.0, exclude_max=True, allow_nan=False)
FAST = settings(max_examples=60, deadline=None)


# --- circular error: properties ------------------------------------------------------------------
@FAST
@given(a=phase, b=phase)
def test_circular_error_symmetric_and_bounded(a, b):
    d_ab = circular_error([a], [b])[0]
    d_ba = circular_error([b], [a])[0]
    assert d_ab == d_ba
    assert 0.0 <= d_ab <= 0.5


@FAST
@given(a=phase, b=phase)
def test_circular_error_zero_iff_equal(a, b):
    d = circular_error([a], [b])[0]
    assert (d == 0.0) == (a == b)


@FAST
@given(a=phase, b=phase, k=st.integers(-5, 5), m=st.integers(-5, 5))
def test_circular_error_invariant_to_whole_cycles(a, b, k, m):
    d = circular_error([a], [b])[0]
    d_shift = circular_error([a + k], [b + m])[0]
    assert d_shift == pytest.approx(d, abs=1e-12)


@FAST
@given(a=phase, b=phase)
def test_circular_error_is_the_papers_formula_on_unit_interval(a, b):
    # the paper: d = min(|τ̂ − τ|, 1 − |τ̂ − τ|) for τ, τ̂ in [0, 1)
    expected = min(abs(a - b), 1.0 - abs(a - b))
    assert circular_error([a], [b])[0] == expected


def test_circular_error_wraparound_hand_computed():
    # τ = 0.99, τ̂ = 0.01 is 2 %GC, not 98
    assert 100 * circular_error([0.01], [0.99])[0] == pytest.approx(2.0)
    assert 100 * circular_error([0.99], [0.01])[0] == pytest.approx(2.0)
    assert circular_error([0.75], [0.25])[0] == pytest.approx(0.5)
    assert circular_error([0.3], [0.1])[0] == pytest.approx(0.2)


def test_circular_error_from_decoded_sincos_wraps():
    s, c = encode_phase(np.array([0.99, 0.01]))
    tau = decode_phase(s, c)
    assert 100 * circular_error(tau[1:], tau[:1])[0] == pytest.approx(2.0)


@pytest.mark.parametrize(
    "tau_hat, tau, match",
    [
        ([0.1, np.nan], [0.1, 0.2], "tau_hat: 1 non-finite"),
        ([0.1, 0.2], [np.inf, 0.2], "tau: 1 non-finite"),
        ([0.1, 0.2], [0.1], "mismatched lengths: tau_hat=2, tau=1"),
        ([], [], "tau_hat: empty input"),
        ([[0.1]], [[0.1]], "tau_hat: expected a 1-D array"),
    ],
)
def test_circular_error_bad_input(tau_hat, tau, match):
    with pytest.raises(ValueError, match=match):
        circular_error(tau_hat, tau)


# --- cycle RMSE --------------------------------------------------------------------------------
def _cycles(durations_samples):
    """Linear truth phase of consecutive cycles of the given lengths (samples)."""
    tau = np.concatenate([np.arange(n) / n for n in durations_samples])
    cycle = np.repeat(np.arange(len(durations_samples)), durations_samples)
    return tau, cycle


@FAST
@given(delta=st.floats(min_value=0.0, max_value=1.0, exclude_max=True), lengths=st.lists(st.integers(2, 150), min_size=1, max_size=4))
def test_rmse_of_constant_offset(delta, lengths):
    tau, cycle = _cycles(lengths)
    tau_hat = np.mod(tau + delta, 1.0)
    rmse = cycle_rmse_pct(tau_hat, tau, cycle=cycle)
    assert len(rmse) == len(lengths)
    np.testing.assert_allclose(rmse.to_numpy(), 100 * min(delta, 1 - delta), atol=1e-9)


@FAST
@given(lengths=st.lists(st.integers(3, 150), min_size=1, max_size=4))
def test_rmse_zero_and_r2_one_for_perfect_prediction(lengths):
    # (3+ samples: with 2 samples at τ = 0, 0.5 the true sine is constant and R² undefined)
    tau, cycle = _cycles(lengths)
    s, c = encode_phase(tau)
    assert np.all(cycle_rmse_pct(tau, tau, cycle=cycle).to_numpy() == 0.0)
    r2 = cycle_r2(s, c, s, c, cycle=cycle)
    np.testing.assert_array_equal(r2["r2"].to_numpy(), 1.0)


def test_rmse_hand_computed_per_cycle():
    # cycle "a": errors 0.02 (wrapped) and 0.0 → 100·sqrt(0.0004/2); cycle "b": 0.1 and 0.3
    tau = np.array([0.99, 0.5, 0.2, 0.6])
    tau_hat = np.array([0.01, 0.5, 0.1, 0.3])
    rmse = cycle_rmse_pct(tau_hat, tau, cycle=["a", "a", "b", "b"])
    assert list(rmse.index) == ["a", "b"]
    assert rmse["a"] == pytest.approx(100 * np.sqrt(0.02**2 / 2))
    assert rmse["b"] == pytest.approx(100 * np.sqrt((0.1**2 + 0.3**2) / 2))


def test_rmse_labels_need_not_be_contiguous_or_sorted():
    tau = np.array([0.1, 0.2, 0.3, 0.4])
    tau_hat = np.array([0.2, 0.2, 0.3, 0.6])
    rmse = cycle_rmse_pct(tau_hat, tau, cycle=[7, 3, 7, 3])
    assert list(rmse.index) == [3, 7]
    assert rmse[7] == pytest.approx(100 * np.sqrt(0.1**2 / 2))
    assert rmse[3] == pytest.approx(100 * np.sqrt(0.2**2 / 2))


def test_empty_cycle_raises():
    cycle = pd.Categorical([0, 0, 2], categories=[0, 1, 2])
    with pytest.raises(ValueError, match=r"empty cycle\(s\) with no samples: \[1\]"):
        cycle_rmse_pct([0.1, 0.2, 0.3], [0.1, 0.2, 0.3], cycle=cycle)


def test_rmse_bad_input():
    with pytest.raises(ValueError, match="mismatched lengths: cycle=2, samples=3"):
        cycle_rmse_pct([0.1, 0.2, 0.3], [0.1, 0.2, 0.3], cycle=[0, 0])
    with pytest.raises(ValueError, match="cycle: missing cycle label"):
        cycle_rmse_pct([0.1, 0.2], [0.1, 0.2], cycle=[0.0, np.nan])
    with pytest.raises(ValueError, match="tau: 1 non-finite"):
        cycle_rmse_pct([0.1, 0.2], [0.1, np.nan], cycle=[0, 0])


# --- cycle R² ----------------------------------------------------------------------------------
def test_r2_hand_computed_mean_of_sin_and_cos():
    sin = np.array([0.0, 1.0, 0.0, -1.0])
    cos = np.array([1.0, 0.0, -1.0, 0.0])
    sin_hat = sin + np.array([0.1, -0.1, 0.1, -0.1])
    cos_hat = cos + np.array([0.0, 0.2, 0.0, 0.0])
    r2 = cycle_r2(sin_hat, cos_hat, sin, cos, cycle=np.zeros(4))
    r2_sin = 1 - 0.04 / 2.0  # SS_res = 4·0.01, SS_tot = Σ(sin − 0)² = 2
    r2_cos = 1 - 0.04 / 2.0
    assert r2["r2_sin"].iloc[0] == pytest.approx(r2_sin)
    assert r2["r2_cos"].iloc[0] == pytest.approx(r2_cos)
    assert r2["r2"].iloc[0] == pytest.approx((r2_sin + r2_cos) / 2)


def test_r2_is_per_cycle_not_pooled():
    # a per-cycle mean is removed: an offset prediction that is perfect in shape is still penalized
    tau, cycle = _cycles([50, 80])
    s, c = encode_phase(tau)
    r2 = cycle_r2(s + 0.5, c, s, c, cycle=cycle)
    # SS_res/SS_tot for sin per cycle = n·0.25 / (n/2) = 0.5 → R²_sin = 0.5, R²_cos = 1
    np.testing.assert_allclose(r2["r2_sin"].to_numpy(), 0.5, atol=1e-9)
    np.testing.assert_allclose(r2["r2"].to_numpy(), 0.75, atol=1e-9)


def test_r2_undefined_for_single_sample_cycle():
    s, c = encode_phase(np.array([0.1, 0.3, 0.3]))
    with pytest.raises(ValueError, match=r"R² undefined for cycle\(s\) \[1\].*'sin'"):
        cycle_r2(s, c, s, c, cycle=[0, 0, 1])


def test_r2_bad_input():
    with pytest.raises(ValueError, match="mismatched lengths: sin_hat=3, cos_hat=2"):
        cycle_r2([0.0, 1.0, 0.0], [1.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, -1.0], cycle=[0, 0, 0])
    with pytest.raises(ValueError, match="cos_hat: 1 non-finite"):
        cycle_r2([0.0, 1.0], [np.nan, 0.0], [0.0, 1.0], [1.0, 0.0], cycle=[0, 0])


def test_private_circular_error_matches_public():
    rng = np.random.default_rng(1)
    a, b = rng.random(1000), rng.random(1000)
    np.testing.assert_array_equal(_circular_error(tau_hat=a, tau=b), circular_error(a, b))
