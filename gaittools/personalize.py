"""Personalize one participant: alignment, trustworthy pitch, Stage 1, Stage 2 replay, report.

What a lab runs the day a new participant walks in::

    gaittools personalize --checkpoint data/models/pretrained/tcn.pt \\
        --participant-dir data/synthetic/exo/S01 [--participants data/synthetic/exo/participants.csv] \\
        --out runs/S01 [--params params.yaml] [--reference data/processed/alignment.json]

(or ``python -m gaittools.personalize …``). Steps:

1. read the participant's raw exoskeleton logs with the ingestion code (``ingest.exo`` params; a
   thin adapter gives :func:`gaittools.ingest.ingest_exo` a folder with only this participant);
2. the functional alignment R from the static trial and the FIRST walking trial only
   (:func:`gaittools.align.participant_rotations`) against the reference basis of the
   pre-training data (``--reference`` / ``personalize.reference_alignment``: an alignment.json of
   the ``align`` stage; when there is none, the canonical frame, i.e. B_ref = I, see
   :func:`load_reference_basis`);
3. the trustworthy pitch in the aligned frame (:func:`prepare_participant`): the logged pitch when
   every walking trial has one and it passes the consistency check on the calibration trial,
   otherwise the causal complementary-filter pitch for every trial (the report says which, why);
4. Stage 1 (:mod:`gaittools.stage1`) on the first walking trial, Stage 2 replay
   (:mod:`gaittools.stage2`) over the rest, the aligned zero-shot baseline on the same samples;
5. writes into ``--out``: ``alignment.json``, ``stage1.pt`` (a full checkpoint),
   ``stage2_adapters.pt`` (adapter-only state), the replay logs (``samples.parquet``,
   ``cycles.parquet``, ``run.json``) and ``report.md`` / ``report.json``.

The same steps on an interim table are :class:`Personalizer` (what the study's stages call).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch import nn

from gaittools._atomic import write_json, write_text
from gaittools.align import rotate_channels
from gaittools.conventions import ACC_CHANNELS, GYR_CHANNELS, PITCH_CHANNEL, STATIC_TRIAL
from gaittools.models.checkpoint import load_checkpoint, save_checkpoint
from gaittools.pitch import DEFAULT_MIN_CORRELATION, DEFAULT_TIME_CONSTANT_S, complementary_pitch, trustworthy_pitch
from gaittools.stage1 import Stage1Calibration, calibration_dataset, first_walking_trial, stage1_from_params
from gaittools.stage2 import (
    STAGES,
    evaluation_dataset,
    predict_dataset,
    replay_samples,
    save_adapters,
    stage2_from_params,
    write_replay_logs,
)

ALIGNMENT_FILE = "alignment.json"
STAGE1_FILE = "stage1.pt"
ADAPTERS_FILE = "stage2_adapters.pt"
REPORT_JSON = "report.json"
REPORT_MD = "report.md"
PITCH_KEYS: tuple[str, ...] = ("min_correlation", "time_constant_s")


class PersonalizeError(ValueError):
    """The inputs of a personalization run are unusable (the message names the file or key)."""


# --- preparation -------------------------------------------------------------------------------


def prepare_participant(frame: pd.DataFrame, *, rotation: Any, min_correlation: float = DEFAULT_MIN_CORRELATION,
                        time_constant_s: float = DEFAULT_TIME_CONSTANT_S, name: str = "table"
                        ) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Align one participant's interim table and give it a trustworthy pitch.

    ``rotation`` (the participant's alignment entry, or a bare 3x3 R) maps acc and gyr into the
    model's frame (:func:`gaittools.align.channel_transforms`: R, and the sagittal mirror of a left
    leg). Then, in the aligned frame:
    the logged pitch is kept when the calibration (first walking) trial has a finite pitch that
    passes :func:`gaittools.pitch.pitch_consistency` against ``gyr_y`` (r >= ``min_correlation``);
    otherwise every trial's pitch is the causal complementary-filter pitch of that trial
    (``time_constant_s``). The decision uses the calibration trial only (no look-ahead); a later
    trial logged without a finite pitch gets the complementary pitch for that trial alone, listed
    in the report's ``complementary_trials``.
    Returns (the new table, the pitch report with ``source``, ``reason``, ``correlation``).
    """
    missing = [c for c in (*ACC_CHANNELS, *GYR_CHANNELS, PITCH_CHANNEL, "trial", "trial_index")
               if c not in frame.columns]
    if missing:
        raise PersonalizeError(f"{name}: missing columns {missing} (docs/formats.md section 4)")
    out = rotate_channels(frame, rotation)
    calib, _ = first_walking_trial(out, name=name)
    pitch = out[PITCH_CHANNEL].to_numpy(dtype=np.float64)
    trial_col = out["trial"].to_numpy()
    sel_c = trial_col == calib
    # The decision is made once, on the calibration trial (all an online system has seen then):
    # a later trial cannot change how earlier ones were calibrated.
    calib_logged = pitch[sel_c] if np.all(np.isfinite(pitch[sel_c])) else None
    acc_c = out.loc[sel_c, list(ACC_CHANNELS)].to_numpy(dtype=np.float64)
    gyr_c = out.loc[sel_c, list(GYR_CHANNELS)].to_numpy(dtype=np.float64)
    _, report = trustworthy_pitch(acc_c, gyr_c, calib_logged, time_constant_s=float(time_constant_s),
                                  min_correlation=float(min_correlation))
    if calib_logged is None:
        report = {**report, "reason": f"no (finite) pitch in the log of the calibration trial {calib}"}
    use_logged = report["source"] == "logged"
    new_pitch = pitch.copy()
    fallback: list[str] = []
    for t in pd.unique(out["trial"]):
        sel = trial_col == t
        if use_logged and np.all(np.isfinite(pitch[sel])):
            continue
        if use_logged and t != STATIC_TRIAL:
            fallback.append(str(t))  # a later trial logged without pitch: computed for that trial only
        acc = out.loc[sel, list(ACC_CHANNELS)].to_numpy(dtype=np.float64)
        gyr = out.loc[sel, list(GYR_CHANNELS)].to_numpy(dtype=np.float64)
        new_pitch[sel] = complementary_pitch(acc, gyr, time_constant_s=float(time_constant_s))
    report = {**report, "checked_on": calib, "complementary_trials": fallback,
              "min_correlation": float(min_correlation), "time_constant_s": float(time_constant_s)}
    out[PITCH_CHANNEL] = new_pitch.astype(frame[PITCH_CHANNEL].dtype, copy=False)
    return out, report


