"""Heel-strike detection from the predicted phase (causal, streaming = batch) and optimal matching."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaittools.metrics import (
    DEFAULT_TOLERANCE_S,
    HeelStrikeDetector,
    detect_heel_strikes,
    match_events,
)
from gaittools.metrics._events import _apply_refractory, _reset_candidates

FS = 100.0
FAST = settings(max_examples=40, deadline=None)


def sawtooth(lengths_samples, start_phase=0.0):
    """Linear phase of consecutive cycles (cycles); heel strikes at the cumulative starts."""
    tau = np.concatenate([np.arange(n) / n for n in lengths_samples])
    hs = np.r_[0, np.cumsum(lengths_samples)[:-1]]
    return np.mod(tau + start_phase, 1.0), hs


def noisy_phase(rng, n_cycles=30, noise=0.03):
    """A jittery predicted phase with occasional spurious and multi-sample resets."""
    lengths = rng.integers(60, 160, n_cycles)
    tau, _ = sawtooth(lengths)
    tau = tau + noise * rng.standard_normal(tau.size)
    # spurious jumps: some backward, some through the wrap, some two-sample resets
    for i in rng.integers(5, tau.size - 5, 12):
        tau[i : i + rng.integers(1, 4)] += rng.choice([-0.6, 0.55, -0.3, 0.8])
    return np.mod(tau, 1.0)


# --- detection ---------------------------------------------------------------------------------
def test_sawtooth_resets_are_the_cycle_starts():
    tau, hs = sawtooth([100, 120, 90, 145, 80])
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=FS), hs[1:])


def test_slope_rule_gradual_decline_is_not_a_reset():
    # a fall of 0.8 cycle over 10 samples (−8 cycles/s) is a backward drift, not a reset
    tau = np.r_[np.linspace(0.1, 0.9, 50), np.linspace(0.9, 0.1, 11)[1:], np.linspace(0.1, 0.5, 20)]
    assert detect_heel_strikes(tau, sampling_rate_hz=FS).size == 0
    # the same fall in one sample is one
    tau = np.r_[np.linspace(0.1, 0.9, 50), np.linspace(0.1, 0.5, 20)]
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=FS), [50])


def test_amplitude_rule():
    ramp = np.linspace(0.2, 0.9, 70)
    # steep but only 0.4 cycle: a backward jump, not a heel strike
    tau = np.r_[ramp, ramp[-1] - 0.4 + np.linspace(0, 0.05, 10)]
    assert detect_heel_strikes(tau, sampling_rate_hz=FS).size == 0
    # 0.6 cycle in one sample: a wrap
    tau = np.r_[ramp, ramp[-1] - 0.6 + np.linspace(0, 0.05, 10)]
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=FS), [70])
    # a reset over two steep samples, 0.95 → 0.6 → 0.1: the event is where the drop reaches 0.5
    tau = np.r_[np.linspace(0.3, 0.95, 60), 0.6, 0.1, np.linspace(0.11, 0.3, 20)]
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=FS), [61])
    # min_amplitude is a parameter
    tau = np.r_[ramp, ramp[-1] - 0.4 + np.linspace(0, 0.05, 10)]
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=FS, min_amplitude=0.3), [70])


def test_refractory_rule():
    # resets 20 samples (0.2 s) apart: the second is suppressed with the 0.4 s default
    tau = np.r_[np.linspace(0.2, 0.95, 50), np.linspace(0.0, 0.9, 20), np.linspace(0.0, 0.5, 60)]
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=FS), [50])
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=FS, refractory_s=0.1), [50, 70])
    # exactly the refractory period apart (40 samples = 0.4 s) is allowed
    tau = np.r_[np.linspace(0.2, 0.95, 50), np.linspace(0.0, 0.9, 40), np.linspace(0.0, 0.5, 60)]
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=FS), [50, 90])


def test_refractory_counts_from_the_last_accepted_event():
    cand = np.array([0, 30, 50, 70, 95])
    # 0 kept, 30 suppressed, 50 kept (≥ 40 after 0), 70 suppressed, 95 kept
    np.testing.assert_array_equal(_apply_refractory(candidates=cand, min_gap=40), [0, 50, 95])


def test_threshold_scales_with_sampling_rate():
    tau, hs = sawtooth([200, 240])  # 200 Hz
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=200.0), hs[1:])


@pytest.mark.parametrize("seed", range(4))
def test_causal_truncating_the_future_keeps_past_events(seed):
    rng = np.random.default_rng(seed)
    tau = noisy_phase(rng)
    full = detect_heel_strikes(tau, sampling_rate_hz=FS)
    assert full.size > 10
    for m in rng.integers(2, tau.size, 25):
        part = detect_heel_strikes(tau[:m], sampling_rate_hz=FS)
        np.testing.assert_array_equal(part, full[full < m])


@pytest.mark.parametrize("seed", range(4))
def test_streaming_equals_batch(seed):
    rng = np.random.default_rng(100 + seed)
    tau = noisy_phase(rng, noise=0.05)
    kwargs = dict(slope_threshold_per_s=15.0, min_amplitude=0.45, refractory_s=0.35)
    batch = detect_heel_strikes(tau, sampling_rate_hz=FS, **kwargs)
    det = HeelStrikeDetector(sampling_rate_hz=FS, **kwargs)
    online = np.flatnonzero([det.update(x) for x in tau])
    np.testing.assert_array_equal(online, batch)
    assert det.n_samples_ == tau.size
    assert det.last_event_index_ == batch[-1]
    np.testing.assert_array_equal(HeelStrikeDetector(sampling_rate_hz=FS, **kwargs).detect(tau).hs_indices_, batch)


@FAST
@given(values=st.lists(st.floats(0.0, 1.0, exclude_max=True), min_size=0, max_size=120))
def test_streaming_equals_batch_on_arbitrary_sequences(values):
    tau = np.asarray(values, dtype=np.float64)
    det = HeelStrikeDetector(sampling_rate_hz=FS, refractory_s=0.05)
    online = np.flatnonzero([det.update(x) for x in tau]).astype(np.int64)
    np.testing.assert_array_equal(online, detect_heel_strikes(tau, sampling_rate_hz=FS, refractory_s=0.05))


def test_detector_reset_and_bad_input():
    det = HeelStrikeDetector()
    tau, hs = sawtooth([100, 100])
    assert [i for i, x in enumerate(tau) if det.update(x)] == [100]
    det.reset()
    assert det.n_samples_ == 0 and det.last_event_index_ is None
    assert not det.update(0.0)  # first sample has no predecessor
    with pytest.raises(ValueError, match="tau_hat: non-finite sample"):
        det.update(float("nan"))
    with pytest.raises(ValueError, match="tau_hat: 1 non-finite"):
        detect_heel_strikes([0.1, np.nan])
    with pytest.raises(ValueError, match="slope_threshold_per_s: expected a positive"):
        detect_heel_strikes([0.1, 0.2], slope_threshold_per_s=-20.0)
    with pytest.raises(ValueError, match=r"min_amplitude: expected a drop in \(0, 1\)"):
        HeelStrikeDetector(min_amplitude=1.5)
    with pytest.raises(ValueError, match="refractory_s"):
        detect_heel_strikes([0.1, 0.2], refractory_s=-1)
    with pytest.raises(ValueError, match="sampling_rate_hz"):
        detect_heel_strikes([0.1, 0.2], sampling_rate_hz=0)
    assert detect_heel_strikes([]).size == 0


def test_private_candidates_respect_stretch_boundaries():
    tau, _ = sawtooth([50, 50])
    first = np.zeros(tau.size, bool)
    first[50] = True  # a new stretch begins exactly at the reset: no predecessor, no event
    assert _reset_candidates(tau_hat=tau, sampling_rate_hz=FS, slope_threshold_per_s=20, min_amplitude=0.5,
                             stretch_first=first).size == 0


# --- matching ----------------------------------------------------------------------------------
def test_80_ms_boundary():
    assert match_events([1.079], [1.0]).tp == 1
    assert match_events([1.08], [1.0]).tp == 1  # "did not exceed 80 ms"
    assert match_events([0.92], [1.0]).tp == 1
    m = match_events([1.081], [1.0])
    assert (m.tp, m.fp, m.fn) == (0, 1, 1)
    # on a 10 ms grid computed from indices
    assert match_events([108 / FS], [100 / FS]).tp == 1
    assert match_events([109 / FS], [100 / FS]).tp == 0


def test_missed_and_false_heel_strike():
    ref = [1.0, 2.0, 3.0, 4.0]
    est = [1.02, 2.5, 2.97]  # 2.0 missed, 2.5 false, 4.0 missed
    m = match_events(est, ref)
    assert (m.tp, m.fp, m.fn) == (2, 1, 2)
    np.testing.assert_array_equal(m.pairs, [[0, 0], [2, 2]])
    np.testing.assert_allclose(m.abs_error_ms, [20.0, 30.0], atol=1e-9)
    np.testing.assert_allclose(m.delta_s, [0.02, -0.03], atol=1e-12)


def test_optimal_not_greedy():
    # closest-pair-first would take (1.00, 0.95) and leave 0.88 unmatched: 1 match. Optimal: 2.
    m = match_events([0.88, 1.00], [0.95, 1.06])
    assert m.tp == 2
    assert sorted(map(tuple, m.pairs.tolist())) == [(0, 0), (1, 1)]
    # estimate-order greedy (first estimate takes its nearest reference) loses a match too
    m = match_events([1.00, 1.07], [1.06, 0.99])
    assert m.tp == 2
    # among maximum matchings, the smallest total |Δt|
    m = match_events([1.00, 1.04], [1.02, 1.07])
    assert m.tp == 2 and float(np.abs(m.delta_s).sum()) == pytest.approx(0.05)


def test_one_to_one():
    m = match_events([1.0, 1.01, 1.02], [1.0])
    assert (m.tp, m.fp, m.fn) == (1, 2, 0)
    assert m.pairs.tolist() == [[0, 0]]
    m = match_events([1.0], [0.99, 1.0, 1.01])
    assert (m.tp, m.fp, m.fn) == (1, 0, 2)
    assert m.pairs.tolist() == [[0, 1]]


def test_unsorted_inputs_and_empties():
    m = match_events([3.0, 1.0, 2.0], [2.01, 0.99, 3.05])
    assert m.tp == 3
    assert m.pairs.tolist() == [[2, 0], [1, 1], [0, 2]]  # (est, ref), sorted by reference index
    for est, ref, counts in (([], [1.0], (0, 0, 1)), ([1.0], [], (0, 1, 0)), ([], [], (0, 0, 0))):
        m = match_events(est, ref)
        assert (m.tp, m.fp, m.fn) == counts and m.pairs.shape == (0, 2)


def test_match_bad_input():
    with pytest.raises(ValueError, match="est_times_s: 1 non-finite"):
        match_events([np.nan], [1.0])
    with pytest.raises(ValueError, match="ref_times_s: expected a 1-D array"):
        match_events([1.0], [[1.0]])
    with pytest.raises(ValueError, match="tolerance_s"):
        match_events([1.0], [1.0], tolerance_s=0)


def _brute_force(est, ref, tol):
    """Best (count, −cost) over all one-to-one matchings (tiny inputs only)."""
    best = (0, 0.0)
    for k in range(min(len(est), len(ref)), 0, -1):
        for es in itertools.combinations(range(len(est)), k):
            for rs in itertools.permutations(range(len(ref)), k):
                d = [abs(est[i] - ref[j]) for i, j in zip(es, rs)]
                if all(x <= tol + 1e-9 for x in d):
                    cost = sum(d)
                    if (k, -cost) > (best[0], -best[1]):
                        best = (k, cost)
        if best[0] == k:
            break
    return best


grid_times = st.lists(st.integers(0, 40), min_size=0, max_size=5).map(lambda xs: [x * 0.01 for x in xs])


@settings(max_examples=80, deadline=None)
@given(est=grid_times, ref=grid_times)
def test_matching_is_optimal_against_brute_force(est, ref):
    m = match_events(est, ref, tolerance_s=0.05)
    count, cost = _brute_force(est, ref, 0.05)
    assert m.tp == count
    assert float(np.abs(m.delta_s).sum()) == pytest.approx(cost, abs=1e-9)
    assert m.fp == len(est) - m.tp and m.fn == len(ref) - m.tp
    assert len(set(m.pairs[:, 0])) == m.tp and len(set(m.pairs[:, 1])) == m.tp
    assert np.all(np.abs(m.delta_s) <= 0.05 + 1e-9)


# --- detection + matching: identity and shifts ---------------------------------------------------
@settings(max_examples=15, deadline=None)
@given(k=st.integers(0, 8), lengths=st.lists(st.integers(80, 170), min_size=3, max_size=8))
def test_shift_by_k_samples_gives_k_times_10_ms(k, lengths):
    # the truth is a sawtooth after one lead-in cycle; the prediction is the same signal k samples late
    full, _ = sawtooth([100] + lengths)
    n = int(np.sum(lengths))
    tau = full[100:]
    delayed = full[100 - k : 100 - k + n]
    # detected on the truth: every heel strike but the one at sample 0 (no predecessor)
    np.testing.assert_array_equal(detect_heel_strikes(tau, sampling_rate_hz=FS), np.cumsum(lengths)[:-1])
    ref_idx = np.r_[0, np.cumsum(lengths)[:-1]]  # the true heel strikes inside the signal
    est_idx = detect_heel_strikes(delayed, sampling_rate_hz=FS)
    m = match_events(est_idx / FS, ref_idx / FS, tolerance_s=DEFAULT_TOLERANCE_S)
    expected_tp = len(lengths) if k > 0 else len(lengths) - 1  # k = 0: the reset at 0 is unseen
    assert (m.tp, m.fp, m.fn) == (expected_tp, 0, len(lengths) - expected_tp)
    np.testing.assert_allclose(m.abs_error_ms, 10.0 * k, atol=1e-6)
    np.testing.assert_allclose(m.delta_s, k / FS, atol=1e-9)  # late: estimate after reference


def test_shift_beyond_tolerance_matches_nothing():
    tau, _ = sawtooth([100, 120, 110])
    delayed = np.r_[np.full(9, tau[0]), tau][: tau.size]
    m = match_events(detect_heel_strikes(delayed) / FS, detect_heel_strikes(tau) / FS)
    assert (m.tp, m.fp, m.fn) == (0, 2, 2)
