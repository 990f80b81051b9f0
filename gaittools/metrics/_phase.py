"""Continuous phase accuracy: circular error, cycle-wise RMSE (%GC) and cycle-wise R².

Paper, "Data Analysis": at each evaluated sample the reference phase τ and the predicted phase τ̂
are reconstructed from their sine and cosine with atan2, wrapped to [0, 2π) and divided by 2π
(``gaittools.conventions.decode_phase``). The error of sample i of cycle c is the shorter way
around the unit circle, d = min(|τ̂ − τ|, 1 − |τ̂ − τ|); the cycle RMSE is
100·sqrt(mean_c d²) in % of the gait cycle (%GC). R² is computed per cycle separately on the
sine and on the cosine component, and the cycle value is their arithmetic mean.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from gaittools.metrics._validate import as_finite_1d, cycle_codes, same_length


# --- private pure numerics (keyword-only, no validation; tests call them directly) --------------
def _circular_error(*, tau_hat: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """d = min(u, 1 − u) with u = |τ̂ − τ| mod 1 (cycles). For τ, τ̂ in [0, 1) u = |τ̂ − τ|."""
    u = np.mod(np.abs(tau_hat - tau), 1.0)
    return np.minimum(u, 1.0 - u)


def _grouped_rmse_pct(*, d: np.ndarray, codes: np.ndarray, n_groups: int) -> np.ndarray:
    """Per-group 100·sqrt(mean d²) (%GC); every group must have at least one sample."""
    n = np.bincount(codes, minlength=n_groups)
    ss = np.bincount(codes, weights=d * d, minlength=n_groups)
    return 100.0 * np.sqrt(ss / n)


def _grouped_r2(
    *, y_hat: np.ndarray, y: np.ndarray, codes: np.ndarray, n_groups: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-group R² = 1 − SS_res/SS_tot of one component, and SS_tot (0 where R² is undefined)."""
    n = np.bincount(codes, minlength=n_groups)
    mean = np.bincount(codes, weights=y, minlength=n_groups) / n
    centred = y - mean[codes]
    ss_tot = np.bincount(codes, weights=centred * centred, minlength=n_groups)
    resid = y - y_hat
    ss_res = np.bincount(codes, weights=resid * resid, minlength=n_groups)
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = 1.0 - ss_res / ss_tot
    return r2, ss_tot


_MIN_VARIANCE = 1e-20
"""Per-sample variance of a true component below which R² counts as undefined (rounding noise)."""


def _check_r2_defined(
    ss_tot: np.ndarray, n_samples: np.ndarray, labels: pd.Index, component: str
) -> None:
    bad = ~(ss_tot > _MIN_VARIANCE * n_samples)
    if bad.any():
        which = list(labels[bad][:5])
        raise ValueError(
            f"R² undefined for cycle(s) {which}: the true {component!r} component is constant "
            "within the cycle (a cycle needs at least two evaluated samples with different phase)"
        )


# --- public API --------------------------------------------------------------------------------
def circular_error(tau_hat, tau) -> np.ndarray:
    """Circular phase error d = min(|τ̂ − τ|, 1 − |τ̂ − τ|) per sample, in cycles, within [0, 0.5].

    Parameters
    ----------
    tau_hat, tau : array-like, 1-D, same length
        Predicted and true phase in cycles (normally in [0, 1) from ``decode_phase``; adding
        whole cycles to either does not change d).

    Returns
    -------
    np.ndarray
        d in cycles (multiply by 100 for %GC). Symmetric, 0 iff τ̂ ≡ τ (mod 1).

    Raises
    ------
    ValueError
        NaN/inf, not 1-D, empty, or mismatched lengths.
    """
    th = as_finite_1d(tau_hat, name="tau_hat")
    t = as_finite_1d(tau, name="tau")
    same_length(tau_hat=th, tau=t)
    return _circular_error(tau_hat=th, tau=t)


def cycle_rmse_pct(tau_hat, tau, *, cycle) -> pd.Series:
    """Cycle-wise phase RMSE in %GC: 100·sqrt((1/N_c) Σ_i d²_{c,i}) for every cycle c.

    Parameters
    ----------
    tau_hat, tau : array-like, 1-D
        Predicted and true phase per evaluated sample, in cycles.
    cycle : array-like, 1-D
        Cycle label of every sample (any sortable labels; a categorical with an unused
        category is an empty cycle and raises).

    Returns
    -------
    pd.Series
        ``rmse_pct`` (%GC) indexed by the sorted cycle labels.
    """
    d = circular_error(tau_hat, tau)
    codes, labels = cycle_codes(cycle, n=len(d))
    values = _grouped_rmse_pct(d=d, codes=codes, n_groups=len(labels))
    return pd.Series(values, index=labels, name="rmse_pct")


def cycle_r2(sin_hat, cos_hat, sin, cos, *, cycle) -> pd.DataFrame:
    """Cycle-wise coefficient of determination of the phase components (dimensionless).

    For each cycle c, R²_sin = 1 − Σ(sin − sin_hat)² / Σ(sin − mean_c(sin))², likewise R²_cos,
    and the cycle value ``r2`` is (R²_sin + R²_cos) / 2 (the paper). The predicted components
    are used as the model emits them (not renormalized).

    Parameters
    ----------
    sin_hat, cos_hat : array-like, 1-D
        Predicted sine and cosine components per evaluated sample.
    sin, cos : array-like, 1-D
        True components (sin 2πτ, cos 2πτ).
    cycle : array-like, 1-D
        Cycle label of every sample.

    Returns
    -------
    pd.DataFrame
        Columns ``r2``, ``r2_sin``, ``r2_cos`` indexed by the sorted cycle labels.

    Raises
    ------
    ValueError
        NaN/inf, mismatched lengths, empty cycle, or a cycle whose true component is constant
        (e.g. one sample), where R² is undefined.
    """
    sh = as_finite_1d(sin_hat, name="sin_hat")
    ch = as_finite_1d(cos_hat, name="cos_hat")
    s = as_finite_1d(sin, name="sin")
    c = as_finite_1d(cos, name="cos")
    n = same_length(sin_hat=sh, cos_hat=ch, sin=s, cos=c)
    codes, labels = cycle_codes(cycle, n=n)
    k = len(labels)
    r2_sin, ss_sin = _grouped_r2(y_hat=sh, y=s, codes=codes, n_groups=k)
    r2_cos, ss_cos = _grouped_r2(y_hat=ch, y=c, codes=codes, n_groups=k)
    n_per = np.bincount(codes, minlength=k)
    _check_r2_defined(ss_sin, n_per, labels, "sin")
    _check_r2_defined(ss_cos, n_per, labels, "cos")
    return pd.DataFrame(
        {"r2": 0.5 * (r2_sin + r2_cos), "r2_sin": r2_sin, "r2_cos": r2_cos}, index=labels
    )