def load_reference_basis(path: str | Path | None) -> tuple[np.ndarray, str]:
    """The reference basis B_ref (3x3, columns e_x e_y e_z) and a description of its source.

    ``path``: an alignment.json of the ``align`` stage (``{"reference": {"basis": …}}``) or a JSON
    with a top-level ``basis``. ``None`` gives the canonical frame (identity): the functional basis
    of a right-thigh sensor in the canonical frame of gaittools.conventions, which the GaitPrint
    reference matches up to its small mounting error (gaittools.align).
    """
    if path is None:
        return np.eye(3), "canonical frame (identity; no reference alignment file given)"
    p = Path(path)
    if not p.is_file():
        raise PersonalizeError(f"{p}: reference alignment file not found")
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise PersonalizeError(f"{p}: not valid JSON ({exc})") from None
    basis = None
    if isinstance(doc, dict):
        if isinstance(doc.get("reference"), dict) and "basis" in doc["reference"]:
            basis = doc["reference"]["basis"]
        elif "basis" in doc:
            basis = doc["basis"]
    if basis is None:
        keys = sorted(doc) if isinstance(doc, dict) else type(doc).__name__
        raise PersonalizeError(f"{p}: no reference basis (expected 'reference.basis' or 'basis'); found {keys}")
    b = np.asarray(basis, dtype=np.float64)
    if b.shape != (3, 3) or not np.allclose(b @ b.T, np.eye(3), atol=1e-6) or np.linalg.det(b) < 0:
        raise PersonalizeError(f"{p}: the reference basis must be a 3x3 rotation matrix, got {basis!r}")
    return b, f"{p} (reference.basis)"


# --- the algorithm -----------------------------------------------------------------------------


def _stage1_epochs(cal: Stage1Calibration) -> int:
    return int(cal.epochs_[-1])


