"""Event detection, turn flags, steady-state trim and filters (the pure functions of gaittools.ingest)."""

from __future__ import annotations

import numpy as np
import pytest

from gaittools.ingest._events import (
    apply_refractory,
    heading_change_per_cycle_deg,
    heel_strikes_from_contact,
    heel_strikes_from_fsr,
    hysteresis_state,
    repair_fsr_strikes,
    steady_cycles,
    stride_headings_deg,
    turning_cycles,
)
from gaittools.ingest._filters import decimate, decimation_factor, lowpass


def test_contact_heel_strikes_are_the_first_contact_samples():
    t = np.arange(12) * 0.005
    c = np.array([1, 1, 0, 0, 1, 1, 1, 0, 1, 0, 0, 1], dtype=bool)
    idx, hs = heel_strikes_from_contact(contact=c, time_s=t)
    np.testing.assert_array_equal(idx, [4, 8, 11])  # the trial starts in contact: no HS at 0
    np.testing.assert_allclose(hs, t[[4, 8, 11]])


def test_hysteresis_ignores_chatter_between_thresholds():
    x = np.array([100, 700, 790, 810, 700, 650, 799, 900, 590, 700, 810, 300])
    s = hysteresis_state(x=x, on=800, off=600)
    np.testing.assert_array_equal(s, [0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 1, 0])
    with pytest.raises(ValueError, match="off < on"):
        hysteresis_state(x=x, on=600, off=800)


def test_refractory_drops_events_too_close_to_the_last_kept_one():
    keep = apply_refractory(times_s=np.array([0.0, 0.1, 0.35, 0.45, 1.0]), refractory_s=0.4)
    np.testing.assert_array_equal(keep, [True, False, False, True, True])


