"""The interim table of docs/formats.md section 4: per-trial assembly, concatenation, summary.

One row per 100 Hz sample, all samples kept, sorted by participant, trial_index, time_s. Cycle
flags (``straight`` for NONAN, ``steady`` for exo) are False outside complete cycles; the flag a
dataset does not use is True everywhere (docs/formats.md). ``retained`` = in a complete cycle that
is straight and steady.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from gaittools.conventions import CHANNELS, phase_targets

STRING_COLUMNS: tuple[str, ...] = ("participant", "trial", "condition", "split", "side")
INTERIM_DTYPES: dict[str, str] = {
    "participant": "string",
    "trial": "string",
    "trial_index": "int16",
    "condition": "string",
    "split": "string",
    "side": "string",
    "time_s": "float64",
    **{c: "float32" for c in CHANNELS},
    "fsr": "float32",
    "hs": "bool",
    "cycle": "int32",
    "tau": "float32",
    "sin": "float32",
    "cos": "float32",
    "tau_dot": "float32",
    "straight": "bool",
    "steady": "bool",
    "retained": "bool",
}
"""Column → dtype of the interim parquet tables, in column order."""
INTERIM_COLUMNS: tuple[str, ...] = tuple(INTERIM_DTYPES)
SORT_KEYS: tuple[str, ...] = ("participant", "trial_index", "time_s")

_TAU_MAX32 = np.nextafter(np.float32(1.0), np.float32(0.0))


@dataclass(frozen=True)
class TrialLabels:
    """What identifies a trial in the interim table."""

    participant: str
    trial: str
    trial_index: int
    condition: str
    split: str
    side: str


def trial_columns(
    *,
    labels: TrialLabels,
    time_s: np.ndarray,
    channels: np.ndarray,
    fsr: np.ndarray | None,
    hs_times_s: np.ndarray,
    straight_cycles: np.ndarray | None,
    steady_cycles: np.ndarray | None,
) -> dict[str, np.ndarray]:
    """Numeric columns of one trial (string labels are added at concatenation).

    ``channels`` is (n, 7) in ``conventions.CHANNELS`` order and SI units; ``hs_times_s`` are the
    heel strikes (s, any time base resolution); cycle k spans hs[k] <= t < hs[k+1] and gets the
    phase targets of ``conventions.phase_targets``. ``straight_cycles`` / ``steady_cycles`` are
    per-cycle flags (len = n_hs - 1), or None for "True everywhere". The ``hs`` column marks the
    first sample at or after each heel strike.
    """
    t = np.asarray(time_s, dtype=np.float64)
    n = t.size
    hs_times = np.asarray(hs_times_s, dtype=np.float64)
    n_cycles = max(hs_times.size - 1, 0)
    targets = phase_targets(t, hs_times)
    cycle = targets["cycle"]
    in_cycle = cycle >= 0
    hs = np.zeros(n, dtype=bool)
    at = np.searchsorted(t, hs_times, side="left")
    hs[at[at < n]] = True

    def per_sample(flags: np.ndarray | None) -> np.ndarray:
        if flags is None:
            return np.ones(n, dtype=bool)
        flags = np.asarray(flags, dtype=bool)
        if flags.size != n_cycles:
            raise ValueError(f"{flags.size} cycle flags for {n_cycles} cycles")
        out = np.zeros(n, dtype=bool)
        out[in_cycle] = flags[cycle[in_cycle]]
        return out

    straight = per_sample(straight_cycles)
    steady = per_sample(steady_cycles)
    tau = targets["tau"].astype(np.float32)
    np.minimum(tau, _TAU_MAX32, out=tau)  # float32 rounding must not reach 1.0
    cols: dict[str, np.ndarray] = {
        "trial_index": np.full(n, labels.trial_index, dtype=np.int16),
        "time_s": t,
    }
    ch = np.asarray(channels, dtype=np.float32)
    for i, name in enumerate(CHANNELS):
        cols[name] = ch[:, i]
    cols["fsr"] = np.full(n, np.nan, np.float32) if fsr is None else np.asarray(fsr, dtype=np.float32)
    cols["hs"] = hs
    cols["cycle"] = cycle.astype(np.int32)
    cols["tau"] = tau
    cols["sin"] = targets["sin"].astype(np.float32)
    cols["cos"] = targets["cos"].astype(np.float32)
    cols["tau_dot"] = targets["tau_dot"].astype(np.float32)
    cols["straight"] = straight
    cols["steady"] = steady
    cols["retained"] = in_cycle & straight & steady
    return cols


def concat_trials(parts: Sequence[tuple[TrialLabels, dict[str, np.ndarray]]]) -> pd.DataFrame:
    """One interim frame from per-trial columns, in the given (already sorted) order."""
    if not parts:
        raise ValueError("no trials to concatenate")
    lengths = np.array([cols["time_s"].size for _, cols in parts])
    data: dict[str, object] = {}
    for name in STRING_COLUMNS:
        values = np.array([getattr(lab, name) for lab, _ in parts], dtype=object)
        data[name] = pd.array(np.repeat(values, lengths), dtype="string")
    numeric = [c for c in INTERIM_COLUMNS if c not in STRING_COLUMNS]
    for name in numeric:
        data[name] = np.concatenate([cols[name] for _, cols in parts])
    frame = pd.DataFrame({c: data[c] for c in INTERIM_COLUMNS})
    return frame.astype(INTERIM_DTYPES)


def check_interim(frame: pd.DataFrame, *, what: str = "interim table") -> None:
    """Raise ``ValueError`` unless ``frame`` has exactly the interim columns, dtypes and order."""
    if tuple(frame.columns) != INTERIM_COLUMNS:
        raise ValueError(f"{what}: columns {list(frame.columns)}, expected {list(INTERIM_COLUMNS)}")
    wrong = {c: str(frame[c].dtype) for c, d in INTERIM_DTYPES.items() if str(frame[c].dtype) != d}
    if wrong:
        raise ValueError(f"{what}: wrong dtypes {wrong}, expected {INTERIM_DTYPES}")
    keys = frame[list(SORT_KEYS)]
    order = np.lexsort((keys["time_s"].to_numpy(), keys["trial_index"].to_numpy(),
                        keys["participant"].to_numpy(dtype=object)))
    if not np.array_equal(order, np.arange(len(frame))):
        raise ValueError(f"{what}: rows are not sorted by {SORT_KEYS}")


def summarize(frame: pd.DataFrame) -> dict[str, int]:
    """Counts of an interim table: participants, trials, cycles, retained cycles, samples."""
    key = ["participant", "trial"]
    cycles = frame.loc[frame["cycle"] >= 0, key + ["cycle"]].drop_duplicates()
    retained = frame.loc[frame["retained"], key + ["cycle"]].drop_duplicates()
    return {
        "participants": int(frame["participant"].nunique()),
        "trials": int(frame[key].drop_duplicates().shape[0]),
        "cycles": int(len(cycles)),
        "retained_cycles": int(len(retained)),
        "samples": int(len(frame)),
        "retained_samples": int(frame["retained"].sum()),
    }