def _percentile(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if x.size else None


def _mean(x: np.ndarray) -> float | None:
    return float(np.mean(x)) if x.size else None


class Personalizer:
    """Stage 1 + Stage 2 for one participant's interim table (docs/formats.md section 4).

    Parameters (stored; used by :meth:`fit`)
    ----------
    stage1, stage2 : the ``stage1:`` / ``stage2:`` sections of params.yaml (Stage 1 trains to the
        largest of ``stage1.epochs`` and continues with that snapshot).
    pitch : ``personalize.pitch`` (keys ``min_correlation``, ``time_constant_s``).
    seed : the study seed (Stage 1 minibatches and dropout, LoRA init, Stage 2 minibatches).
    window : samples per causal window.
    metrics : the ``metrics:`` section (keywords of gaittools.metrics.evaluate_predictions).

    Results: ``frame_`` (aligned, trustworthy pitch), ``pitch_`` (report), ``rotation_`` (3x3),
    ``stage1_`` (:class:`~gaittools.stage1.Stage1Calibration`), ``stage1_model_``, ``l_ref_``,
    ``stage2_`` (:class:`~gaittools.stage2.Stage2Replay`), ``samples_`` (per-sample log, all stages),
    ``cycles_`` (per-cycle log), ``summary_`` (per stage: RMSE %GC, R², F1 of the participant),
    ``run_`` (the run JSON), ``timings_`` (s).
    """

    def __init__(self, *, stage1: Mapping[str, Any] | None = None, stage2: Mapping[str, Any] | None = None,
                 pitch: Mapping[str, Any] | None = None, seed: int = 0, window: int = 120,
                 metrics: Mapping[str, Any] | None = None) -> None:
        self.stage1 = stage1
        self.stage2 = stage2
        self.pitch = pitch
        self.seed = seed
        self.window = window
        self.metrics = metrics

    def calibrate(self, frame: pd.DataFrame, pretrained: nn.Module, *, rotation: Any,
                  name: str = "table") -> Personalizer:
        """Alignment, trustworthy pitch and Stage 1 only (what a lab can run with the first trial alone):
        sets ``participant_``, ``alignment_``, ``rotation_``, ``frame_``, ``pitch_``, ``stage1_``,
        ``stage1_model_``, ``l_ref_``, ``calibration_`` (in-sample RMSE of the pre-trained and the Stage 1
        model on the calibration windows). ``pretrained`` is not modified."""
        return self._calibrate(frame, pretrained, rotation=rotation, name=name,
                               stage1=lambda calib: stage1_from_params(dict(self.stage1 or {}),
                                                                       seed=int(self.seed)).fit(pretrained, calib))

    def adopt_stage1(self, frame: pd.DataFrame, pretrained: nn.Module, *, rotation: Any,
                     stage1: Stage1Calibration, name: str = "table") -> Personalizer:
        """As :meth:`calibrate`, with a Stage 1 calibration computed elsewhere (the LOSO study's
        selected snapshot: ``stage1`` is a :class:`~gaittools.stage1.Stage1Calibration` whose
        ``epochs_``, ``snapshots_``, ``l_ref_``, ``history_``, ``model_``, ``n_windows_``, ``n_cycles_``
        are set, its largest epoch count the selected one). No training happens here."""
        return self._calibrate(frame, pretrained, rotation=rotation, name=name, stage1=lambda calib: stage1)

    def _calibrate(self, frame: pd.DataFrame, pretrained: nn.Module, *, rotation: Any, name: str,
                   stage1: Callable[[Any], Stage1Calibration]) -> Personalizer:
        """The shared body of :meth:`calibrate` and :meth:`adopt_stage1`: ``stage1`` maps the
        calibration windows to the fitted (or adopted) Stage 1 calibration."""
        pitch_cfg = dict(self.pitch or {})
        unknown = sorted(set(pitch_cfg) - set(PITCH_KEYS))
        if unknown:
            raise PersonalizeError(f"personalize.pitch: unknown key(s) {unknown}; valid: {list(PITCH_KEYS)}")
        pids = pd.unique(frame["participant"]) if "participant" in frame.columns else []
        if len(pids) != 1:
            raise PersonalizeError(f"{name}: expected one participant, got {sorted(map(str, pids))}")
        self.participant_ = str(pids[0])
        self._t_start = time.perf_counter()
        self.alignment_ = rotation
        self.rotation_ = np.asarray(rotation["R"] if isinstance(rotation, Mapping) else rotation,
                                    dtype=np.float64)
        self.frame_, self.pitch_ = prepare_participant(frame, rotation=rotation, name=name, **pitch_cfg)
        calib = calibration_dataset(self.frame_, window=int(self.window), name=name)
        self.stage1_ = stage1(calib)
        ep = _stage1_epochs(self.stage1_)
        self.stage1_model_ = self.stage1_.model_at(ep)
        self.l_ref_ = float(self.stage1_.l_ref_[ep])
        self.calibration_ = {
            "n_cycles": int(self.stage1_.n_cycles_),
            "in_sample_rmse_pct": {k: _mean_cycle_rmse_of(m, calib) for k, m in
                                   (("baseline", pretrained), ("stage1", self.stage1_model_))},
        }
        self.stage2_ = None
        return self

    def fit(self, frame: pd.DataFrame, pretrained: nn.Module, *, rotation: Any,
            name: str = "table") -> Personalizer:
        """Run everything on one participant's interim table (all its trials, static included or not)
        with its alignment (the alignment entry or a bare R); ``pretrained`` is not modified."""
        self.calibrate(frame, pretrained, rotation=rotation, name=name)
        return self.replay(pretrained, name=name)

    def replay(self, pretrained: nn.Module, *, name: str = "table") -> Personalizer:
        """Stage 2 replay, the zero-shot baseline and the summaries after :meth:`calibrate` or
        :meth:`adopt_stage1` (``stage2``'s settings, ``seed``)."""
        ev = evaluation_dataset(self.frame_, window=int(self.window), name=name)
        t0 = time.perf_counter()
        baseline = predict_dataset(pretrained, ev)
        t_base = time.perf_counter() - t0
        self.stage2_ = stage2_from_params(dict(self.stage2 or {}), seed=int(self.seed)).run(
            self.stage1_model_, ev, l_ref=self.l_ref_)
        s2 = self.stage2_
        preds = {"baseline": baseline, "stage1": s2.stage1_predictions_, "stage2": s2.predictions_}
        self.samples_ = replay_samples(ev, preds, replay_index=s2.replay_index_)
        cycles = s2.cycles_.copy()
        from gaittools.stage2 import _cycle_rmse_pct  # same per-cycle RMSE as the replay's columns

        cycles["rmse_pct_baseline"] = _cycle_rmse_pct(
            pred=baseline, target=ev.targets[torch.from_numpy(ev.ends)].numpy(),
            codes=s2.replay_index_, n_cycles=len(cycles))
        self.cycles_ = cycles
        self.summary_ = self._summary()
        self.timings_ = {"stage1_train_s": self.stage1_.train_time_s_, "baseline_predict_s": t_base,
                         "stage2_prefix_s": s2.prefix_time_s_, "stage2_replay_s": s2.replay_time_s_,
                         "update_ms_mean": _mean(s2.update_times_ms_),
                         "update_ms_p99": _percentile(s2.update_times_ms_, 99),
                         "update_ms_max": float(s2.update_times_ms_.max()) if s2.update_times_ms_.size else None,
                         "total_s": time.perf_counter() - self._t_start}
        self.run_ = self._run_doc(calib_trial=first_walking_trial(self.frame_, name=name)[0], name=name)
        return self

    def _summary(self) -> dict[str, Any]:
        from gaittools.metrics import evaluate_predictions

        out: dict[str, Any] = {}
        for stage in STAGES:
            sub = self.samples_[self.samples_["stage"] == stage]
            cyc, part, summ = evaluate_predictions(sub, **dict(self.metrics or {}))
            row = part.iloc[0]
            out[stage] = {"rmse_pct": float(row["rmse_pct"]), "r2": float(row["r2"]),
                          "f1": None if not np.isfinite(row["f1"]) else float(row["f1"]),
                          "hs_timing_error_ms": None if not np.isfinite(row["hs_timing_error_ms"])
                          else float(row["hs_timing_error_ms"]),
                          "n_cycles": int(row["n_cycles"])}
        return out

    def _run_doc(self, *, calib_trial: str, name: str) -> dict[str, Any]:
        s1, s2 = self.stage1_, self.stage2_
        ev_trials = list(pd.unique(self.samples_["trial"]))
        return {
            "participant": self.participant_,
            "source": name,
            "arch": getattr(self.stage1_model_, "arch", type(self.stage1_model_).__name__),
            "seed": int(self.seed),
            "config": {"stage1": s1.config(), "stage2": s2.config(),
                       "pitch": {k: self.pitch_[k] for k in ("min_correlation", "time_constant_s")}},
            "calibration_trial": calib_trial,
            "evaluated_trials": [str(t) for t in ev_trials],
            "stage1": {"epochs": _stage1_epochs(s1), "n_windows": s1.n_windows_, "n_cycles": s1.n_cycles_,
                       "l_ref_by_epochs": {str(k): v for k, v in s1.l_ref_.items()},
                       "loss_first_epoch": float(s1.history_["task_loss"].iloc[0]),
                       "loss_last_epoch": float(s1.history_["task_loss"].iloc[-1])},
            "l_ref": self.l_ref_,
            "n_cycles": int(len(self.cycles_)),
            "n_samples": int((self.samples_["stage"] == "stage2").sum()),
            "update_count": s2.update_count_,
            "trainable_share": s2.trainable_share_,
            "lora_targets": list(s2.lora_targets_),
            "R": self.rotation_.tolist(),
            "mirrored": bool(self.alignment_.get("mirrored", False)) if isinstance(self.alignment_, Mapping)
            else False,
            "pitch_source": self.pitch_["source"],
            "pitch": self.pitch_,
            "rmse_pct": {k: v["rmse_pct"] for k, v in self.summary_.items()},
            "summary": self.summary_,
            "calibration": self.calibration_,
            "warnings": run_warnings(l_ref=self.l_ref_, summary=self.summary_, policy=s2.policy,
                                     update_count=s2.update_count_, n_cycles=int(len(self.cycles_)),
                                     loss_first=float(s1.history_["task_loss"].iloc[0]),
                                     loss_last=float(s1.history_["task_loss"].iloc[-1])),
        }

    # --- outputs ---------------------------------------------------------------------------
    def _calibration_doc(self, *, name: str) -> dict[str, Any]:
        """The run document of a calibrate-only run (no evaluation: only the calibration trial exists)."""
        s1 = self.stage1_
        calib_trial = first_walking_trial(self.frame_, name=name)[0]
        return {
            "participant": self.participant_, "source": name, "mode": "calibrate_only",
            "arch": getattr(self.stage1_model_, "arch", type(self.stage1_model_).__name__), "seed": int(self.seed),
            "config": {"stage1": s1.config(),
                       "pitch": {k: self.pitch_[k] for k in ("min_correlation", "time_constant_s")}},
            "calibration_trial": calib_trial,
            "stage1": {"epochs": _stage1_epochs(s1), "n_windows": s1.n_windows_, "n_cycles": s1.n_cycles_,
                       "l_ref_by_epochs": {str(k): v for k, v in s1.l_ref_.items()},
                       "loss_first_epoch": float(s1.history_["task_loss"].iloc[0]),
                       "loss_last_epoch": float(s1.history_["task_loss"].iloc[-1])},
            "l_ref": self.l_ref_, "R": self.rotation_.tolist(),
            "mirrored": bool(self.alignment_.get("mirrored", False)) if isinstance(self.alignment_, Mapping) else False,
            "pitch_source": self.pitch_["source"], "pitch": self.pitch_, "calibration": self.calibration_,
            "warnings": run_warnings(l_ref=self.l_ref_, summary=None, policy=None, update_count=None, n_cycles=None,
                                     loss_first=float(s1.history_["task_loss"].iloc[0]),
                                     loss_last=float(s1.history_["task_loss"].iloc[-1])),
        }

    # --- outputs ---------------------------------------------------------------------------
    def write(self, out_dir: str | Path, *, alignment: Mapping[str, Any] | None = None,
              meta: Mapping[str, Any] | None = None, timings: bool = False, name: str = "table") -> dict[str, Path]:
        """Write the Stage 1 checkpoint, the adapters and the replay logs (not after :meth:`calibrate`
        alone), ``alignment.json`` (when ``alignment`` is given) and ``report.md`` / ``report.json``
        under ``out_dir``. Wall-clock figures go into report.json only with ``timings`` (the
        one-participant command); a study's run folders stay byte-reproducible without them."""
        out = Path(out_dir)
        extra = dict(meta or {})
        paths: dict[str, Path] = {}
        calibrate_only = self.stage2_ is None
        run = self._calibration_doc(name=name) if calibrate_only else self.run_
        if not calibrate_only:
            cycles = self.cycles_
            if not timings and "update_ms" in cycles.columns:  # wall clock: only in the one-participant command
                cycles = cycles.assign(update_ms=np.nan)
            paths.update(write_replay_logs(out, samples=self.samples_, cycles=cycles, run={**run, **extra}))
        m = self.stage1_model_
        save_checkpoint(out / STAGE1_FILE, m, arch=m.arch, config=m.config,
                        meta={"stage": "stage1", "participant": self.participant_, "config": self.stage1_.config(),
                              "epochs": _stage1_epochs(self.stage1_), "l_ref": self.l_ref_,
                              "R": self.rotation_.tolist(), "pitch_source": self.pitch_["source"],
                              "history": self.stage1_.history_.to_dict(orient="records"), **extra})
        paths["stage1"] = out / STAGE1_FILE
        if not calibrate_only:
            save_adapters(out / ADAPTERS_FILE, self.stage2_, meta={"participant": self.participant_,
                                                                   "base": STAGE1_FILE, **extra})
            paths["adapters"] = out / ADAPTERS_FILE
        if alignment is not None:
            write_json(out / ALIGNMENT_FILE, dict(alignment))
            paths["alignment"] = out / ALIGNMENT_FILE
        report = {**run, **extra}
        if timings:
            report["timings"] = dict(getattr(self, "timings_", None) or
                                     {"stage1_train_s": self.stage1_.train_time_s_})
        write_json(out / REPORT_JSON, report)
        write_text(out / REPORT_MD, report_markdown(report))
        paths["report_json"] = out / REPORT_JSON
        paths["report_md"] = out / REPORT_MD
        return paths


def _rmse_equivalent_pct(phase_mse: float) -> float:
    """The %GC error of a constant phase offset whose sin/cos MSE is ``phase_mse``:
    MSE = 1 − cos(2π e), so e = acos(1 − MSE) / 2π."""
    return float(100.0 * np.arccos(np.clip(1.0 - phase_mse, -1.0, 1.0)) / (2.0 * np.pi))


SANITY: dict[str, float] = {
    "l_ref_max_pct": 8.0,
    "l_ref_min_pct": 0.3,
    "baseline_chance_pct": 25.0,
    "min_cycles_for_update_check": 10,
}
"""Run-level sanity bounds of :func:`run_warnings` (%GC equivalents of the phase MSE; a uniform
random phase is 28.9 %GC, a calibrated model 1–5)."""


def run_warnings(*, l_ref: float, summary: Mapping[str, Any] | None, policy: str | None, update_count: int | None,
                 n_cycles: int | None, loss_first: float, loss_last: float) -> list[str]:
    """Flags of a finished run, each with its figures (empty when nothing looks wrong): an L_ref far
    from a calibrated model's (Stage 1 did not fit its own trial, or fits it suspiciously perfectly),
    a Stage 1 loss that did not fall, a zero-shot baseline at chance (alignment or units), Stage 1
    worse than the baseline, no update in a conditional replay."""
    out: list[str] = []
    eq = _rmse_equivalent_pct(l_ref)
    if eq > SANITY["l_ref_max_pct"]:
        out.append(f"L_ref = {l_ref:.4g} (≈ {eq:.1f} %GC on the calibration trial, typical 1–5): Stage 1 did not fit "
                   f"its own calibration trial; check the heel strikes, the units and the alignment")
    elif eq < SANITY["l_ref_min_pct"]:
        out.append(f"L_ref = {l_ref:.4g} (≈ {eq:.2f} %GC): a near-perfect fit of the calibration trial; with "
                   f"γ·L_ref as the trigger, every later cycle will update")
    if not loss_last < loss_first:
        out.append(f"Stage 1 task loss did not fall ({loss_first:.4g} → {loss_last:.4g}): check stage1.lr and epochs")
    if summary is not None:
        b, s1 = summary["baseline"]["rmse_pct"], summary["stage1"]["rmse_pct"]
        if b > SANITY["baseline_chance_pct"]:
            out.append(f"zero-shot (aligned) RMSE {b:.1f} %GC is near chance (28.9): the alignment or the units "
                       f"are likely wrong")
        if s1 > b:
            out.append(f"Stage 1 ({s1:.2f} %GC) is worse than the zero-shot baseline ({b:.2f}) on the later trials")
    if policy == "conditional" and update_count == 0 and (n_cycles or 0) >= SANITY["min_cycles_for_update_check"]:
        out.append(f"no Stage 2 update in {n_cycles} cycles under the conditional policy (L_ref {l_ref:.4g}): "
                   f"every cycle fit better than γ·L_ref; L_ref may be inflated")
    return out


def _mean_cycle_rmse_of(model: nn.Module, dataset: Any) -> float:
    """Mean cycle RMSE (%GC) of ``model`` over the windows of ``dataset`` (one code per (trial, cycle))."""
    from gaittools.stage2 import _cycle_segments

    pred = predict_dataset(model, dataset)
    meta = dataset.meta.iloc[dataset.ends]
    trial_codes = np.searchsorted(dataset.trial_offsets, dataset.ends, side="right") - 1
    bounds = _cycle_segments(trial_codes=trial_codes, cycle=meta["cycle"].to_numpy())
    codes = np.repeat(np.arange(bounds.size - 1), np.diff(bounds))
    return _mean_cycle_rmse(pred, dataset, codes, bounds.size - 1)


def _mean_cycle_rmse(pred: np.ndarray, ev: Any, codes: np.ndarray, n_cycles: int) -> float:
    from gaittools.stage2 import _cycle_rmse_pct

    target = ev.targets[torch.from_numpy(ev.ends)].numpy()
    return float(np.mean(_cycle_rmse_pct(pred=pred, target=target, codes=codes, n_cycles=n_cycles)))


def stage1_candidates(pretrained: nn.Module, frame: pd.DataFrame, *, stage1: Mapping[str, Any], seed: int,
                      lrs: Sequence[float], lambdas: Sequence[float] = (), epochs: Sequence[int],
                      methods: Sequence[str] = ("lwf",), window: int = 120, name: str = "table",
                      keep_snapshots: bool = False) -> tuple[pd.DataFrame, dict[tuple, dict]]:
    """Every Stage 1 candidate of a LOSO grid on ONE prepared participant (:func:`prepare_participant`).

    One training per (method, lr, λ) (FT: per lr, λ is None), trained to ``max(epochs)`` with a
    snapshot at every count; every snapshot is scored by its ``l_ref`` and by ``rmse_pct``, the mean
    cycle RMSE (%GC) of its predictions over the participant's evaluated samples (the subsequent
    trials), the LOSO selection figure of the paper. ``stage1`` gives the other keys (batch_size,
    dropout). Returns (one row per candidate: participant, method, lr, lwf_lambda, epochs, l_ref,
    rmse_pct, n_cycles, train_time_s of its (method, lr, λ) run; and, with ``keep_snapshots``,
    ``{(method, lr, λ, epochs): state_dict}``).
    """
    from gaittools.stage2 import _cycle_segments

    calib = calibration_dataset(frame, window=window, name=name)
    ev = evaluation_dataset(frame, window=window, name=name)
    meta = ev.meta.iloc[ev.ends]
    trial_codes = np.searchsorted(ev.trial_offsets, ev.ends, side="right") - 1
    bounds = _cycle_segments(trial_codes=trial_codes, cycle=meta["cycle"].to_numpy())
    codes = np.repeat(np.arange(bounds.size - 1), np.diff(bounds))
    pid = str(frame["participant"].iloc[0])
    rows: list[dict[str, Any]] = []
    snaps: dict[tuple, dict] = {}
    base = {k: v for k, v in stage1.items() if k not in ("method", "lr", "lwf_lambda", "epochs")}
    for method in methods:
        lam_list: list[float | None] = [None] if method == "ft" else [float(x) for x in lambdas]
        if not lam_list:
            raise PersonalizeError("stage1 grid: LwF candidates need at least one lwf_lambda")
        for lr in lrs:
            for lam in lam_list:
                kw = {"method": method, "lr": float(lr), "epochs": list(epochs)}
                if lam is not None:
                    kw["lwf_lambda"] = lam
                cal = stage1_from_params(base, seed=int(seed), **kw).fit(pretrained, calib)
                for e in cal.epochs_:
                    m = cal.model_at(e)
                    pred = predict_dataset(m, ev)
                    rows.append({"participant": pid, "method": method, "lr": float(lr), "lwf_lambda": lam,
                                 "epochs": int(e), "l_ref": cal.l_ref_[e],
                                 "rmse_pct": _mean_cycle_rmse(pred, ev, codes, bounds.size - 1),
                                 "n_cycles": int(bounds.size - 1), "train_time_s": cal.train_time_s_})
                    if keep_snapshots:
                        snaps[(method, float(lr), lam, int(e))] = cal.snapshots_[e]
    return pd.DataFrame(rows), snaps


def select_stage1(candidates: pd.DataFrame, *, exclude: str | None = None) -> dict[str, Any]:
    """The paper's Stage 1 LOSO choice from the candidate rows of the training-side participants:
    the lowest mean (over participants) ``rmse_pct``, the lower epoch count on a tie. Returns the
    chosen (method, lr, lwf_lambda, epochs) and its mean RMSE; every configuration must have been
    scored on the same participants. The paper selects per Stage 1 objective (LwF and FT each get
    their own choice), so the rows must hold one ``method``; ``exclude`` names the held-out
    participant, which must not be among them."""
    methods = sorted(map(str, pd.unique(candidates["method"])))
    if len(methods) != 1:
        raise PersonalizeError(f"select_stage1: candidates of several methods {methods}; select each "
                               f"method separately (the paper's ablation)")
    keys = ["method", "lr", "lwf_lambda", "epochs"]
    _check_held_out(candidates, exclude, "select_stage1")
    c = candidates.assign(lwf_lambda=candidates["lwf_lambda"].astype(object).where(
        candidates["lwf_lambda"].notna(), None))
    g = c.groupby(keys, dropna=False, sort=False).agg(rmse_pct=("rmse_pct", "mean"),
                                                      n=("participant", "nunique")).reset_index()
    if g["n"].nunique() != 1:
        raise PersonalizeError("select_stage1: configurations were scored on different participants")
    best = g.sort_values(["rmse_pct", "epochs"], kind="mergesort").iloc[0]
    lam = best["lwf_lambda"]
    return {"method": str(best["method"]), "lr": float(best["lr"]),
            "lwf_lambda": None if lam is None or (isinstance(lam, float) and np.isnan(lam)) else float(lam),
            "epochs": int(best["epochs"]), "rmse_pct": float(best["rmse_pct"]), "n_participants": int(best["n"])}


def _check_held_out(candidates: pd.DataFrame, exclude: str | None, where: str) -> None:
    if exclude is not None and (candidates["participant"].astype(str) == str(exclude)).any():
        raise PersonalizeError(f"{where}: the held-out participant {exclude} is among the candidate rows; "
                               f"LOSO selection must never see it")


def select_stage2(candidates: pd.DataFrame, *, keys: Sequence[str] = ("lr", "r", "alpha", "gamma"),
                  exclude: str | None = None) -> dict[str, Any]:
    """The paper's Stage 2 LOSO choice: the lowest mean prequential ``rmse_pct`` over the
    training-side participants, the lower mean ``update_count`` on a tie. ``candidates`` has one row
    per (participant, configuration) with columns ``keys``, ``rmse_pct`` and ``update_count``; a key
    that does not apply to a policy (``gamma`` outside the conditional policy) may be None/NaN.
    ``exclude`` names the held-out participant, which must not be among the rows."""
    _check_held_out(candidates, exclude, "select_stage2")
    g = candidates.groupby(list(keys), dropna=False, sort=False).agg(
        rmse_pct=("rmse_pct", "mean"), update_count=("update_count", "mean"),
        n=("participant", "nunique")).reset_index()
    if g["n"].nunique() != 1:
        raise PersonalizeError("select_stage2: configurations were scored on different participants")
    best = g.sort_values(["rmse_pct", "update_count"], kind="mergesort").iloc[0]
    def plain(v: Any) -> Any:
        v = v.item() if hasattr(v, "item") else v
        return None if isinstance(v, float) and np.isnan(v) else v

    return {**{k: plain(best[k]) for k in keys},
            "rmse_pct": float(best["rmse_pct"]), "update_count": float(best["update_count"]),
            "n_participants": int(best["n"])}


def report_markdown(run: Mapping[str, Any]) -> str:
    """The short human report of one personalization run (or of a calibrate-only run)."""
    t = run.get("timings") or {}

    def f(x: Any, fmt: str = ".2f") -> str:
        return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)

    c1 = run["config"]["stage1"]
    s1_line = (f"- Stage 1: {c1['method']}, lr {c1['lr']:g}"
               + (f", λ {c1['lwf_lambda']:g}" if c1.get("lwf_lambda") is not None else "")
               + f", {run['stage1']['epochs']} epochs on {run['stage1']['n_cycles']} cycles "
                 f"({run['stage1']['n_windows']} windows)"
               + (f" in {f(t['stage1_train_s'])} s" if "stage1_train_s" in t else "")
               + f"; L_ref = {run['l_ref']:.4g}.")
    if run.get("mode") == "calibrate_only":
        ins = run["calibration"]["in_sample_rmse_pct"]
        lines = [
            f"# Calibration of {run['participant']} ({run['arch']}): Stage 1 only",
            "",
            f"Only the calibration trial {run['calibration_trial']} was used (no later trial to evaluate on: "
            f"`--calibrate-only`). In-sample RMSE on its {run['calibration']['n_cycles']} cycles, NOT an "
            f"evaluation: pre-trained (aligned) {f(ins['baseline'])} %GC, Stage 1 {f(ins['stage1'])} %GC.",
            "",
            s1_line,
        ]
    else:
        s = run["summary"]
        lines = [
            f"# Personalization of {run['participant']} ({run['arch']})",
            "",
            f"Calibration trial (Stage 1, alignment): {run['calibration_trial']}; evaluated trials: "
            f"{', '.join(run['evaluated_trials'])} ({run['n_cycles']} cycles, {run['n_samples']} samples, "
            f"identical for every row below).",
            "",
            "| model | RMSE (%GC) | R² | F1 | HS timing error (ms) |",
            "|---|---|---|---|---|",
        ]
        names = {"baseline": "pre-trained, aligned (zero-shot)", "stage1": "Stage 1", "stage2": "Stage 1+2"}
        for stage in STAGES:
            v = s[stage]
            lines.append(f"| {names[stage]} | {f(v['rmse_pct'])} | {f(v['r2'], '.3f')} | {f(v['f1'], '.3f')} | "
                         f"{f(v['hs_timing_error_ms'], '.1f')} |")
        c2 = run["config"]["stage2"]
        lines += [
            "",
            s1_line,
            f"- Stage 2: {c2['policy']} (γ {c2['gamma']:g}), LoRA r {c2['r']} α {c2['alpha']:g}, lr {c2['lr']:g}; "
            f"{run['update_count']} updates over {run['n_cycles']} cycles; trainable share "
            f"{100 * run['trainable_share']:.2f} %.",
        ]
        if "stage2_replay_s" in t:
            lines.append(f"- Timings: replay {f(t['stage2_replay_s'])} s (+ frozen-prefix cache "
                         f"{f(t['stage2_prefix_s'])} s); one update {f(t['update_ms_mean'], '.1f')} ms mean, "
                         f"{f(t['update_ms_p99'], '.1f')} ms p99.")
    lines.append(f"- Pitch: {run['pitch']['source']} ({run['pitch']['reason']}).")
    if "rotation_angle_deg" in run:
        lines.append(f"- Alignment: R turns the device frame by {run['rotation_angle_deg']:.1f} deg"
                     + (", then the left leg is mirrored into the right-thigh frame" if run.get("mirrored") else "")
                     + f" (reference: {run.get('reference', '?')}).")
    warn = list(run.get("warnings") or [])
    if warn:
        lines += ["", "## Warnings", ""] + [f"- ⚠ {w}" for w in warn]
    return "\n".join(lines) + "\n"


