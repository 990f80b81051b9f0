"""Heel strikes from the predicted phase, and one-to-one matching to reference heel strikes.

Detection rule (paper, "Data Analysis": resets of the reconstructed predicted phase found with a
negative-slope threshold, a minimum-amplitude condition and a temporal refractory period). On the
predicted phase τ̂[i] ∈ [0, 1) (cycles) sampled at f_s:

1. **Negative slope.** Sample i (i ≥ 1) is *steep* when the backward-difference slope
   (τ̂[i] − τ̂[i−1])·f_s ≤ −``slope_threshold_per_s`` (cycles/s). A maximal run of consecutive
   steep samples is one reset in progress (a reset is usually a single sample, 0.99 → 0.01, but
   a prediction that swings through the wrap can take two or three samples).
2. **Minimum amplitude.** The amplitude of the reset at sample i is the drop accumulated since the
   run began, τ̂[s−1] − τ̂[i] (s = first steep sample of the run, in cycles). The *first* sample of
   the run at which it reaches ``min_amplitude`` is a candidate; a run yields at most one.
3. **Refractory period.** A candidate is accepted unless it lies less than ``refractory_s`` after
   the previously *accepted* event (counted in samples: ceil(refractory_s·f_s)).

Every test looks only at samples ≤ i, so the rule is causal: the streaming
:class:`HeelStrikeDetector` runs it online and gives exactly the batch events.

Defaults and why
----------------
- ``slope_threshold_per_s = 20`` cycles/s (a drop of ≥ 0.2 cycle in one 10 ms sample). A true
  reset falls by ≈ 1 cycle in one sample, ≈ −100 cycles/s at 100 Hz (−50 at 50 Hz, so the default
  holds down to ~25 Hz), whereas forward progression is ≈ +0.7 cycles/s (1.45 s stroke cycles)
  and sample-to-sample jitter of a few %GC gives slopes of a few cycles/s: 20 lies far from both.
- ``min_amplitude = 0.5`` cycle. A raw drop of more than half a cycle is exactly a jump whose
  shorter way around the circle goes *forward* through τ = 0 (a wrap); a drop of less than half a
  cycle is the estimate moving backwards, which is not a heel strike.
- ``refractory_s = 0.4`` s. Longer than any re-crossing of the wrap by a jittery estimate
  (tens of ms) and well beyond the 80 ms matching tolerance, so one heel strike cannot produce
  two detections; shorter than the shortest plausible stride (stroke mean 1.45 ± 0.24 s in the
  paper, mean − 3 SD ≈ 0.73 s; healthy strides ≈ 1.0–1.2 s), so real strides are never suppressed.
- ``tolerance_s = 0.08`` s: the paper's matching window (≈ 5.5 %GC of a 1.45 s cycle). A pair
  matches when |Δt| ≤ 0.08 s; a slack of 1 ns absorbs the rounding of times on a 10 ms grid
  (1.08 − 1.00 is 0.08000000000000007 in floating point), far below any real difference.

Matching (paper: "matched one-to-one ... when the absolute temporal difference did not exceed
80 ms"): among all one-to-one pairings within the tolerance, the one with the most pairs and,
among those, the smallest total |Δt| — never greedy-first. Events are split into chains in which
consecutive events (sorted by time) are within the tolerance; pairs can only form inside a chain,
a chain of one estimate and one reference is a match at once, and longer chains are solved
exactly with an assignment solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from gaittools.conventions import SAMPLING_RATE_HZ
from gaittools.metrics._validate import as_finite_1d

DEFAULT_SLOPE_THRESHOLD_PER_S: float = 20.0
"""Negative-slope threshold of a phase reset, cycles/s (see module docstring)."""
DEFAULT_MIN_AMPLITUDE: float = 0.5
"""Minimum drop of the predicted phase over one reset, cycles."""
DEFAULT_REFRACTORY_S: float = 0.4
"""Minimum time between two accepted heel strikes, s."""
DEFAULT_TOLERANCE_S: float = 0.08
"""Matching tolerance between an estimated and a reference heel strike, s (the paper's 80 ms)."""
TIME_SLACK_S: float = 1e-9
"""Rounding slack added to the tolerance, s."""


# --- detection: private pure numerics -------------------------------------------------------------
def _check_detector_params(
    *, sampling_rate_hz: float, slope_threshold_per_s: float, min_amplitude: float, refractory_s: float
) -> None:
    if not (np.isfinite(sampling_rate_hz) and sampling_rate_hz > 0):
        raise ValueError(f"sampling_rate_hz: expected a positive number, got {sampling_rate_hz!r}")
    if not (np.isfinite(slope_threshold_per_s) and slope_threshold_per_s > 0):
        raise ValueError(
            f"slope_threshold_per_s: expected a positive magnitude in cycles/s, got {slope_threshold_per_s!r}"
        )
    if not (np.isfinite(min_amplitude) and 0 < min_amplitude < 1):
        raise ValueError(f"min_amplitude: expected a drop in (0, 1) cycle, got {min_amplitude!r}")
    if not (np.isfinite(refractory_s) and refractory_s >= 0):
        raise ValueError(f"refractory_s: expected a non-negative duration in s, got {refractory_s!r}")


def _refractory_samples(*, refractory_s: float, sampling_rate_hz: float) -> int:
    """Minimum index gap between accepted events: ceil(refractory_s · f_s) (rounding-safe)."""
    return int(np.ceil(refractory_s * sampling_rate_hz - 1e-9))


def _reset_candidates(
    *,
    tau_hat: np.ndarray,
    sampling_rate_hz: float,
    slope_threshold_per_s: float,
    min_amplitude: float,
    stretch_first: np.ndarray | None = None,
) -> np.ndarray:
    """Indices of reset candidates (rules 1 and 2), sorted; vectorized, causal.

    ``stretch_first`` (bool mask) marks samples that begin a new contiguous stretch: they have no
    predecessor, so they are never steep and no reset reaches back across them.
    """
    n = tau_hat.shape[0]
    if n < 2:
        return np.empty(0, dtype=np.int64)
    steep = np.zeros(n, dtype=bool)
    steep[1:] = (tau_hat[1:] - tau_hat[:-1]) * sampling_rate_hz <= -slope_threshold_per_s
    if stretch_first is not None:
        steep &= ~stretch_first
    idx = np.arange(n)
    starts = steep.copy()
    starts[1:] &= ~steep[:-1]
    run_start = np.maximum.accumulate(np.where(starts, idx, 0))
    level = tau_hat[np.maximum(run_start - 1, 0)]
    hit = steep & (level - tau_hat >= min_amplitude)
    cand = np.flatnonzero(hit)
    if cand.size:
        rs = run_start[cand]
        keep = np.ones(cand.size, dtype=bool)
        keep[1:] = rs[1:] != rs[:-1]
        cand = cand[keep]
    return cand.astype(np.int64)


def _apply_refractory(*, candidates: np.ndarray, min_gap: int) -> np.ndarray:
    """Greedy in time: keep a candidate iff it is ≥ ``min_gap`` samples after the last kept one."""
    if candidates.size < 2 or min_gap <= 0 or np.all(np.diff(candidates) >= min_gap):
        return candidates
    kept = [int(candidates[0])]
    pos = 0
    # loop over accepted events only: jump to the first candidate at least min_gap later
    while True:
        pos = int(np.searchsorted(candidates, kept[-1] + min_gap, side="left"))
        if pos >= candidates.size:
            break
        kept.append(int(candidates[pos]))
    return np.asarray(kept, dtype=np.int64)


def detect_heel_strikes(
    tau_hat,
    *,
    sampling_rate_hz: float = SAMPLING_RATE_HZ,
    slope_threshold_per_s: float = DEFAULT_SLOPE_THRESHOLD_PER_S,
    min_amplitude: float = DEFAULT_MIN_AMPLITUDE,
    refractory_s: float = DEFAULT_REFRACTORY_S,
) -> np.ndarray:
    """Sample indices of heel strikes detected as resets of a predicted phase (causal).

    Parameters
    ----------
    tau_hat : array-like, 1-D
        Predicted phase in cycles, [0, 1) (``decode_phase`` of the predicted sin/cos), one
        contiguous stretch of samples at ``sampling_rate_hz``.
    sampling_rate_hz : float
        Sampling rate in Hz.
    slope_threshold_per_s : float
        Magnitude of the negative-slope threshold in cycles/s (default 20; module docstring).
    min_amplitude : float
        Minimum drop of the phase over one reset, in cycles (default 0.5).
    refractory_s : float
        Minimum time between accepted events in s (default 0.4).

    Returns
    -------
    np.ndarray of int64
        Sorted indices i of detected heel strikes (the first sample after the reset); the event
        at i depends only on samples 0..i. Multiply by 1/sampling_rate_hz for times in s.
    """
    th = as_finite_1d(tau_hat, name="tau_hat", allow_empty=True)
    _check_detector_params(
        sampling_rate_hz=sampling_rate_hz,
        slope_threshold_per_s=slope_threshold_per_s,
        min_amplitude=min_amplitude,
        refractory_s=refractory_s,
    )
    cand = _reset_candidates(
        tau_hat=th,
        sampling_rate_hz=sampling_rate_hz,
        slope_threshold_per_s=slope_threshold_per_s,
        min_amplitude=min_amplitude,
    )
    gap = _refractory_samples(refractory_s=refractory_s, sampling_rate_hz=sampling_rate_hz)
    return _apply_refractory(candidates=cand, min_gap=gap)


class HeelStrikeDetector:
    """Streaming heel-strike detector: the rule of :func:`detect_heel_strikes`, one sample at a time.

    Parameters are those of :func:`detect_heel_strikes` (units: Hz, cycles/s, cycles, s).
    ``update(tau_hat)`` consumes one predicted phase sample (cycles) and returns True when that
    sample is a heel strike; ``detect(tau_hat)`` runs a whole sequence through a fresh detector and
    stores the event indices in ``hs_indices_``. State: ``n_samples_`` (samples seen),
    ``last_event_index_`` (index of the last accepted event, or None).
    """

    def __init__(
        self,
        *,
        sampling_rate_hz: float = SAMPLING_RATE_HZ,
        slope_threshold_per_s: float = DEFAULT_SLOPE_THRESHOLD_PER_S,
        min_amplitude: float = DEFAULT_MIN_AMPLITUDE,
        refractory_s: float = DEFAULT_REFRACTORY_S,
    ) -> None:
        self.sampling_rate_hz = sampling_rate_hz
        self.slope_threshold_per_s = slope_threshold_per_s
        self.min_amplitude = min_amplitude
        self.refractory_s = refractory_s
        self.reset()

    def reset(self) -> "HeelStrikeDetector":
        """Forget all samples (start of a new contiguous stretch)."""
        _check_detector_params(
            sampling_rate_hz=self.sampling_rate_hz,
            slope_threshold_per_s=self.slope_threshold_per_s,
            min_amplitude=self.min_amplitude,
            refractory_s=self.refractory_s,
        )
        self._min_gap = _refractory_samples(
            refractory_s=self.refractory_s, sampling_rate_hz=self.sampling_rate_hz
        )
        self._prev: float | None = None
        self._level: float = 0.0
        self._in_run = False
        self._fired_in_run = False
        self.n_samples_ = 0
        self.last_event_index_: int | None = None
        return self

    def update(self, tau_hat: float) -> bool:
        """Consume one predicted phase sample (cycles); True iff it is a detected heel strike."""
        x = float(tau_hat)
        if not np.isfinite(x):
            raise ValueError(f"tau_hat: non-finite sample {x!r} at index {self.n_samples_}")
        i = self.n_samples_
        self.n_samples_ = i + 1
        prev, self._prev = self._prev, x
        if prev is None:
            return False
        if not ((x - prev) * self.sampling_rate_hz <= -self.slope_threshold_per_s):
            self._in_run = False
            return False
        if not self._in_run:
            self._in_run, self._fired_in_run, self._level = True, False, prev
        if self._fired_in_run or not (self._level - x >= self.min_amplitude):
            return False
        self._fired_in_run = True
        last = self.last_event_index_
        if last is not None and self._min_gap > 0 and i - last < self._min_gap:
            return False
        self.last_event_index_ = i
        return True

    def detect(self, tau_hat) -> "HeelStrikeDetector":
        """Run a whole sequence (cycles) through a fresh detector; events in ``hs_indices_``."""
        th = as_finite_1d(tau_hat, name="tau_hat", allow_empty=True)
        self.reset()
        self.hs_indices_ = np.flatnonzero([self.update(v) for v in th]).astype(np.int64)
        return self


# --- matching ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class EventMatch:
    """Result of :func:`match_events`.

    ``pairs``: (k, 2) int array of (estimated index, reference index) into the inputs, sorted by
    reference index; ``delta_s``: estimated − reference time of each pair, s; ``tp`` = k,
    ``fp`` = unmatched estimates, ``fn`` = unmatched references.
    """

    pairs: np.ndarray
    delta_s: np.ndarray
    tp: int
    fp: int
    fn: int

    @property
    def abs_error_ms(self) -> np.ndarray:
        """|Δt| of each matched pair, ms."""
        return np.abs(self.delta_s) * 1000.0


def _match_sorted(
    *,
    est: np.ndarray,
    ref: np.ndarray,
    tolerance_s: float,
    est_group: np.ndarray | None = None,
    ref_group: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Optimal one-to-one matching; returns (est_idx, ref_idx) of the pairs, sorted by ref_idx.

    Events may carry integer group labels (e.g. a trial or a contiguous run): pairs never cross
    groups. Maximum number of pairs with |Δt| ≤ tolerance_s (+ 1 ns), then minimum total |Δt|.
    """
    ne, nr = est.size, ref.size
    if ne == 0 or nr == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    tol = tolerance_s + TIME_SLACK_S
    eg = np.zeros(ne, np.int64) if est_group is None else np.asarray(est_group, np.int64)
    rg = np.zeros(nr, np.int64) if ref_group is None else np.asarray(ref_group, np.int64)
    times = np.concatenate([est, ref])
    groups = np.concatenate([eg, rg])
    is_ref = np.concatenate([np.zeros(ne, bool), np.ones(nr, bool)])
    local = np.concatenate([np.arange(ne), np.arange(nr)])
    order = np.lexsort((is_ref, times, groups))
    t, g, r, loc = times[order], groups[order], is_ref[order], local[order]
    new_chain = np.ones(t.size, bool)
    new_chain[1:] = (g[1:] != g[:-1]) | ((t[1:] - t[:-1]) > tol)
    chain = np.cumsum(new_chain) - 1
    n_chain = int(chain[-1]) + 1
    n_ref_in = np.bincount(chain, weights=r, minlength=n_chain).astype(np.int64)
    n_all = np.bincount(chain, minlength=n_chain)
    n_est_in = n_all - n_ref_in
    # chains of exactly one estimate and one reference: they match (adjacent, within tolerance)
    simple = (n_est_in == 1) & (n_ref_in == 1)
    in_simple = simple[chain]
    e_simple = loc[in_simple & ~r]
    r_simple = loc[in_simple & r]
    # (both selections are in chain order, one of each per chain, so they pair up)
    est_out, ref_out = [e_simple], [r_simple]
    complex_ids = np.flatnonzero((n_est_in >= 1) & (n_ref_in >= 1) & ~simple)
    if complex_ids.size:
        bounds = np.flatnonzero(new_chain)
        ends = np.r_[bounds[1:], t.size]
        for cid in complex_ids:
            sl = slice(bounds[cid], ends[cid])
            tt, rr, ll = t[sl], r[sl], loc[sl]
            te, tr = tt[~rr], tt[rr]
            dist = np.abs(te[:, None] - tr[None, :])
            feasible = dist <= tol
            big = tol * (min(te.size, tr.size) + 1) + 1.0
            cost = np.where(feasible, dist - big, 0.0)
            ri, ci = linear_sum_assignment(cost)
            ok = feasible[ri, ci]
            est_out.append(ll[~rr][ri[ok]])
            ref_out.append(ll[rr][ci[ok]])
    e_idx = np.concatenate(est_out).astype(np.int64)
    r_idx = np.concatenate(ref_out).astype(np.int64)
    o = np.argsort(r_idx, kind="stable")
    return e_idx[o], r_idx[o]


def match_events(est_times_s, ref_times_s, *, tolerance_s: float = DEFAULT_TOLERANCE_S) -> EventMatch:
    """Match estimated to reference heel strikes one-to-one within ``tolerance_s``, optimally.

    Parameters
    ----------
    est_times_s, ref_times_s : array-like, 1-D
        Event times in s (any order; may be empty).
    tolerance_s : float
        A pair may match when |t_est − t_ref| ≤ tolerance_s (s; default 0.08, the paper's 80 ms).

    Returns
    -------
    EventMatch
        The pairing with the maximum number of pairs and, among those, the minimum total |Δt|;
        tp/fp/fn counts and the signed Δt (s) of each pair.
    """
    est = as_finite_1d(est_times_s, name="est_times_s", allow_empty=True)
    ref = as_finite_1d(ref_times_s, name="ref_times_s", allow_empty=True)
    if not (np.isfinite(tolerance_s) and tolerance_s > 0):
        raise ValueError(f"tolerance_s: expected a positive duration in s, got {tolerance_s!r}")
    e_idx, r_idx = _match_sorted(est=est, ref=ref, tolerance_s=tolerance_s)
    tp = int(e_idx.size)
    return EventMatch(
        pairs=np.column_stack([e_idx, r_idx]).astype(np.int64).reshape(-1, 2),
        delta_s=est[e_idx] - ref[r_idx],
        tp=tp,
        fp=int(est.size - tp),
        fn=int(ref.size - tp),
    )
