"""Personalize every stroke participant of a cohort with one configuration and summarize.

One pre-trained model, one Stage 1 and one Stage 2 configuration (the ``stage1:`` / ``stage2:``
sections), every participant of the interim exo table with its alignment R: a separate copy of
the model per participant (:class:`gaittools.personalize.Personalizer` never modifies the
pre-trained model). The group figures come from :func:`gaittools.metrics.evaluate_predictions`
over the pooled per-sample logs, so they are the paper's: participant value = mean over its
cycles, group = mean ± SD (ddof = 1) over participants; baseline (aligned, zero-shot), Stage 1
and Stage 1+2 are scored on identical samples.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd
from torch import nn
from tqdm import tqdm

from gaittools.metrics import evaluate_predictions, percent_reduction
from gaittools.personalize import Personalizer
from gaittools.stage2 import STAGES

CYCLE_PLOT_COLUMNS: tuple[str, ...] = ("participant", "replay_index", "trial", "condition", "rmse_pct_baseline",
                                       "rmse_pct_stage1", "rmse_pct", "triggered", "in_force_from")


class CohortError(ValueError):
    """The cohort cannot be personalized (a participant without a rotation, an empty table)."""


def personalize_cohort(exo: pd.DataFrame, pretrained: nn.Module, rotations: Mapping[str, Any], *,
                       params: Mapping[str, Any], out_dir: str | Path | None = None,
                       participants: list[str] | None = None, progress: bool = True
                       ) -> tuple[pd.DataFrame, pd.DataFrame, dict[str, Any]]:
    """Stage 1 + Stage 2 for every participant; returns (per-participant table, per-cycle table,
    JSON-ready summary). With ``out_dir`` each participant's run (checkpoint, adapters, replay logs,
    report) is written to ``out_dir/<participant>/``.
    """
    pids = participants or sorted(map(str, pd.unique(exo["participant"])))
    if not pids:
        raise CohortError("exo table: no participant")
    missing = [p for p in pids if p not in rotations]
    if missing:
        raise CohortError(f"alignment: no rotation R for participant(s) {missing}")
    samples, cycles, rows = [], [], []
    for pid in tqdm(pids, desc=f"personalize {getattr(pretrained, 'arch', '')}", disable=not progress):
        frame = exo[exo["participant"] == pid].reset_index(drop=True)
        run = Personalizer(stage1=params["stage1"], stage2=params["stage2"], pitch=params["personalize"]["pitch"],
                           seed=int(params["seed"]), window=int(params["windows"]["length"]),
                           metrics=params.get("metrics", {})).fit(frame, pretrained, rotation=rotations[pid],
                                                                  name=pid)
        if out_dir is not None:
            run.write(Path(out_dir) / pid, meta={"arch": getattr(pretrained, "arch", None)})
        samples.append(run.samples_)
        cycles.append(run.cycles_.assign(participant=pid))
        s = run.summary_
        rows.append({"participant": pid, **{f"rmse_pct_{k}": s[k]["rmse_pct"] for k in STAGES},
                     **{f"f1_{k}": s[k]["f1"] for k in STAGES},
                     "updates": int(run.stage2_.update_count_), "cycles": int(len(run.cycles_)),
                     "l_ref": float(run.l_ref_), "pitch_source": run.pitch_["source"]})
        # wall-clock figures stay in the run folders (report.json), out of the DVC metrics
    table = pd.DataFrame(rows)
    all_samples = pd.concat(samples, ignore_index=True)
    summary: dict[str, Any] = {"participants": pids, "stages": {}}
    for stage in STAGES:
        _, _, summ = evaluate_predictions(all_samples[all_samples["stage"] == stage], **dict(params.get("metrics", {})))
        summary["stages"][stage] = summ
    before = table.set_index("participant")
    summary["reduction_pct"] = {
        "stage1_vs_baseline": percent_reduction(before["rmse_pct_baseline"], before["rmse_pct_stage1"]),
        "stage12_vs_baseline": percent_reduction(before["rmse_pct_baseline"], before["rmse_pct_stage2"]),
        "stage12_vs_stage1": percent_reduction(before["rmse_pct_stage1"], before["rmse_pct_stage2"]),
    }
    summary["updates"] = {"mean": float(table["updates"].mean()), "per_participant":
                          dict(zip(table["participant"], table["updates"].astype(int).tolist()))}
    summary["per_participant"] = {pid: {k: (None if isinstance(v, float) and v != v else v) for k, v in row.items()}
                                  for pid, row in table.set_index("participant").to_dict(orient="index").items()}
    summary["beats_baseline"] = {
        "stage1_all": bool((table["rmse_pct_stage1"] < table["rmse_pct_baseline"]).all()),
        "stage12_all": bool((table["rmse_pct_stage2"] < table["rmse_pct_baseline"]).all()),
    }
    cycle_table = pd.concat(cycles, ignore_index=True)[list(CYCLE_PLOT_COLUMNS)]
    return table, cycle_table, summary
