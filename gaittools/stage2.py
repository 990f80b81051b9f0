"""Stage 2 of the personalization: prequential cycle-by-cycle replay with LoRA updates.

The paper (Methods, "Two-stage Adaptation Strategy", (2)). Over the participant's walking trials
after the first one, in recorded order, cycle by cycle over the retained cycles (the windows whose
end sample lies in the cycle, with a full causal history in the same trial):

1. predict the whole cycle with the parameters in force (one batched forward per cycle);
2. compute ``L_t`` = phase-only MSE over the cycle's windows;
3. decide by the policy: ``conditional`` triggers when ``L_t >= γ L_ref``; ``every_cycle`` on every
   cycle; ``every_2_cycles`` on every second cycle (replay index 1, 3, 5, …: each update then
   covers two cycles that no earlier update saw);
4. when triggered, train the LoRA parameters for ONE epoch (seeded minibatches, Adam) on ``L_task``
   over the current cycle plus the previous evaluated cycle (the current one only for the first
   Stage 2 cycle).

Timing. Parameters updated from cycle t take effect at the START of cycle t+2: the asynchronous
worker trains during cycle t+1. The replay keeps a *trainer* copy of the adapters, which accumulates
every update in order (an update from t+1 starts from the trainer state after t), and a *serving*
copy, swapped in at cycle boundaries; ``in_force_from`` of a cycle is the replay index of the cycle
whose update it is served with (-1: the Stage 1 model, adapters at their zero start). Nothing is
reset at trial or condition changes: not the model, not the Adam state (persistent over the LoRA
parameters), not the buffer (the previous cycle may belong to the previous trial).

Cost. The model runs in eval() mode for prediction and for updates (no dropout), so the output of
``frozen_prefix`` is the same at every call: it is computed once for all evaluated windows and
predictions and updates run through ``adapted_suffix`` only; updates do not back-propagate below the
first adapter. For the causal TCN the cache is computed with the exact sequence form.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch import nn

from gaittools._atomic import save_torch, write_json, write_parquet
from gaittools.conventions import PREDICTION_COLUMNS, STATIC_TRIAL, TARGETS, WINDOW_SAMPLES, decode_phase
from gaittools.lora import inject_lora, lora_parameters, lora_state_dict, trainable_share
from gaittools.losses import phase_loss, task_loss
from gaittools.stage1 import first_walking_trial
from gaittools.windows import WindowDataset

POLICIES: tuple[str, ...] = ("conditional", "every_cycle", "every_2_cycles")
"""Stage 2 update policies."""
APPLY_DELAY_CYCLES: int = 2
"""An update from cycle t is in force from the start of cycle t + 2 (the paper)."""
STAGES: tuple[str, ...] = ("baseline", "stage1", "stage2")
"""Values of the ``stage`` column of the per-sample replay log."""
SAMPLES_FILE = "samples.parquet"
CYCLES_FILE = "cycles.parquet"
RUN_FILE = "run.json"
SAMPLE_COLUMNS: tuple[str, ...] = ("participant", "trial", "trial_index", "condition", "cycle", "replay_index",
                                   "time_s", *TARGETS, *PREDICTION_COLUMNS, "stage")
"""Columns of the per-sample replay log, in order."""
CYCLE_COLUMNS: tuple[str, ...] = ("replay_index", "participant", "trial", "trial_index", "condition", "cycle",
                                  "n_windows", "l_t", "rmse_pct", "rmse_pct_stage1", "rmse_pct_baseline",
                                  "triggered", "in_force_from", "update_ms", "update_windows")
"""Columns of the per-cycle replay log, in order (``rmse_pct`` is Stage 1+2's)."""


class Stage2Error(ValueError):
    """Bad Stage 2 parameters or replay data."""


# --- data --------------------------------------------------------------------------------------


def evaluation_dataset(frame: pd.DataFrame, *, window: int = WINDOW_SAMPLES, name: str = "table"
                       ) -> WindowDataset:
    """The evaluated windows of one (aligned) participant: its walking trials after the first
    (trial_index greater than the first walking trial's), in recorded order. The first walking
    trial and the static trial are in no evaluated window."""
    _, first_idx = first_walking_trial(frame, name=name)
    sub = frame[(frame["trial_index"] > first_idx) & (frame["trial"] != STATIC_TRIAL)]
    if sub.empty:
        raise Stage2Error(f"{name}: participant {frame['participant'].iloc[0]} has no walking trial "
                          f"after its first (trial_index {first_idx})")
    ti = sub["trial_index"].to_numpy()
    if np.any(np.diff(ti) < 0):
        raise Stage2Error(f"{name}: rows are not in recorded order (sort by participant, trial_index, "
                          f"time_s; docs/formats.md section 4)")
    ds = WindowDataset.from_frame(sub.reset_index(drop=True), window=window, name=name)
    for col in ("trial", "trial_index", "condition", "cycle"):
        if col not in ds.meta.columns:
            raise Stage2Error(f"{name}: missing column {col!r} (docs/formats.md section 4)")
    if len(ds) == 0:
        raise Stage2Error(f"{name}: no evaluated window (retained sample with a full {window}-sample "
                          f"history) after the first walking trial")
    return ds


# --- pure numerics -----------------------------------------------------------------------------


def _cycle_segments(*, trial_codes: np.ndarray, cycle: np.ndarray) -> np.ndarray:
    """Boundaries (n_cycles + 1,) of runs of equal (trial, cycle) in the sorted window ends."""
    n = trial_codes.shape[0]
    if n == 0:
        return np.zeros(1, dtype=np.int64)
    change = (trial_codes[1:] != trial_codes[:-1]) | (cycle[1:] != cycle[:-1])
    return np.r_[0, np.flatnonzero(change) + 1, n].astype(np.int64)


def _triggers(*, policy: str, l_t: float, l_ref: float, gamma: float, index: int) -> bool:
    """The update decision of the cycle with replay index ``index`` and loss ``l_t``."""
    if policy == "conditional":
        return bool(l_t >= gamma * l_ref)
    if policy == "every_cycle":
        return True
    if policy == "every_2_cycles":
        return index % 2 == 1
    raise Stage2Error(f"stage2.policy: expected one of {POLICIES}, got {policy!r}")


def _in_force_schedule(*, triggered: np.ndarray, delay: int = APPLY_DELAY_CYCLES) -> np.ndarray:
    """For every cycle, the index of the latest triggered cycle t with t + delay <= cycle (-1: none).
    The reference semantics the replay implements with its serving copy."""
    trig = np.asarray(triggered, dtype=bool)
    src = np.where(trig, np.arange(trig.size), -1)
    latest = np.maximum.accumulate(src) if trig.size else src
    out = np.full(trig.size, -1, dtype=np.int64)
    out[delay:] = latest[: max(trig.size - delay, 0)]
    return out


def _update_seed(seed: int, index: int) -> int:
    """Seed of the minibatch order of the update from cycle ``index`` (independent of the others)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def _update_epoch(*, suffix: nn.Module | Any, optimizer: torch.optim.Optimizer, h: torch.Tensor,
                  y: torch.Tensor, batch_size: int, generator: torch.Generator) -> int:
    """One epoch of Adam on L_task through ``suffix`` over cached prefix outputs ``h`` and targets
    ``y`` in a seeded random order. Returns the number of steps."""
    n = h.shape[0]
    order = torch.randperm(n, generator=generator)
    steps = 0
    for lo in range(0, n, batch_size):
        idx = order[lo:lo + batch_size]
        loss = task_loss(suffix(h[idx]), y[idx])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        steps += 1
    return steps


@torch.no_grad()
def prefix_cache(model: nn.Module, dataset: WindowDataset, *, batch_size: int = 1024,
                 use_sequence: bool = True) -> torch.Tensor:
    """``model.frozen_prefix`` of every window of ``dataset`` (eval mode), stacked on dim 0.

    With ``use_sequence`` and a model that has ``frozen_prefix_sequence`` (the causal TCN) each trial
    runs once as a sequence and the features at the window ends are picked (exact for a receptive
    field within the window, to float rounding)."""
    was = model.training
    model.eval()
    try:
        ends = dataset.ends
        if use_sequence and callable(getattr(model, "frozen_prefix_sequence", None)):
            parts = []
            for a, b in dataset.trials():
                lo, hi = np.searchsorted(ends, [a, b])
                if hi == lo:
                    continue
                seq = model.frozen_prefix_sequence(dataset.signals[a:b].unsqueeze(0))[0]
                parts.append(seq[torch.from_numpy(ends[lo:hi] - a)])
            return torch.cat(parts).contiguous()
        parts = []
        for lo in range(0, len(dataset), batch_size):
            x, _ = dataset.batch(torch.arange(lo, min(lo + batch_size, len(dataset))))
            parts.append(model.frozen_prefix(x))
        return torch.cat(parts).contiguous()
    finally:
        model.train(was)


@torch.no_grad()
def predict_dataset(model: nn.Module, dataset: WindowDataset, *, batch_size: int = 1024,
                    use_sequence: bool = True) -> np.ndarray:
    """(len(dataset), 3) float32 predictions in eval mode, through the same prefix cache path as the
    replay (so Stage 1 and the replay's first cycles agree exactly)."""
    h = prefix_cache(model, dataset, batch_size=batch_size, use_sequence=use_sequence)
    was = model.training
    model.eval()
    try:
        out = [model.adapted_suffix(h[lo:lo + batch_size]) for lo in range(0, h.shape[0], batch_size)]
        return torch.cat(out).numpy().astype(np.float32, copy=False)
    finally:
        model.train(was)


def _cycle_rmse_pct(*, pred: np.ndarray, target: np.ndarray, codes: np.ndarray, n_cycles: int) -> np.ndarray:
    """Per-cycle phase RMSE (%GC) with the circular error of the paper (gaittools.metrics)."""
    from gaittools.metrics import cycle_rmse_pct

    tau_hat = decode_phase(pred[:, 0], pred[:, 1])
    tau = decode_phase(target[:, 0], target[:, 1])
    series = cycle_rmse_pct(tau_hat, tau, cycle=codes)
    out = np.full(n_cycles, np.nan)
    out[series.index.to_numpy(dtype=np.int64)] = series.to_numpy()
    return out


def _copy_into(dst: list[torch.Tensor], src: list[torch.Tensor]) -> None:
    with torch.no_grad():
        for d, s in zip(dst, src):
            d.copy_(s)


# --- the algorithm -----------------------------------------------------------------------------


class Stage2Replay:
    """Prequential Stage 2 replay of one participant with LoRA updates.

    Parameters (stored; used by :meth:`run`)
    ----------
    policy : ``"conditional"`` (L_t >= γ L_ref), ``"every_cycle"`` or ``"every_2_cycles"``.
    gamma : γ of the conditional trigger (dimensionless, > 0).
    lr : Adam learning rate of the LoRA parameters.
    r, alpha : LoRA rank and scale numerator (update scaled by alpha / r).
    batch_size : windows per Adam step within an update epoch.
    seed : LoRA ``A`` initialization and the minibatch order of every update.
    prefix_batch_size : windows per forward when building the frozen-prefix cache.
    use_sequence_prefix : build the cache with the exact sequence form where the model has one.

    Results (after :meth:`run`)
    -------
    ``predictions_`` (M, 3) float32 Stage 1+2 predictions at the dataset's ends; ``stage1_predictions_``
    (M, 3) the Stage 1 model's on the same windows (same cache); ``replay_index_`` (M,) the cycle of
    every window; ``cycles_`` (DataFrame of :data:`CYCLE_COLUMNS` except the baseline RMSE, NaN);
    ``update_count_``; ``update_times_ms_`` (array, one per update); ``trainable_share_`` (fraction);
    ``lora_targets_``; ``adapters_`` (the trainer's final adapter state, CPU tensors);
    ``serving_adapters_`` (the state in force after the last cycle); ``model_`` (the injected model
    with the trainer's final adapters, eval mode); ``l_ref_``; ``prefix_time_s_`` (cache build, s);
    ``replay_time_s_`` (the cycle loop: predictions, losses, updates, s).
    """

    def __init__(self, *, policy: str = "conditional", gamma: float = 1.0, lr: float = 1e-4, r: int = 16,
                 alpha: float = 32.0, batch_size: int = 64, seed: int = 0, prefix_batch_size: int = 1024,
                 use_sequence_prefix: bool = True) -> None:
        self.policy = policy
        self.gamma = gamma
        self.lr = lr
        self.r = r
        self.alpha = alpha
        self.batch_size = batch_size
        self.seed = seed
        self.prefix_batch_size = prefix_batch_size
        self.use_sequence_prefix = use_sequence_prefix

    def _check(self, l_ref: float) -> None:
        if self.policy not in POLICIES:
            raise Stage2Error(f"stage2.policy: expected one of {POLICIES}, got {self.policy!r}")
        if not (isinstance(self.gamma, (int, float)) and np.isfinite(self.gamma) and self.gamma > 0):
            raise Stage2Error(f"stage2.gamma: expected a finite number > 0, got {self.gamma!r}")
        if not (isinstance(self.lr, (int, float)) and np.isfinite(self.lr) and self.lr > 0):
            raise Stage2Error(f"stage2.lr: expected a finite number > 0, got {self.lr!r}")
        if int(self.batch_size) != self.batch_size or self.batch_size < 1:
            raise Stage2Error(f"stage2.batch_size: expected an integer >= 1, got {self.batch_size!r}")
        if not (isinstance(l_ref, (int, float)) and np.isfinite(l_ref) and l_ref >= 0):
            raise Stage2Error(f"stage2: L_ref must be a finite number >= 0 (from Stage 1), got {l_ref!r}")

    def config(self) -> dict[str, Any]:
        """The plain-typed parameters (for logs)."""
        return {"policy": self.policy, "gamma": float(self.gamma), "lr": float(self.lr), "r": int(self.r),
                "alpha": float(self.alpha), "batch_size": int(self.batch_size), "seed": int(self.seed),
                "apply_delay_cycles": APPLY_DELAY_CYCLES}

    def run(self, model: nn.Module, dataset: WindowDataset, *, l_ref: float,
            prefix: torch.Tensor | None = None) -> Stage2Replay:
        """Replay ``dataset`` (:func:`evaluation_dataset`) from the Stage 1 ``model`` (left untouched;
        a deep copy is adapted) with the Stage 1 reference loss ``l_ref``. ``prefix``: the frozen-prefix
        cache of ``model`` over ``dataset`` (:func:`prefix_cache`, same settings) when the caller
        already has it (the LOSO study replays many candidates from one Stage 1 model); it is only read."""
        self._check(l_ref)
        self.l_ref_ = float(l_ref)
        if len(dataset) == 0:
            raise Stage2Error("stage2: the evaluation dataset has no windows")
        net = copy.deepcopy(model).eval()
        ends = dataset.ends
        meta = dataset.meta.iloc[ends].reset_index(drop=True)
        trial_codes = np.searchsorted(dataset.trial_offsets, ends, side="right") - 1
        bounds = _cycle_segments(trial_codes=trial_codes, cycle=meta["cycle"].to_numpy())
        n_cycles = bounds.size - 1
        y_all = dataset.targets[torch.from_numpy(ends)]

        t0 = time.perf_counter()
        if prefix is None:
            h_all = prefix_cache(net, dataset, batch_size=int(self.prefix_batch_size),
                                 use_sequence=bool(self.use_sequence_prefix))
        else:
            if prefix.shape[0] != len(dataset):
                raise Stage2Error(f"stage2: prefix cache has {prefix.shape[0]} rows, the dataset {len(dataset)} windows")
            h_all = prefix
        self.prefix_time_s_ = time.perf_counter() - t0
        with torch.no_grad():
            s1 = torch.cat([net.adapted_suffix(h_all[lo:lo + int(self.prefix_batch_size)])
                            for lo in range(0, h_all.shape[0], int(self.prefix_batch_size))])
        self.stage1_predictions_ = s1.numpy().astype(np.float32, copy=False)

        frozen_before = {k: v.detach().clone() for k, v in net.state_dict().items()}
        self.lora_targets_ = inject_lora(net, r=int(self.r), alpha=float(self.alpha),
                                         generator=torch.Generator().manual_seed(int(self.seed)))
        net.eval()
        self.trainable_share_ = float(trainable_share(net))
        params = lora_parameters(net)
        opt = torch.optim.Adam(params, lr=float(self.lr))
        trainer = [p.detach().clone() for p in params]
        serving = [p.detach().clone() for p in params]
        loaded = "serving"  # which copy the module's parameters hold now
        pending: dict[int, tuple[list[torch.Tensor], int]] = {}
        in_force = -1
        bs = int(self.batch_size)

        pred = np.empty((len(dataset), 3), dtype=np.float32)
        rows: list[dict[str, Any]] = []
        update_times: list[float] = []
        t_loop = time.perf_counter()
        for c in range(n_cycles):
            lo, hi = int(bounds[c]), int(bounds[c + 1])
            if c in pending:  # cycle boundary: swap in the update from cycle c - 2
                serving, in_force = pending.pop(c)
                loaded = "stale"
            if loaded != "serving":
                _copy_into(params, serving)
                loaded = "serving"
            with torch.no_grad():
                p_c = net.adapted_suffix(h_all[lo:hi])
            pred[lo:hi] = p_c.numpy()
            l_t = float(phase_loss(p_c, y_all[lo:hi]))
            trig = _triggers(policy=self.policy, l_t=l_t, l_ref=self.l_ref_, gamma=float(self.gamma), index=c)
            update_ms = float("nan")
            n_train = 0
            if trig:
                t_u = time.perf_counter()
                _copy_into(params, trainer)
                loaded = "trainer"
                start = int(bounds[c - 1]) if c > 0 else lo
                g = torch.Generator().manual_seed(_update_seed(int(self.seed), c))
                _update_epoch(suffix=net.adapted_suffix, optimizer=opt, h=h_all[start:hi], y=y_all[start:hi],
                              batch_size=bs, generator=g)
                trainer = [p.detach().clone() for p in params]
                pending[c + APPLY_DELAY_CYCLES] = (trainer, c)
                update_ms = 1e3 * (time.perf_counter() - t_u)
                update_times.append(update_ms)
                n_train = hi - start
            rows.append({"replay_index": c, "n_windows": hi - lo, "l_t": l_t, "triggered": trig,
                         "in_force_from": in_force, "update_ms": update_ms, "update_windows": n_train})
        self.replay_time_s_ = time.perf_counter() - t_loop

        _copy_into(params, serving)
        self.serving_adapters_ = lora_state_dict(net)
        _copy_into(params, trainer)
        self.adapters_ = lora_state_dict(net)
        for k, v in net.state_dict().items():  # LoRA must leave every frozen weight bit-identical
            base_key = k.replace(".base.", ".")
            if "lora_" not in k and not torch.equal(v, frozen_before[base_key]):
                raise RuntimeError(f"stage2: frozen weight {k} changed during the replay")
        self.model_ = net
        self.predictions_ = pred
        replay_index = np.repeat(np.arange(n_cycles), np.diff(bounds))
        self.replay_index_ = replay_index
        tgt = y_all.numpy()
        cyc = pd.DataFrame(rows)
        first = meta.iloc[bounds[:-1]].reset_index(drop=True)
        for col in ("participant", "trial", "trial_index", "condition", "cycle"):
            if col in first.columns:
                cyc[col] = first[col].to_numpy()
        cyc["rmse_pct"] = _cycle_rmse_pct(pred=pred, target=tgt, codes=replay_index, n_cycles=n_cycles)
        cyc["rmse_pct_stage1"] = _cycle_rmse_pct(pred=self.stage1_predictions_, target=tgt,
                                                 codes=replay_index, n_cycles=n_cycles)
        cyc["rmse_pct_baseline"] = np.nan
        self.cycles_ = cyc[[c for c in CYCLE_COLUMNS if c in cyc.columns]]
        self.update_times_ms_ = np.asarray(update_times, dtype=np.float64)
        self.update_count_ = int(len(update_times))
        return self


def stage2_from_params(section: Mapping[str, Any], *, seed: int, **overrides: Any) -> Stage2Replay:
    """A :class:`Stage2Replay` from the ``stage2:`` section of params.yaml (keys policy, gamma, lr, r,
    alpha, batch_size, prefix_batch_size, use_sequence_prefix; ``grid`` is ignored here) and the
    study seed; ``overrides`` replace keys."""
    keys = ("policy", "gamma", "lr", "r", "alpha", "batch_size", "prefix_batch_size", "use_sequence_prefix")
    unknown = sorted(set(section) - set(keys) - {"grid"})
    if unknown:
        raise Stage2Error(f"stage2: unknown key(s) {unknown}; valid: {list(keys) + ['grid']}")
    kw = {k: section[k] for k in keys if k in section}
    kw.update(overrides)
    return Stage2Replay(seed=int(seed), **kw)


# --- replay logs -------------------------------------------------------------------------------


def replay_samples(dataset: WindowDataset, predictions: Mapping[str, np.ndarray], *,
                   replay_index: np.ndarray) -> pd.DataFrame:
    """The per-sample replay log (long format, :data:`SAMPLE_COLUMNS`): one block of rows per stage
    of ``predictions`` (keys from :data:`STAGES`), every block on exactly the dataset's window ends.
    The identity of the evaluated samples across stages is asserted."""
    unknown = sorted(set(predictions) - set(STAGES))
    if unknown:
        raise Stage2Error(f"replay_samples: unknown stage(s) {unknown}; valid: {list(STAGES)}")
    blocks = []
    key_cols = ["participant", "trial", "cycle", "time_s"]
    keys0 = None
    for stage in STAGES:
        if stage not in predictions:
            continue
        t = dataset.prediction_table(np.asarray(predictions[stage]))
        t["replay_index"] = np.asarray(replay_index, dtype=np.int64)
        t["stage"] = stage
        keys = t[key_cols]
        if keys0 is None:
            keys0 = keys
        elif not keys.equals(keys0):  # pragma: no cover - construction guarantees it
            raise AssertionError(f"replay_samples: stage {stage} is not on the same samples")
        blocks.append(t)
    out = pd.concat(blocks, ignore_index=True)
    out["stage"] = out["stage"].astype("string")
    return out[[c for c in SAMPLE_COLUMNS if c in out.columns]]


def assert_same_samples(samples: pd.DataFrame) -> None:
    """Every stage of a per-sample replay log covers exactly the same samples, in the same order."""
    key_cols = ["participant", "trial", "cycle", "time_s"]
    groups = {s: g[key_cols].reset_index(drop=True) for s, g in samples.groupby("stage", sort=False)}
    if not groups:
        raise AssertionError("replay log: no samples")
    ref_stage, ref = next(iter(groups.items()))
    for stage, g in groups.items():
        if not g.equals(ref):
            raise AssertionError(f"replay log: stage {stage} is not evaluated on the samples of {ref_stage}")


def write_replay_logs(run_dir: str | Path, *, samples: pd.DataFrame, cycles: pd.DataFrame,
                      run: Mapping[str, Any]) -> dict[str, Path]:
    """Write ``samples.parquet``, ``cycles.parquet`` and ``run.json`` under ``run_dir`` (atomically)."""
    assert_same_samples(samples)
    run_dir = Path(run_dir)
    paths = {"samples": run_dir / SAMPLES_FILE, "cycles": run_dir / CYCLES_FILE, "run": run_dir / RUN_FILE}
    write_parquet(paths["samples"], samples)
    write_parquet(paths["cycles"], cycles)
    write_json(paths["run"], dict(run))
    return paths


# --- adapter files -----------------------------------------------------------------------------

ADAPTERS_FORMAT = "gaittools.lora_adapters"
ADAPTERS_VERSION = 1


def save_adapters(path: str | Path, replay: Stage2Replay, *, meta: Mapping[str, Any] | None = None) -> None:
    """Write the trainer's final adapters of ``replay`` (adapter-only state, loadable with
    ``torch.load(weights_only=True)``) with r, alpha, targets and ``meta`` (plain types)."""
    from gaittools.models.checkpoint import _check_plain

    payload = {"format": ADAPTERS_FORMAT, "version": ADAPTERS_VERSION,
               "arch": getattr(replay.model_, "arch", ""), "r": int(replay.r), "alpha": float(replay.alpha),
               "targets": list(replay.lora_targets_), "state_dict": dict(replay.adapters_),
               "serving_state_dict": dict(replay.serving_adapters_),
               "meta": _check_plain({**dict(meta or {}), "config": replay.config(), "l_ref": replay.l_ref_,
                                     "update_count": replay.update_count_}, where="meta")}
    save_torch(path, payload)


def load_adapters(path: str | Path, model: nn.Module, *, state: str = "state_dict") -> tuple[nn.Module, dict]:
    """A copy of ``model`` (the Stage 1 model) with the adapters of ``path`` injected and loaded
    (``state``: ``"state_dict"`` = the trainer's final adapters, ``"serving_state_dict"`` = those in
    force at the end of the replay). Returns (model in eval mode, meta)."""
    from gaittools.lora import load_lora_state_dict

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"adapters {p}: file not found")
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"adapters {p}: not a readable torch file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != ADAPTERS_FORMAT:
        raise ValueError(f"adapters {p}: not a gaittools adapter file (format {ADAPTERS_FORMAT!r})")
    if getattr(model, "arch", payload["arch"]) != payload["arch"]:
        raise ValueError(f"adapters {p}: saved for a {payload['arch']!r} model, got {model.arch!r}")
    net = copy.deepcopy(model)
    inject_lora(net, r=int(payload["r"]), alpha=float(payload["alpha"]), targets=payload["targets"])
    try:
        load_lora_state_dict(net, payload[state])
    except ValueError as exc:
        raise ValueError(f"adapters {p}: {exc}") from None
    return net.eval(), payload["meta"]


__all__ = [
    "APPLY_DELAY_CYCLES",
    "CYCLE_COLUMNS",
    "POLICIES",
    "SAMPLE_COLUMNS",
    "STAGES",
    "Stage2Error",
    "Stage2Replay",
    "assert_same_samples",
    "evaluation_dataset",
    "load_adapters",
    "save_adapters",
    "predict_dataset",
    "prefix_cache",
    "replay_samples",
    "stage2_from_params",
    "write_replay_logs",
]
