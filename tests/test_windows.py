"""Causal window dataset: views, labels at the last sample, trial boundaries, normalization."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from gaittools.conventions import CHANNELS, TARGETS, WINDOW_SAMPLES
from gaittools.windows import WindowDataset, WindowError, channel_stats, stats_tensors

W = WINDOW_SAMPLES


def _frame(lengths=(300, 150, 100, 260), seed=0) -> pd.DataFrame:
    """Trials of the given lengths; acc_x = global sample index, acc_y = trial number,
    sin = global index (so a window's label identifies its sample); retained has gaps."""
    rng = np.random.default_rng(seed)
    rows = []
    g = 0
    for k, n in enumerate(lengths):
        idx = np.arange(g, g + n)
        df = pd.DataFrame({
            "participant": f"S{1 + k // 2:02d}",
            "trial": f"T{k}",
            "trial_index": np.int16(k % 2 + 1),
            "condition": "healthy",
            "split": "train",
            "time_s": np.arange(n) * 0.01,
            "cycle": (np.arange(n) // 100).astype(np.int32),
        })
        for j, c in enumerate(CHANNELS):
            df[c] = rng.normal(size=n).astype(np.float32) * (j + 1)
        df["acc_x"] = idx.astype(np.float32)
        df["acc_y"] = np.float32(k)
        df["sin"] = idx.astype(np.float32)
        df["cos"] = -idx.astype(np.float32)
        df["tau_dot"] = np.float32(1.0)
        retained = rng.random(n) > 0.2
        retained[: n // 10] = False
        df["retained"] = retained
        rows.append(df)
        g += n
    return pd.concat(rows, ignore_index=True)


def _brute_force_ends(frame: pd.DataFrame) -> np.ndarray:
    ends = []
    pos = frame.groupby(["participant", "trial"], sort=False).cumcount().to_numpy()
    for i in range(len(frame)):
        if frame["retained"].iloc[i] and pos[i] >= W - 1:
            ends.append(i)
    return np.asarray(ends)


def test_window_is_a_view_of_the_base_tensor():
    ds = WindowDataset.from_frame(_frame())
    ptr = ds.signals.untyped_storage().data_ptr()
    for i in (0, len(ds) // 2, len(ds) - 1):
        x, _ = ds[i]
        assert x.shape == (W, len(CHANNELS))
        assert x.untyped_storage().data_ptr() == ptr
        assert ds.window_view(i).untyped_storage().data_ptr() == ptr
    # the all-windows view itself is not a materialized copy
    assert ds._windows.untyped_storage().data_ptr() == ptr
    assert ds._windows.untyped_storage().nbytes() == ds.signals.untyped_storage().nbytes()


def test_last_sample_is_the_labelled_sample():
    frame = _frame()
    ds = WindowDataset.from_frame(frame)
    for i in range(len(ds)):
        x, y = ds[i]
        e = int(ds.ends[i])
        assert x[-1, CHANNELS.index("acc_x")].item() == e
        assert y[TARGETS.index("sin")].item() == e
        assert torch.equal(x[-1], ds.signals[e])
        # causal: the window is exactly the 120 samples up to and including e
        assert torch.equal(x[:, 0], torch.arange(e - W + 1, e + 1, dtype=torch.float32))


def test_valid_ends_are_retained_samples_with_full_history():
    frame = _frame()
    ds = WindowDataset.from_frame(frame)
    np.testing.assert_array_equal(ds.ends, _brute_force_ends(frame))
    # the 100-sample trial is too short for any window
    assert not np.any(frame["trial"].to_numpy()[ds.ends] == "T2")


def test_no_window_crosses_a_trial_boundary():
    ds = WindowDataset.from_frame(_frame())
    x, y = ds.batch(torch.arange(len(ds)))
    trial_ch = x[:, :, CHANNELS.index("acc_y")]
    assert torch.all(trial_ch == trial_ch[:, :1])
    # consecutive samples inside every window
    assert torch.all(torch.diff(x[:, :, 0], dim=1) == 1)


def test_batch_gathers_the_same_windows_as_the_views():
    ds = WindowDataset.from_frame(_frame())
    idx = torch.tensor([0, 5, len(ds) - 1, 3])
    x, y = ds.batch(idx)
    assert x.shape == (4, W, len(CHANNELS)) and y.shape == (4, len(TARGETS))
    for b, i in enumerate(idx.tolist()):
        xi, yi = ds[i]
        assert torch.equal(x[b], xi) and torch.equal(y[b], yi)


def test_subsample_keeps_every_kth_end_per_trial_and_shares_storage():
    ds = WindowDataset.from_frame(_frame())
    sub = ds.subsample(4)
    assert sub.signals is ds.signals
    trial = ds.meta["trial"].to_numpy()
    for t in np.unique(trial[ds.ends]):
        full = ds.ends[trial[ds.ends] == t]
        np.testing.assert_array_equal(sub.ends[trial[sub.ends] == t], full[::4])
    # the offsets partition the ends
    parts = [ds.subsample(4, k).ends for k in range(4)]
    np.testing.assert_array_equal(np.sort(np.concatenate(parts)), ds.ends)
    with pytest.raises(WindowError, match="stride"):
        ds.subsample(0)
    with pytest.raises(WindowError, match="offset"):
        ds.subsample(4, 4)


def test_chunks_own_every_valid_end_exactly_once_with_full_history():
    ds = WindowDataset.from_frame(_frame())
    length = W + 40
    starts, owned = ds.chunks(length)
    counts = np.zeros(ds.signals.shape[0], dtype=int)
    for s, own in zip(starts, owned):
        pos = np.flatnonzero(own)
        assert np.all(pos >= W - 1)  # full history inside the chunk
        counts[s + pos] += 1
        # the chunk lies inside one trial
        t = ds.meta["trial"].to_numpy()[s: s + length]
        assert np.all(t == t[0])
    reachable = np.setdiff1d(ds.ends, ds.uncovered_ends(length))
    assert np.all(counts[reachable] == 1)
    assert counts.sum() == reachable.size
    x, y = ds.chunk_batch(starts[:3], length)
    assert x.shape == (3, length, len(CHANNELS)) and y.shape == (3, length, len(TARGETS))
    assert torch.equal(x[1], ds.signals[starts[1]: starts[1] + length])


def test_channel_stats_use_retained_samples_only_and_per_channel():
    frame = _frame()
    frame.loc[~frame["retained"], "gyr_z"] = 1e6  # outside retained cycles: must not matter
    ds = WindowDataset.from_frame(frame)
    stats = channel_stats(ds)
    x = frame.loc[frame["retained"], list(CHANNELS)].to_numpy(dtype=np.float64)
    np.testing.assert_allclose(stats["mean"], x.mean(axis=0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(stats["std"], x.std(axis=0), rtol=1e-5)
    assert stats["channels"] == list(CHANNELS)
    mean, std = stats_tensors(stats)
    assert mean.shape == (len(CHANNELS),) and std.dtype == torch.float32
    with pytest.raises(WindowError, match="channel order"):
        stats_tensors({**stats, "channels": list(reversed(CHANNELS))})


def test_prediction_table_pairs_predictions_with_their_samples():
    ds = WindowDataset.from_frame(_frame())
    pred = np.zeros((len(ds), 3))
    pred[:, 0] = ds.ends
    tab = ds.prediction_table(pred)
    np.testing.assert_array_equal(tab["sin"].to_numpy(), tab["sin_hat"].to_numpy())
    assert list(tab["time_s"]) == list(ds.meta["time_s"].to_numpy()[ds.ends])
    with pytest.raises(WindowError, match="pred"):
        ds.prediction_table(pred[:-1])


def test_bad_tables_raise_clear_errors():
    frame = _frame()
    with pytest.raises(WindowError, match="missing columns.*gyr_y"):
        WindowDataset.from_frame(frame.drop(columns=["gyr_y"]), name="nonan.parquet")
    shuffled = pd.concat([frame.iloc[:50], frame.iloc[400:450], frame.iloc[50:100]], ignore_index=True)
    with pytest.raises(WindowError, match="not contiguous"):
        WindowDataset.from_frame(shuffled)
    bad = frame.copy()
    bad.loc[10, "pitch"] = np.nan
    with pytest.raises(WindowError, match="pitch is not finite"):
        WindowDataset.from_frame(bad)
    back = frame.copy()
    back.loc[20, "time_s"] = 0.0
    with pytest.raises(WindowError, match="time_s not increasing"):
        WindowDataset.from_frame(back)