def _fsr_trial(hs_true, *, rate=100.0, rise_s=0.02, bounce=False, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(int((hs_true[-1] + 1.0) * rate)) / rate
    x = 200.0 + 20.0 * rng.standard_normal(t.size)
    for h in hs_true:
        since = t - h
        load = np.clip(since / rise_s, 0, 1) * (since < 0.8)
        x += 1800.0 * load
        if bounce:  # the heel unloads briefly 100 ms after contact
            x -= 1700.0 * ((since > 0.1) & (since < 0.13))
    return t, x


def test_fsr_heel_strikes_with_sub_sample_timing():
    hs_true = np.array([0.503, 1.957, 3.411, 4.862, 6.333])
    t, x = _fsr_trial(hs_true)
    idx, hs = heel_strikes_from_fsr(fsr=x, time_s=t, on_counts=800, off_counts=600, refractory_s=0.4,
                                    timing="crossing")
    assert hs.size == hs_true.size
    # the on threshold is crossed a third of the 20 ms rise after the contact instant
    np.testing.assert_allclose(hs - hs_true, 0.02 * 600 / 1800, atol=0.002)
    _, hs_sample = heel_strikes_from_fsr(fsr=x, time_s=t, on_counts=800, off_counts=600, refractory_s=0.4,
                                         timing="sample")
    assert np.all(hs_sample >= hs) and np.all(hs_sample - hs < 0.01 + 1e-9)
    np.testing.assert_allclose(t[idx], hs_sample)


def test_fsr_refractory_period_removes_a_bounce():
    hs_true = np.array([0.5, 1.9, 3.3])
    t, x = _fsr_trial(hs_true, bounce=True)
    _, no_refractory = heel_strikes_from_fsr(fsr=x, time_s=t, on_counts=800, off_counts=600, refractory_s=0.0)
    _, hs = heel_strikes_from_fsr(fsr=x, time_s=t, on_counts=800, off_counts=600, refractory_s=0.4)
    assert no_refractory.size == 2 * hs_true.size
    np.testing.assert_allclose(hs, hs_true, atol=0.02)


def test_heading_and_turns_from_heel_positions():
    # strides of 1.3 m: 6 along +x, a 180° turn over 4 strides, 6 along -x
    heads = np.concatenate([np.zeros(6), np.radians([22.5, 67.5, 112.5, 157.5]), np.full(6, np.pi)])
    xy = np.vstack([[0.0, 0.0], np.cumsum(1.3 * np.column_stack([np.cos(heads), np.sin(heads)]), axis=0)])
    np.testing.assert_allclose(stride_headings_deg(heel_xy=xy)[:6], 0.0, atol=1e-9)
    change = heading_change_per_cycle_deg(heel_xy=xy, heel_lead=0.25)
    assert change.size == heads.size
    np.testing.assert_allclose(change[[4, 5, 8, 11]], [0.0, 0.75 * 11.25, 45.0, 0.25 * 11.25], atol=1e-9)
    assert change.sum() == pytest.approx(180.0)  # the whole turn, shared over the cycles
    turning = turning_cycles(heel_xy=xy, threshold_deg=10.0, neighbours=0)
    np.testing.assert_array_equal(np.flatnonzero(turning), [6, 7, 8, 9, 10])
    wide = turning_cycles(heel_xy=xy, threshold_deg=10.0, neighbours=1)
    np.testing.assert_array_equal(np.flatnonzero(wide), [5, 6, 7, 8, 9, 10, 11])
    straight = np.column_stack([np.arange(10) * 1.3, 0.01 * np.sin(np.arange(10))])
    assert not turning_cycles(heel_xy=straight, threshold_deg=2.5, neighbours=1).any()


def test_heading_change_on_a_circle_is_stride_over_radius():
    radius, stride = 12.0, 1.4
    a = np.arange(15) * stride / radius
    xy = radius * np.column_stack([np.sin(a), 1 - np.cos(a)])
    expected = np.degrees(stride / radius)  # per cycle, whatever the heel lead
    np.testing.assert_allclose(heading_change_per_cycle_deg(heel_xy=xy, heel_lead=0.25), expected, rtol=1e-9)
    clockwise = xy * [1.0, -1.0]
    np.testing.assert_allclose(heading_change_per_cycle_deg(heel_xy=clockwise), -expected, rtol=1e-9)


def test_heading_wraps_around_180_degrees():
    # walking along -x with a small zig-zag: headings near ±180° are not a turn
    xy = np.column_stack([-np.arange(8) * 1.3, 0.02 * (-1.0) ** np.arange(8)])
    assert not turning_cycles(heel_xy=xy, threshold_deg=10.0, neighbours=0).any()


def test_steady_trim_one_or_two_cycles_at_each_end():
    even = np.full(8, 1.4)
    np.testing.assert_array_equal(
        steady_cycles(durations_s=even, trim_first=1, trim_last=1, trim_extra=1, extra_deviation=0.15),
        [0, 1, 1, 1, 1, 1, 1, 0])
    slow_start = np.array([2.0, 1.8, 1.4, 1.45, 1.38, 1.42, 1.15, 1.7])  # median 1.435 s
    np.testing.assert_array_equal(
        steady_cycles(durations_s=slow_start, trim_first=1, trim_last=1, trim_extra=1, extra_deviation=0.15),
        [0, 0, 1, 1, 1, 1, 0, 0])
    # at most one extra: a deviant third cycle stays
    three_slow = np.array([2.0, 1.9, 1.8, 1.4, 1.4, 1.4, 1.4, 1.4, 1.4])
    np.testing.assert_array_equal(
        steady_cycles(durations_s=three_slow, trim_first=1, trim_last=1, trim_extra=1, extra_deviation=0.15),
        [0, 0, 1, 1, 1, 1, 1, 1, 0])
    assert not steady_cycles(durations_s=np.array([1.4, 1.5]), trim_first=1, trim_last=1, trim_extra=1,
                             extra_deviation=0.15).any()


def _lag_s(a, b, rate):
    """Delay of b relative to a (s), from the peak of the cross-correlation."""
    a, b = a - a.mean(), b - b.mean()
    xc = np.correlate(b, a, mode="full")
    return (np.argmax(xc) - (a.size - 1)) / rate


def test_causal_filter_delays_gait_by_about_40_ms_and_zero_phase_does_not():
    rate = 200.0
    t = np.arange(0, 30, 1 / rate)
    x = 25 * np.cos(2 * np.pi * 0.9 * t) + 6 * np.cos(2 * np.pi * 1.8 * t + 0.5)
    causal = lowpass(x=x, cutoff_hz=10.0, order=4, rate_hz=rate, mode="causal")
    zero = lowpass(x=x, cutoff_hz=10.0, order=4, rate_hz=rate, mode="zero_phase")
    assert 0.035 <= _lag_s(x, causal, rate) <= 0.045
    assert _lag_s(x, zero, rate) == 0.0
    noisy = x + np.random.default_rng(0).standard_normal(t.size)
    assert np.std(lowpass(x=noisy, cutoff_hz=10.0, order=4, rate_hz=rate, mode="zero_phase") - x) < 0.35


def test_causal_filter_uses_no_future_sample():
    rate = 200.0
    x = np.random.default_rng(1).standard_normal((400, 3))
    y = x.copy()
    y[250:] += 5.0
    a = lowpass(x=x, cutoff_hz=10.0, order=4, rate_hz=rate, mode="causal")
    b = lowpass(x=y, cutoff_hz=10.0, order=4, rate_hz=rate, mode="causal")
    np.testing.assert_array_equal(a[:250], b[:250])
    with pytest.raises(ValueError, match="Nyquist"):
        lowpass(x=x, cutoff_hz=120.0, order=4, rate_hz=rate, mode="causal")
    with pytest.raises(ValueError, match="filter mode"):
        lowpass(x=x, cutoff_hz=10.0, order=4, rate_hz=rate, mode="acausal")


def test_decimation():
    assert decimation_factor(source_rate_hz=200.0, target_rate_hz=100.0) == 2
    np.testing.assert_array_equal(decimate(x=np.arange(7), factor=2), [0, 2, 4, 6])
    with pytest.raises(ValueError, match="integer"):
        decimation_factor(source_rate_hz=200.0, target_rate_hz=120.0)


def test_repair_merges_a_doubled_strike_and_flags_a_missed_one():
    hs = np.cumsum(np.r_[0.0, np.full(10, 1.4)])            # 11 strikes, 10 cycles of 1.4 s
    doubled = np.sort(np.r_[hs, hs[3] + 0.62])               # a heel re-contact in cycle 3
    missed = np.delete(hs, 7)                                 # strike 7 never reached the threshold
    both = np.sort(np.r_[missed, hs[3] + 0.62])
    kw = dict(short_fraction=0.6, merge_tolerance=0.25, long_fraction=1.6)
    kept, ok, counts = repair_fsr_strikes(hs_times_s=doubled, **kw)
    np.testing.assert_allclose(kept, hs)
    assert ok.all() and counts == {"double_strikes_removed": 1, "short_cycles_rejected": 0, "missed_strike_cycles": 0}
    kept, ok, counts = repair_fsr_strikes(hs_times_s=both, **kw)
    np.testing.assert_allclose(kept, missed)
    assert counts["double_strikes_removed"] == 1 and counts["missed_strike_cycles"] == 1
    assert np.flatnonzero(~ok).tolist() == [6]                # the cycle from strike 6 to strike 8
    # a short cycle at the end cannot be merged: rejected, not merged into nothing
    kept, ok, counts = repair_fsr_strikes(hs_times_s=np.r_[hs, hs[-1] + 0.5], **kw)
    assert kept.size == hs.size + 1 and not ok[-1] and counts["short_cycles_rejected"] == 1
    # ordinary variability (CV 8 %) is left alone
    rng = np.random.default_rng(1)
    natural = np.cumsum(np.r_[0.0, 1.4 * np.exp(rng.normal(0, 0.08, 30))])
    kept, ok, counts = repair_fsr_strikes(hs_times_s=natural, **kw)
    assert kept.size == natural.size and ok.all() and sum(counts.values()) == 0