# --- one participant from raw logs ---------------------------------------------------------------


def ingest_participant(participant_dir: str | Path, *, participants: str | Path | None = None,
                       ingest_cfg: Mapping[str, Any]) -> pd.DataFrame:
    """The interim table (docs/formats.md section 4) of ONE participant's raw exoskeleton logs.

    A thin adapter over :func:`gaittools.ingest.ingest_exo`, which ingests a whole folder: it
    builds a temporary folder holding only this participant's row of ``participants`` (default:
    ``participants.csv`` beside the participant folder) and a link to its folder. Reader errors
    name the original files.
    """
    from gaittools.ingest import ingest_exo
    from gaittools.io import DataFormatError
    from gaittools.io.exo import PARTICIPANTS_FILE

    pdir = Path(participant_dir)
    if not pdir.is_dir():
        raise PersonalizeError(f"{pdir}: participant folder not found")
    table_path = Path(participants) if participants is not None else pdir.parent / PARTICIPANTS_FILE
    if not table_path.is_file():
        raise PersonalizeError(f"{table_path}: participants table not found (pass --participants; "
                               f"docs/formats.md section 2)")
    table = pd.read_csv(table_path, dtype=str, keep_default_na=False, skipinitialspace=True)
    table.columns = [c.strip() for c in table.columns]
    if "participant" not in table.columns:
        raise PersonalizeError(f"{table_path}: no 'participant' column; found {list(table.columns)}")
    pid = pdir.name
    rows = table[table["participant"].str.strip() == pid]
    if rows.empty:
        raise PersonalizeError(f"{table_path}: participant {pid} (the name of folder {pdir}) is not in the "
                               f"table; it lists {sorted(table['participant'])}")
    tmp = Path(tempfile.mkdtemp(prefix="gaittools-personalize-"))
    log_filter = _PathFilter({str(tmp / pid): str(pdir), str(tmp / PARTICIPANTS_FILE): str(table_path)})
    loggers = [logging.getLogger(name) for name in ("gaittools.io.exo", "gaittools.ingest.exo")]
    for lg in loggers:
        lg.addFilter(log_filter)
    try:
        rows.to_csv(tmp / PARTICIPANTS_FILE, index=False)
        (tmp / pid).symlink_to(pdir.resolve(), target_is_directory=True)
        try:
            frame = ingest_exo(tmp, dict(ingest_cfg))
        except DataFormatError as exc:
            raise DataFormatError(_original_path(exc.path, tmp=tmp, table=table_path, pdir=pdir),
                                  exc.problem) from None
    finally:
        for lg in loggers:
            lg.removeFilter(log_filter)
        shutil.rmtree(tmp, ignore_errors=True)
    return frame


