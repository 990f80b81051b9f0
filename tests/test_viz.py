"""Rerun recordings of a replay: written atomically, read back with rerun's own reader."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from rerun.chunk import RrdReader

from gaittools.conventions import CHANNELS, encode_phase
from gaittools.viz import VizError, record_participant, session_time


def _logs(n_trials=2, n_per=150):
    rows, cyc = [], []
    for k in range(n_trials):
        t = 2.0 + np.arange(n_per) * 0.01  # trial-local time, not starting at 0
        tau = (t * 0.8) % 1.0
        s, c = encode_phase(tau)
        sh, ch = encode_phase(tau + 0.02)
        for stage in ("baseline", "stage1", "stage2"):
            rows.append(pd.DataFrame({"participant": "S01", "trial": f"NA_T{k + 2}", "trial_index": k + 2,
                                      "time_s": t, "sin": s, "cos": c, "sin_hat": sh, "cos_hat": ch,
                                      "stage": stage}))
        cyc.append({"replay_index": k, "rmse_pct": 2.0, "rmse_pct_stage1": 2.5, "rmse_pct_baseline": 8.0,
                    "triggered": bool(k % 2)})
    samples = pd.concat(rows, ignore_index=True)
    signals = samples[samples["stage"] == "stage2"][["trial", "time_s"]].copy()
    for i, ch_name in enumerate(CHANNELS):
        signals[ch_name] = float(i)
    return samples, pd.DataFrame(cyc), signals


def _value(attr):
    """Chunk attributes are properties or methods depending on the rerun release."""
    return attr() if callable(attr) else attr


def _entities(path):
    counts: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        if not _value(chunk.is_static):
            entity = str(_value(chunk.entity_path))
            counts[entity] = counts.get(entity, 0) + int(_value(chunk.num_rows))
    return counts


def test_recording_holds_every_series(tmp_path):
    samples, cycles, signals = _logs()
    path = record_participant(samples, cycles, tmp_path / "S01.rrd", signals=signals)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["S01.rrd"]  # no temporary file left
    counts = _entities(path)
    n = len(samples) // 3
    for entity in ("/phase/true", "/phase/stage2", "/error/baseline", "/signals/acc/x", "/signals/pitch"):
        assert counts.get(entity) == n, (entity, counts)
    assert counts["/cycles/rmse/stage2"] == len(cycles)
    assert counts["/cycles/triggered"] == len(cycles)


def test_session_time_lays_trials_end_to_end():
    samples, _, _ = _logs()
    first = samples[samples["stage"] == "stage2"]
    t = session_time(first)
    assert np.all(np.diff(t) > 0)
    jump = t[150] - t[149]
    assert jump == pytest.approx(1.0)  # the next trial starts one TRIAL_GAP_S after the last sample


def test_bad_logs_are_named(tmp_path):
    samples, cycles, signals = _logs()
    with pytest.raises(VizError, match="sin_hat"):
        record_participant(samples.drop(columns="sin_hat"), cycles, tmp_path / "x.rrd")
    with pytest.raises(VizError, match="pitch"):
        record_participant(samples, cycles, tmp_path / "x.rrd", signals=signals.drop(columns="pitch"))
    assert not (tmp_path / "x.rrd").exists()
