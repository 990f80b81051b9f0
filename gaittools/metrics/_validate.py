"""Input checks shared by the metric functions: every failure names the argument and the problem."""

from __future__ import annotations

import numpy as np
import pandas as pd


def as_finite_1d(values, *, name: str, allow_empty: bool = False) -> np.ndarray:
    """``values`` as a 1-D float64 array; NaN/inf, wrong rank or (unless allowed) emptiness raise."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {arr.shape}")
    if arr.size == 0 and not allow_empty:
        raise ValueError(f"{name}: empty input (no samples)")
    bad = ~np.isfinite(arr)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name}: {int(bad.sum())} non-finite value(s) (NaN or inf), first at index {first}"
        )
    return arr


def same_length(**arrays: np.ndarray) -> int:
    """Common length of the named arrays; a mismatch names every length."""
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        detail = ", ".join(f"{k}={n}" for k, n in lengths.items())
        raise ValueError(f"mismatched lengths: {detail}")
    return next(iter(lengths.values()))


def cycle_codes(cycle, *, n: int, name: str = "cycle") -> tuple[np.ndarray, pd.Index]:
    """Integer codes 0..k-1 of the per-sample cycle labels and the sorted labels they stand for.

    A categorical ``cycle`` whose categories include a label with no sample is an *empty cycle*
    and raises, naming the label. Missing labels (NaN/None) raise too.
    """
    if isinstance(cycle, pd.Series):
        cycle = cycle.array
    if isinstance(getattr(cycle, "dtype", None), pd.CategoricalDtype):
        cat = pd.Categorical(cycle)
        if len(cat) != n:
            raise ValueError(f"mismatched lengths: {name}={len(cat)}, samples={n}")
        if (cat.codes < 0).any():
            raise ValueError(f"{name}: missing cycle label at index {int(np.flatnonzero(cat.codes < 0)[0])}")
        counts = np.bincount(cat.codes, minlength=len(cat.categories))
        if (counts == 0).any():
            empty = list(cat.categories[counts == 0][:5])
            raise ValueError(f"{name}: empty cycle(s) with no samples: {empty}")
        return cat.codes.astype(np.int64), pd.Index(cat.categories, name=name)
    labels = np.asarray(cycle)
    if labels.ndim != 1:
        raise ValueError(f"{name}: expected 1-D labels, got shape {labels.shape}")
    if len(labels) != n:
        raise ValueError(f"mismatched lengths: {name}={len(labels)}, samples={n}")
    if pd.isna(labels).any():
        raise ValueError(f"{name}: missing cycle label at index {int(np.flatnonzero(pd.isna(labels))[0])}")
    uniques, codes = np.unique(labels, return_inverse=True)
    return codes.astype(np.int64).reshape(-1), pd.Index(uniques, name=name)
