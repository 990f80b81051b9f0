"""The study's files: ``data/study/<arch>/results.json`` + ``cycles.parquet`` (CONTRACT.md) and the
run folders of the MAIN variant, ``data/runs/personalize/<arch>/<pid>/`` (the layout of
:meth:`gaittools.personalize.Personalizer.write`, read by the ``visualize`` and ``timing`` stages)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from gaittools._atomic import atomic_path, write_json, write_parquet

RESULTS_FILE = "results.json"
CYCLES_FILE = "cycles.parquet"


def write_study(out_dir: str | Path, study: Mapping[str, Any]) -> dict[str, Path]:
    """Write results.json and cycles.parquet into ``out_dir`` (the folder replaced atomically)."""
    out = Path(out_dir)
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        write_json(tmp / RESULTS_FILE, study["results"])
        write_parquet(tmp / CYCLES_FILE, study["cycles"])
    return {"results": out / RESULTS_FILE, "cycles": out / CYCLES_FILE}


def stage1_from_selection(sel: Mapping[str, Any], pretrained: torch.nn.Module, *,
                          stage1_params: Mapping[str, Any]):
    """A :class:`~gaittools.stage1.Stage1Calibration` holding the fold's selected snapshot (no training)."""
    import copy

    from gaittools.stage1 import Stage1Calibration
    from gaittools.study.runs import STAGE1_KEYS

    c = sel["stage1_candidate"]
    ep = int(sel["epochs"])
    meta = sel["stage1_meta"]
    kw = {k: stage1_params[k] for k in STAGE1_KEYS if stage1_params.get(k) is not None}
    cal = Stage1Calibration(method=c["method"], lr=float(c["lr"]),
                            lwf_lambda=0.0 if c["lwf_lambda"] is None else float(c["lwf_lambda"]), epochs=[ep],
                            seed=int(sel["seed_stage1"]), **kw)
    state = sel["state"]()
    model = copy.deepcopy(pretrained)
    model.load_state_dict(state, strict=True)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    cal.model_ = model
    cal.epochs_ = [ep]
    cal.snapshots_ = {ep: state}
    cal.l_ref_ = {ep: float(sel["l_ref"])}
    cal.history_ = pd.DataFrame(meta["history"][:ep], columns=["epoch", "loss", "task_loss", "distill_loss"]).astype(float)
    cal.history_["epoch"] = cal.history_["epoch"].astype(int)
    cal.n_windows_ = int(meta["n_windows"])
    cal.n_cycles_ = int(meta["n_cycles"])
    cal.train_time_s_ = float("nan")
    cal.teacher_time_s_ = float("nan")
    return cal


def write_main_runs(runs_dir: str | Path, study: Mapping[str, Any], exo: pd.DataFrame,
                    pretrained: torch.nn.Module, rotations: Mapping[str, Any], *, params: Mapping[str, Any],
                    progress: bool = False) -> dict[str, Any]:
    """Run folders of the main variant with each fold's selected configuration (Stage 1 snapshot from
    the study's cache, Stage 2 replayed with the same seed: the figures equal results.json's)."""
    from tqdm import tqdm

    from gaittools.personalize import Personalizer

    main = study["results"]["main"]
    pids = study["inputs"]["participants"]
    docs: dict[str, Any] = {}
    with atomic_path(runs_dir) as tmp:
        tmp.mkdir(parents=True)
        for pid in tqdm(pids, desc=f"study {pretrained.arch}: run folders", disable=not progress):
            sel = study["selected"][(main, pid)]
            c2 = sel["stage2_candidate"]
            s2 = dict(params["stage2"])
            if c2 is not None:
                s2.update({k: c2[k] for k in ("policy", "lr", "r", "alpha")})
                if c2["gamma"] is not None:
                    s2["gamma"] = c2["gamma"]
            frame = exo[exo["participant"] == pid].reset_index(drop=True)
            run = Personalizer(stage1=params["stage1"], stage2=s2, pitch=params["personalize"]["pitch"],
                               seed=int(sel["seed_stage2"]), window=int(params["windows"]["length"]),
                               metrics=params.get("metrics", {}))
            cal = stage1_from_selection(sel, pretrained, stage1_params=params["stage1"])
            run.adopt_stage1(frame, pretrained, rotation=rotations[pid], stage1=cal, name=pid)
            if c2 is not None:
                run.replay(pretrained, name=pid)
            run.write(tmp / pid, meta={"arch": pretrained.arch, "study_variant": main,
                                       "loso_fold": study["results"]["variants"][main]["folds"][pid]})
            docs[pid] = run
    return docs


__all__ = ["CYCLES_FILE", "RESULTS_FILE", "stage1_from_selection", "write_main_runs", "write_study"]