class _PathFilter(logging.Filter):
    """Rewrites the temporary paths of :func:`ingest_participant` in log records to the real ones."""

    def __init__(self, mapping: Mapping[str, str]) -> None:
        super().__init__()
        self.mapping = dict(mapping)

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        for a, b in self.mapping.items():
            msg = msg.replace(a, b)
        record.msg, record.args = msg, ()
        return True


def _original_path(path: Path, *, tmp: Path, table: Path, pdir: Path) -> Path:
    try:
        rel = Path(path).relative_to(tmp)
    except ValueError:
        return Path(path)
    if rel.parts and rel.parts[0] == table.name and len(rel.parts) == 1:
        return table
    return pdir.joinpath(*rel.parts[1:]) if rel.parts else pdir


CANONICAL_REFERENCE = "canonical"
"""``--reference canonical`` / ``personalize.reference_alignment: canonical``: B_ref = I, asked for."""


def resolve_path(path: str | Path, *, base: str | Path | None) -> Path:
    """A path from params, resolved against ``base`` (the params file's folder) when relative, never
    against the working directory; absolute paths are kept."""
    p = Path(path)
    if p.is_absolute() or base is None:
        return p
    return Path(base) / p


def preflight(frame: pd.DataFrame, *, window: int, calibrate_only: bool, name: str) -> dict[str, Any]:
    """Everything about one participant's data that can make a run fail, checked before any training.

    The calibration (first walking) trial needs retained cycles with full windows; unless
    ``calibrate_only``, at least one later walking trial with an evaluable window. Returns the
    counts; raises :class:`PersonalizeError` with the remedy otherwise."""
    from gaittools.windows import WindowDataset

    calib, first_idx = first_walking_trial(frame, name=name)
    walking = frame[(frame["trial_index"] > 0) & (frame["trial"] != STATIC_TRIAL)]
    trials = list(pd.unique(walking["trial"]))
    sub = frame[frame["trial"] == calib].reset_index(drop=True)
    n_calib = len(WindowDataset.from_frame(sub, window=window, name=f"{name} ({calib})"))
    cycles = int(sub.loc[sub["retained"], "cycle"].nunique())
    if n_calib == 0 or cycles == 0:
        raise PersonalizeError(
            f"{name}: the calibration trial {calib} has {cycles} retained gait cycle(s) and {n_calib} windows with a "
            f"full {window}-sample history: Stage 1 needs at least one (a longer first trial, or check its heel "
            f"strikes and ingest.exo.trim_* )")
    later = walking[walking["trial_index"] > first_idx]
    n_eval = 0
    if not later.empty:
        n_eval = len(WindowDataset.from_frame(later.reset_index(drop=True), window=window, name=name))
    if not calibrate_only and n_eval == 0:
        what = "no walking trial after it" if later.empty else "no evaluable window in the later trials"
        raise PersonalizeError(
            f"{name}: {len(trials)} walking trial(s) ({', '.join(map(str, trials))}) and {what}: Stage 2 and the "
            f"evaluation need at least one later walking trial with a retained cycle; with the first trial alone, "
            f"run with --calibrate-only (Stage 1 and its report)")
    return {"calibration_trial": calib, "calibration_windows": n_calib, "calibration_cycles": cycles,
            "walking_trials": len(trials), "evaluated_windows": n_eval}


