"""Rerun recordings of one participant's personalization: signals, phase traces, cycle errors.

``rerun data/viz/S01.rrd`` opens a recording written by :func:`record_participant`. It holds,
on a ``session_time`` timeline (s; the walking trials laid end to end in recorded order, a 1 s
gap between trials, so conditions follow each other as they were walked):

- ``signals/acc/{x,y,z}`` (m/s²), ``signals/gyr/{x,y,z}`` (rad/s), ``signals/pitch`` (rad): the
  aligned model inputs of the evaluated samples;
- ``phase/{true,baseline,stage1,stage2}``: τ in [0, 1) reconstructed from sin/cos;
- ``error/{baseline,stage1,stage2}``: circular error in %GC;

and on a ``cycle`` sequence timeline (the Stage 2 replay index):

- ``cycles/rmse/{baseline,stage1,stage2}`` (%GC) and ``cycles/triggered`` (1 = an update was
  triggered by this cycle; it is served from cycle + 2).

Nothing here launches a viewer: the file is written (atomically) and a person opens it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr

from gaittools._atomic import atomic_path
from gaittools.conventions import ACC_CHANNELS, GYR_CHANNELS, PITCH_CHANNEL, decode_phase
from gaittools.metrics import circular_error

APPLICATION_ID = "gaittools"
TRIAL_GAP_S = 1.0
STAGE_COLORS: dict[str, tuple[int, int, int]] = {
    "true": (40, 40, 40), "baseline": (160, 160, 160), "stage1": (70, 130, 220), "stage2": (220, 80, 40)}


class VizError(ValueError):
    """The replay logs cannot be turned into a recording (missing column, several participants)."""


def session_time(frame: pd.DataFrame) -> np.ndarray:
    """Session time (s) of each row: trials in ``trial_index`` order laid end to end, with a
    :data:`TRIAL_GAP_S` gap; within a trial the recorded ``time_s``."""
    for col in ("trial_index", "time_s"):
        if col not in frame.columns:
            raise VizError(f"replay log: missing column {col!r}")
    ti = frame["trial_index"].to_numpy()
    t = frame["time_s"].to_numpy(dtype=np.float64)
    if len(t) == 0:
        return t
    order, inverse = np.unique(ti, return_inverse=True)
    starts = np.full(order.size, np.inf)
    ends = np.full(order.size, -np.inf)
    np.minimum.at(starts, inverse, t)
    np.maximum.at(ends, inverse, t)
    lengths = ends - starts + TRIAL_GAP_S
    offsets = np.r_[0.0, np.cumsum(lengths)[:-1]] - starts
    return t + offsets[inverse]


def _series(rec: rr.RecordingStream, path: str, times: np.ndarray, values: np.ndarray, *, timeline: str,
            name: str, color: tuple[int, int, int] | None = None, sequence: bool = False) -> None:
    index = (rr.TimeColumn(timeline, sequence=times.astype(np.int64)) if sequence
             else rr.TimeColumn(timeline, duration=times))
    rec.log(path, rr.SeriesLines(names=name, colors=[color] if color else None), static=True)
    rec.send_columns(path, indexes=[index], columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))


def record_participant(samples: pd.DataFrame, cycles: pd.DataFrame, path: str | Path, *,
                       signals: pd.DataFrame | None = None, recording_id: str | None = None) -> Path:
    """Write the recording of one participant's replay logs (docs/formats.md §6) to ``path``.

    ``samples``: the per-sample log (all stages); ``cycles``: the per-cycle log; ``signals``
    (optional): the participant's aligned interim rows (trial, time_s and the 7 channels), of
    which the rows at the evaluated samples are recorded.
    """
    need = {"participant", "trial", "trial_index", "time_s", "sin", "cos", "sin_hat", "cos_hat", "stage"}
    missing = sorted(need - set(samples.columns))
    if missing:
        raise VizError(f"replay samples: missing columns {missing}")
    pids = pd.unique(samples["participant"])
    if len(pids) != 1:
        raise VizError(f"replay samples: expected one participant, got {sorted(map(str, pids))}")
    pid = str(pids[0])
    out = Path(path)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or f"{pid}")
    with atomic_path(out) as tmp:
        rec.save(tmp)
        first = samples[samples["stage"] == samples["stage"].iloc[0]].sort_values(["trial_index", "time_s"])
        t = session_time(first)
        _series(rec, "phase/true", t, decode_phase(first["sin"], first["cos"]), timeline="session_time",
                name="true phase", color=STAGE_COLORS["true"])
        for stage, sub in samples.groupby("stage", sort=False):
            sub = sub.sort_values(["trial_index", "time_s"])
            if len(sub) != len(first):
                raise VizError(f"replay samples: stage {stage!r} has {len(sub)} samples, expected {len(first)}")
            tau_hat = decode_phase(sub["sin_hat"], sub["cos_hat"])
            tau = decode_phase(sub["sin"], sub["cos"])
            color = STAGE_COLORS.get(str(stage))
            _series(rec, f"phase/{stage}", t, tau_hat, timeline="session_time", name=f"{stage} phase", color=color)
            _series(rec, f"error/{stage}", t, 100.0 * circular_error(tau_hat, tau), timeline="session_time",
                    name=f"{stage} error (%GC)", color=color)
        if signals is not None:
            keys = first[["trial", "time_s"]]
            sig = keys.merge(signals, on=["trial", "time_s"], how="left", validate="one_to_one")
            for col in (*ACC_CHANNELS, *GYR_CHANNELS, PITCH_CHANNEL):
                if col not in sig.columns or sig[col].isna().any():
                    raise VizError(f"signals: column {col!r} missing or not aligned with the replay samples")
                group, _, axis = col.partition("_")
                entity = f"signals/{group}/{axis}" if axis else f"signals/{group}"
                _series(rec, entity, t, sig[col].to_numpy(), timeline="session_time", name=col)
        cyc = cycles.sort_values("replay_index")
        idx = cyc["replay_index"].to_numpy()
        for stage, col in (("baseline", "rmse_pct_baseline"), ("stage1", "rmse_pct_stage1"), ("stage2", "rmse_pct")):
            if col in cyc.columns:
                _series(rec, f"cycles/rmse/{stage}", idx, cyc[col].to_numpy(), timeline="cycle", sequence=True,
                        name=f"{stage} RMSE (%GC)", color=STAGE_COLORS[stage])
        if "triggered" in cyc.columns:
            _series(rec, "cycles/triggered", idx, cyc["triggered"].astype(float).to_numpy(), timeline="cycle",
                    sequence=True, name="update triggered")
        rec.flush()
        rec.disconnect()
    return out
