"""Gait events and cycle flags: heel strikes from contact and from the FSR, turns, steady-state trim.

Pure, keyword-only functions on numpy arrays; the ingestion classes call them and tests call them
directly. Times are in s, FSR values in ADC counts, headings in degrees.
"""

from __future__ import annotations

import numpy as np

HS_TIMINGS: tuple[str, ...] = ("sample", "crossing")


def heel_strikes_from_contact(*, contact: np.ndarray, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heel strikes of a contact channel: (sample indices, times in s).

    An HS is a swing → contact transition; its time is that of the first contact sample. A trial
    that starts in contact has no HS at sample 0 (the strike itself was not recorded).
    """
    c = np.asarray(contact, dtype=bool)
    idx = np.flatnonzero(c[1:] & ~c[:-1]) + 1
    return idx, np.asarray(time_s, dtype=np.float64)[idx]


def hysteresis_state(*, x: np.ndarray, on: float, off: float) -> np.ndarray:
    """Two-threshold (Schmitt trigger) state of ``x``: True from ``x >= on`` until ``x <= off``.

    Between the thresholds the previous state holds; before the first decisive sample the state
    is False. Vectorized: the state at a sample is decided by the last sample at or before it that
    was above ``on`` or below ``off``.
    """
    if not off < on:
        raise ValueError(f"FSR hysteresis needs off < on, got on={on}, off={off}")
    x = np.asarray(x, dtype=np.float64)
    decisive = (x >= on) | (x <= off)
    last = np.maximum.accumulate(np.where(decisive, np.arange(x.size), -1))
    return (last >= 0) & (x[np.maximum(last, 0)] >= on)


def apply_refractory(*, times_s: np.ndarray, refractory_s: float) -> np.ndarray:
    """Mask of the events kept when each kept event blocks the next ``refractory_s`` seconds.

    A loop over events (a few per second), not over samples.
    """
    keep = np.zeros(times_s.size, dtype=bool)
    last = -np.inf
    for i, t in enumerate(times_s):
        if t - last >= refractory_s:
            keep[i] = True
            last = t
    return keep


def heel_strikes_from_fsr(
    *,
    fsr: np.ndarray,
    time_s: np.ndarray,
    on_counts: float,
    off_counts: float,
    refractory_s: float,
    timing: str = "crossing",
) -> tuple[np.ndarray, np.ndarray]:
    """Heel strikes of a heel-FSR signal: (sample indices, times in s).

    The FSR loads (``>= on_counts``) at heel contact and unloads (``<= off_counts``) at heel-off;
    a heel strike is an unloaded → loaded transition of the hysteresis state, and a strike within
    ``refractory_s`` of the previous kept strike is dropped (bounces, double peaks). The index is
    the first loaded sample. ``timing``: ``"sample"`` reports that sample's time; ``"crossing"``
    interpolates linearly the instant the signal crossed ``on_counts`` between the previous sample
    and it (sub-sample timing, still causal up to one sample).
    """
    if timing not in HS_TIMINGS:
        raise ValueError(f"HS timing must be one of {HS_TIMINGS}, got {timing!r}")
    x = np.asarray(fsr, dtype=np.float64)
    t = np.asarray(time_s, dtype=np.float64)
    state = hysteresis_state(x=x, on=on_counts, off=off_counts)
    idx = np.flatnonzero(state[1:] & ~state[:-1]) + 1
    times = t[idx]
    if timing == "crossing" and idx.size:
        x0, x1 = x[idx - 1], x[idx]
        frac = np.clip((on_counts - x0) / np.where(x1 > x0, x1 - x0, 1.0), 0.0, 1.0)
        times = t[idx - 1] + frac * (t[idx] - t[idx - 1])
    keep = apply_refractory(times_s=times, refractory_s=refractory_s)
    return idx[keep], times[keep]


def stride_headings_deg(*, heel_xy: np.ndarray) -> np.ndarray:
    """Heading (deg, atan2 of the horizontal displacement) of each stride between consecutive HS.

    ``heel_xy`` is (n_hs, 2): the heel's horizontal position at each heel strike; stride j goes from
    HS j to HS j+1, so it spans cycle j. Returns (n_hs - 1,) headings.
    """
    d = np.diff(np.asarray(heel_xy, dtype=np.float64), axis=0)
    return np.degrees(np.arctan2(d[:, 1], d[:, 0]))


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def turning_cycles(*, heel_xy: np.ndarray, threshold_deg: float, neighbours: int) -> np.ndarray:
    """Which cycles are turning: (n_hs - 1,) bool, from the heel position at each HS (n_hs, 2).

    A cycle turns when its stride's heading differs from the previous or the next stride's by
    more than ``threshold_deg`` (deg per stride). ``neighbours`` more cycles on each side of a
    turning cycle are flagged too (the entry into and exit from a turn).
    """
    heading = stride_headings_deg(heel_xy=heel_xy)
    n = heading.size
    if n == 0:
        return np.zeros(0, dtype=bool)
    change = np.abs(_wrap_deg(np.diff(heading)))  # between stride j and j+1, (n-1,)
    turn_rate = np.zeros(n)
    if n > 1:
        turn_rate[1:] = change
        turn_rate[:-1] = np.maximum(turn_rate[:-1], change)
    turning = turn_rate > threshold_deg
    if neighbours > 0 and turning.any():
        kernel = np.ones(2 * int(neighbours) + 1)
        turning = np.convolve(turning.astype(float), kernel, mode="same") > 0
    return turning


def steady_cycles(
    *,
    durations_s: np.ndarray,
    trim_first: int,
    trim_last: int,
    trim_extra: int,
    extra_deviation: float,
) -> np.ndarray:
    """Steady-state mask of a trial's complete cycles (in order), as the paper's trim.

    Always drop ``trim_first`` cycles at the start and ``trim_last`` at the end; then drop up to
    ``trim_extra`` further cycles at each end while the next one's duration deviates from the
    trial's median cycle duration by more than ``extra_deviation`` (a fraction, 0.15 = 15 %).
    With the defaults 1 / 1 / 1 this trims "the first one to two and the last one to two cycles".
    """
    d = np.asarray(durations_s, dtype=np.float64)
    n = d.size
    keep = np.ones(n, dtype=bool)
    if n == 0:
        return keep
    median = float(np.median(d))
    deviant = np.abs(d - median) > extra_deviation * median
    lo, hi = min(trim_first, n), max(n - trim_last, 0)
    for _ in range(trim_extra):
        if lo < hi and deviant[lo]:
            lo += 1
    for _ in range(trim_extra):
        if lo < hi and deviant[hi - 1]:
            hi -= 1
    keep[:lo] = False
    keep[hi:] = False
    return keep