def personalize(*, checkpoint: str | Path, participant_dir: str | Path, out: str | Path,
                params: Mapping[str, Any], participants: str | Path | None = None,
                reference: str | Path | None = None, calibrate_only: bool = False,
                params_dir: str | Path | None = None) -> Personalizer:
    """Everything for one new participant from raw logs to the run folder ``out`` (see the module
    docstring). ``params`` is the whole params dict (sections ingest.exo, align, windows, metrics,
    stage1, stage2, personalize, seed); relative paths in it resolve against ``params_dir`` (the
    params file's folder). The reference alignment is required: ``reference`` or
    ``personalize.reference_alignment``, or ``"canonical"`` to ask for the canonical frame explicitly.
    Every input check runs before any training (:func:`preflight`)."""
    from gaittools.align import participant_rotations

    for key in ("ingest", "align", "stage1", "stage2"):
        if key not in params:
            raise PersonalizeError(f"params: missing section {key!r}")
    pers = dict(params.get("personalize", {}) or {})
    torch.set_num_threads(int(pers.get("num_threads", 1)))
    if not Path(checkpoint).is_file():
        raise PersonalizeError(f"{checkpoint}: checkpoint not found")
    if reference is None:
        reference = pers.get("reference_alignment")
        if reference is None:
            raise PersonalizeError("no reference alignment: pass --reference (an alignment.json of the align stage) "
                                   "or set personalize.reference_alignment; 'canonical' asks for the canonical frame")
        if str(reference) != CANONICAL_REFERENCE:
            reference = resolve_path(reference, base=params_dir)
    if str(reference) == CANONICAL_REFERENCE:
        basis_ref, ref_source = load_reference_basis(None)
        ref_source = "canonical frame (identity), asked for explicitly"
    else:
        if not Path(reference).is_file():
            raise PersonalizeError(f"{reference}: reference alignment file not found (the align stage writes it: "
                                   f"`dvc repro align`); pass --reference canonical to use the canonical frame instead")
        basis_ref, ref_source = load_reference_basis(reference)
    model, meta = load_checkpoint(checkpoint)
    window = int(params.get("windows", {}).get("length", 120))
    frame = ingest_participant(participant_dir, participants=participants, ingest_cfg=params["ingest"]["exo"])
    checks = preflight(frame, window=window, calibrate_only=calibrate_only, name=str(participant_dir))
    pid = str(frame["participant"].iloc[0])
    rot = participant_rotations(frame, basis_ref, params["align"],
                                min_pitch_corr=float((pers.get("pitch") or {}).get("min_correlation",
                                                                                   DEFAULT_MIN_CORRELATION)))[pid]
    p = Personalizer(stage1=params["stage1"], stage2=params["stage2"], pitch=pers.get("pitch"),
                     seed=int(params.get("seed", 0)), window=window, metrics=params.get("metrics"))
    if calibrate_only:
        p.calibrate(frame, model, rotation=rot, name=str(participant_dir))
    else:
        p.fit(frame, model, rotation=rot, name=str(participant_dir))
    alignment = {"participant": pid, "reference": {"basis": basis_ref.tolist(), "source": ref_source},
                 **rot, "pitch": p.pitch_}
    extra = {"checkpoint": str(checkpoint), "participant_dir": str(participant_dir), "reference": ref_source,
             "rotation_angle_deg": float(rot["rotation_angle_deg"]), "preflight": checks,
             "alignment_warnings": list(rot.get("warnings", [])),
             "pretrained": {k: meta.get(k) for k in ("stage", "best_epoch", "val_phase_loss") if k in meta}}
    p.write(out, alignment=alignment, meta=extra, timings=True, name=str(participant_dir))
    return p


