"""Evaluation metrics exactly as the paper defines them ("Data Analysis").

Phase accuracy (``_phase``)
    :func:`circular_error` d = min(|τ̂ − τ|, 1 − |τ̂ − τ|) (cycles), :func:`cycle_rmse_pct`
    (%GC per cycle), :func:`cycle_r2` (R² per cycle on sin and on cos, their mean).
Heel strikes (``_events``)
    :func:`detect_heel_strikes` / :class:`HeelStrikeDetector` (causal resets of the predicted
    phase: negative-slope threshold, minimum amplitude, refractory period; defaults justified in
    ``gaittools.metrics._events``), :func:`match_events` (one-to-one, optimal, ≤ 80 ms).
Aggregation (``_aggregate``)
    :func:`f1_score`, :func:`group_mean_sd` (mean ± SD, ddof = 1), :func:`timing_error_group`
    (F1 ≥ 0.5 inclusion, "N/I" below two participants), :func:`percent_reduction`
    (mean of participant-wise reductions, with range).
All in one call (``evaluation``)
    :func:`evaluate_predictions` (per-sample table → per-cycle frame, per-participant frame,
    JSON-ready summary).

Phases are reconstructed with ``gaittools.conventions.decode_phase`` (atan2 wrapped to [0, 1)).
"""

from gaittools.metrics._aggregate import (
    MIN_F1_FOR_TIMING,
    MIN_PARTICIPANTS_FOR_TIMING,
    NOT_INTERPRETABLE,
    SD_DDOF,
    f1_score,
    group_mean_sd,
    percent_reduction,
    timing_error_group,
)
from gaittools.metrics._events import (
    DEFAULT_MIN_AMPLITUDE,
    DEFAULT_REFRACTORY_S,
    DEFAULT_SLOPE_THRESHOLD_PER_S,
    DEFAULT_TOLERANCE_S,
    EventMatch,
    HeelStrikeDetector,
    detect_heel_strikes,
    match_events,
)
from gaittools.metrics._phase import circular_error, cycle_r2, cycle_rmse_pct
from gaittools.metrics.evaluation import REQUIRED_COLUMNS, evaluate_predictions

__all__ = [
    "DEFAULT_MIN_AMPLITUDE",
    "DEFAULT_REFRACTORY_S",
    "DEFAULT_SLOPE_THRESHOLD_PER_S",
    "DEFAULT_TOLERANCE_S",
    "MIN_F1_FOR_TIMING",
    "MIN_PARTICIPANTS_FOR_TIMING",
    "NOT_INTERPRETABLE",
    "REQUIRED_COLUMNS",
    "SD_DDOF",
    "EventMatch",
    "HeelStrikeDetector",
    "circular_error",
    "cycle_r2",
    "cycle_rmse_pct",
    "detect_heel_strikes",
    "evaluate_predictions",
    "f1_score",
    "group_mean_sd",
    "match_events",
    "percent_reduction",
    "timing_error_group",
]
