"""Aggregation the way the paper reports it: per participant, then across participants.

- F1 per participant from its pooled true positives, false positives and misses.
- Group figure = mean ± SD of the participant values, SD with ddof = 1 (the sample standard
  deviation: the paper's "standard deviation across participants"). With one participant the SD
  is undefined and reported as None.
- HS timing error: a participant's value (mean |Δt| of its matched pairs, ms) enters the group
  figure only when that participant's F1 ≥ 0.5; the group figure reports n and is "N/I" (not
  interpretable) when fewer than two participants qualify.
- Percent reductions: 100·(before − after)/before per participant, then the mean of those
  participant-wise reductions with their min/max range (negative = an increase).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

MIN_F1_FOR_TIMING: float = 0.5
"""A participant's HS timing error counts only when its F1 is at least this (the paper)."""
MIN_PARTICIPANTS_FOR_TIMING: int = 2
"""Fewer qualifying participants than this make the group timing error "N/I"."""
NOT_INTERPRETABLE: str = "N/I"
SD_DDOF: int = 1
"""Degrees of freedom of every across-participant SD (sample standard deviation)."""


def _finite_or_none(x: float) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def f1_score(tp: int, fp: int, fn: int) -> float:
    """F1 = 2·TP / (2·TP + FP + FN) from pooled event counts (dimensionless, in [0, 1]).

    Raises ValueError for negative or non-integer counts, and when all three are zero (no
    reference and no estimated event: F1 undefined).
    """
    counts = {"tp": tp, "fp": fp, "fn": fn}
    for k, v in counts.items():
        if isinstance(v, bool) or not float(v).is_integer() or v < 0:
            raise ValueError(f"{k}: expected a non-negative integer count, got {v!r}")
    tp, fp, fn = int(tp), int(fp), int(fn)
    if tp + fp + fn == 0:
        raise ValueError("F1 undefined: no reference and no estimated events (tp = fp = fn = 0)")
    return 2.0 * tp / (2.0 * tp + fp + fn)


def group_mean_sd(values, *, ddof: int = SD_DDOF) -> dict:
    """Mean ± SD across participants of one participant-level figure.

    Parameters
    ----------
    values : array-like or pd.Series
        One finite value per participant (unit of the figure: %GC, ms, dimensionless).
    ddof : int
        Delta degrees of freedom of the SD (default 1, sample SD).

    Returns
    -------
    dict
        ``{"mean": float, "sd": float | None, "n": int}``; sd is None when n ≤ ddof.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        raise ValueError("group_mean_sd: no participant values")
    if not np.isfinite(v).all():
        raise ValueError(f"group_mean_sd: non-finite participant value(s): {v[~np.isfinite(v)][:5].tolist()}")
    sd = float(np.std(v, ddof=ddof)) if v.size > ddof else None
    return {"mean": float(np.mean(v)), "sd": sd, "n": int(v.size)}


def timing_error_group(
    timing_ms,
    f1,
    *,
    min_f1: float = MIN_F1_FOR_TIMING,
    min_participants: int = MIN_PARTICIPANTS_FOR_TIMING,
    ddof: int = SD_DDOF,
) -> dict:
    """Group HS timing error (ms) over participants with F1 ≥ ``min_f1``.

    Parameters
    ----------
    timing_ms : array-like
        Per participant: mean |Δt| of its matched heel strikes, ms (NaN allowed where the
        participant has no match; such a participant has F1 = 0 and never qualifies).
    f1 : array-like
        Per participant F1 (same order and length).

    Returns
    -------
    dict
        ``{"mean", "sd", "n", "status", "included"}``: n qualifying participants, ``included`` the
        boolean mask as a list; status ``"ok"`` with mean ± SD (ddof=1) when n ≥ min_participants,
        else ``"N/I"`` with mean and sd None.
    """
    t = np.asarray(timing_ms, dtype=np.float64).reshape(-1)
    f = np.asarray(f1, dtype=np.float64).reshape(-1)
    if t.size != f.size:
        raise ValueError(f"mismatched lengths: timing_ms={t.size}, f1={f.size}")
    if not np.isfinite(f).all():
        raise ValueError("f1: non-finite participant F1 value(s)")
    included = f >= min_f1
    if np.isnan(t[included]).any() or not np.isfinite(t[included]).all():
        raise ValueError("timing_ms: a participant with F1 >= min_f1 has no finite timing error")
    n = int(included.sum())
    out = {"n": n, "included": included.tolist(), "mean": None, "sd": None}
    if n < min_participants:
        out["status"] = NOT_INTERPRETABLE
        return out
    g = group_mean_sd(t[included], ddof=ddof)
    out.update(mean=g["mean"], sd=g["sd"], status="ok")
    return out


def _as_participant_series(x, name: str) -> pd.Series:
    if isinstance(x, pd.Series):
        s = x.astype(np.float64)
    elif isinstance(x, Mapping):
        s = pd.Series(dict(x), dtype=np.float64)
    else:
        s = pd.Series(np.asarray(x, dtype=np.float64).reshape(-1))
    if s.index.has_duplicates:
        raise ValueError(f"{name}: duplicate participant(s) {list(s.index[s.index.duplicated()][:5])}")
    return s


def percent_reduction(before, after) -> dict:
    """Mean participant-wise percent reduction, with its range (the paper's way).

    Parameters
    ----------
    before, after : pd.Series / mapping keyed by participant, or equal-length arrays
        The participant-level figure (e.g. RMSE in %GC) before and after a change; they are
        aligned by participant (arrays: by position) and must cover the same participants.

    Returns
    -------
    dict
        ``{"mean_pct", "min_pct", "max_pct", "n", "per_participant"}`` where each participant's
        reduction is 100·(before − after)/before (%, negative when the figure increased) and
        ``mean_pct`` is their mean (not the reduction of the group means).
    """
    b = _as_participant_series(before, "before")
    a = _as_participant_series(after, "after")
    if set(b.index) != set(a.index):
        raise ValueError(
            f"before/after cover different participants: only in before {sorted(map(str, set(b.index) - set(a.index)))}, "
            f"only in after {sorted(map(str, set(a.index) - set(b.index)))}"
        )
    if b.empty:
        raise ValueError("percent_reduction: no participants")
    a = a.reindex(b.index)
    for name, s in (("before", b), ("after", a)):
        if not np.isfinite(s.to_numpy()).all():
            raise ValueError(f"{name}: non-finite value for participant(s) {list(s.index[~np.isfinite(s.to_numpy())])}")
    if (b.to_numpy() <= 0).any():
        raise ValueError(f"before: must be > 0 to define a percent reduction; got {b[b <= 0].to_dict()}")
    red = 100.0 * (b - a) / b
    return {
        "mean_pct": float(red.mean()),
        "min_pct": float(red.min()),
        "max_pct": float(red.max()),
        "n": int(red.size),
        "per_participant": {str(k): float(v) for k, v in red.items()},
    }