# --- command line ------------------------------------------------------------------------------


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The arguments of ``gaittools personalize`` / ``python -m gaittools.personalize``."""
    from gaittools.cli import add_personalize_arguments

    return add_personalize_arguments(parser or argparse.ArgumentParser(
        prog="python -m gaittools.personalize",
        description="Personalize a pre-trained gait-phase model for one participant."))


def find_params(path: str | Path | None) -> Path:
    """The params file: ``path`` when given; else ``params.yaml`` in the working directory, else the
    repository's (beside the gaittools package, for an editable install)."""
    if path is not None:
        return Path(path)
    here = Path("params.yaml")
    if here.is_file():
        return here
    repo = Path(__file__).resolve().parents[1] / "params.yaml"
    if repo.is_file():
        return repo
    raise PersonalizeError("no params file: pass --params (none in the working directory or the repository)")


def run_cli(args: argparse.Namespace) -> int:
    from gaittools.params import load_params

    path = find_params(args.params)
    params = load_params(path)
    p = personalize(checkpoint=args.checkpoint, participant_dir=args.participant_dir, out=args.out,
                    params=params, participants=args.participants, reference=args.reference,
                    calibrate_only=bool(args.calibrate_only), params_dir=path.resolve().parent)
    if p.stage2_ is None:
        ins = p.calibration_["in_sample_rmse_pct"]
        print(f"{p.participant_} ({p.stage1_model_.arch}): Stage 1 calibrated on {p.calibration_['n_cycles']} cycles "
              f"(in-sample RMSE {ins['stage1']:.2f} %GC, pre-trained {ins['baseline']:.2f}); L_ref {p.l_ref_:.4g}; "
              f"outputs in {args.out}")
        warns = p._calibration_doc(name=str(args.participant_dir))["warnings"]
    else:
        r = p.run_["rmse_pct"]
        print(f"{p.participant_} ({p.run_['arch']}): RMSE baseline {r['baseline']:.2f} %GC, Stage 1 {r['stage1']:.2f}, "
              f"Stage 1+2 {r['stage2']:.2f}; {p.stage2_.update_count_} updates / {len(p.cycles_)} cycles; "
              f"pitch {p.pitch_['source']}; outputs in {args.out}")
        warns = p.run_["warnings"]
    for w in warns:
        print(f"warning: {w}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m gaittools.personalize …``; errors are printed as one line, exit status 2."""
    from gaittools.cli import main as cli_main

    return cli_main(["personalize", *(sys.argv[1:] if argv is None else argv)])


__all__ = [
    "PersonalizeError",
    "Personalizer",
    "build_parser",
    "ingest_participant",
    "load_reference_basis",
    "main",
    "personalize",
    "preflight",
    "prepare_participant",
    "resolve_path",
    "report_markdown",
    "select_stage1",
    "select_stage2",
    "stage1_candidates",
]

if __name__ == "__main__":
    raise SystemExit(main())
