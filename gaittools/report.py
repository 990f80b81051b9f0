"""The study's headline figures and Markdown tables, from the stages' metrics files.

``metrics/summary.json`` is small on purpose: ``dvc metrics diff`` on it reads like the paper's
tables (one number per architecture and stage). ``metrics/tables.md`` is the same, for people:
pre-training on the healthy test participants (Table S2), the zero-shot baseline with and without
alignment, and the personalization stages (baseline / Stage 1 / Stage 1+2), each as mean ± SD
over participants.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

STAGE_LABELS: dict[str, str] = {"baseline": "w/o adapt. (aligned)", "stage1": "Stage 1", "stage2": "Stage 1+2"}


def _ms(entry: Mapping[str, Any] | None, digits: int = 2) -> str:
    """'mean ± sd' of a {mean, sd, n} entry; 'N/I (n=…)' for a not-interpretable timing figure."""
    if not entry:
        return "–"
    if entry.get("status") == "N/I" or entry.get("mean") is None:
        return f"N/I (n={entry.get('n', 0)})"
    sd = entry.get("sd")
    text = f"{entry['mean']:.{digits}f}" + (f" ± {sd:.{digits}f}" if sd is not None else "")
    n, n_all = entry.get("n"), entry.get("n_all")
    return text + (f" (n={n})" if n_all is not None and n != n_all else "")


def _timing(entry: Mapping[str, Any], n_participants: int) -> str:
    t = dict(entry)
    t["n_all"] = n_participants
    return _ms(t, 1)


def summarize(pretrain: Mapping[str, Mapping[str, Any]], baseline: Mapping[str, Any],
              personalize: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Headline figures per architecture (plain floats; None where not interpretable)."""
    out: dict[str, Any] = {}
    for arch in pretrain:
        test = pretrain[arch]["test"]
        entry: dict[str, Any] = {"pretrain_test_rmse_pct": test["rmse_pct"]["mean"]}
        if arch in baseline:
            for cond in ("without_alignment", "with_alignment"):
                entry[f"zero_shot_rmse_pct_{cond}"] = baseline[arch][cond]["rmse_pct"]["mean"]
        if arch in personalize:
            stages = personalize[arch]["stages"]
            for stage, s in stages.items():
                entry[f"{stage}_rmse_pct"] = s["rmse_pct"]["mean"]
                entry[f"{stage}_f1"] = s["f1"]["mean"]
                entry[f"{stage}_hs_timing_ms"] = s["hs_timing_error_ms"].get("mean")
            entry["stage2_updates_mean"] = personalize[arch]["updates"]["mean"]
            entry["reduction_pct_stage12_vs_baseline"] = personalize[arch]["reduction_pct"]["stage12_vs_baseline"]["mean_pct"]
        out[arch] = entry
    return out


def tables_markdown(pretrain: Mapping[str, Mapping[str, Any]], baseline: Mapping[str, Any],
                    personalize: Mapping[str, Mapping[str, Any]]) -> str:
    """The three tables as Markdown (mean ± SD over participants; HS timing with its n)."""
    lines = ["# gaittools study tables", "",
             "Mean ± SD over participants (SD with ddof = 1). HS timing error includes participants with "
             "F1 ≥ 0.5; N/I: fewer than two such participants. Made by `dvc repro` (stage `report`).", "",
             "## Pre-trained models on the healthy test participants", "",
             "| model | parameters | RMSE (%GC) | R² | F1 | HS timing error (ms) |", "|---|---|---|---|---|---|"]
    for arch, m in pretrain.items():
        t = m["test"]
        lines.append(f"| {arch} | {m.get('n_parameters', '–'):,} | {_ms(t['rmse_pct'])} | {_ms(t['r2'], 3)} | "
                     f"{_ms(t['f1'])} | {_timing(t['hs_timing_error_ms'], t['n_participants'])} |")
    lines += ["", "## Zero-shot baseline on the stroke cohort", "",
              "| model | condition | RMSE (%GC) | R² | F1 | HS timing error (ms) |", "|---|---|---|---|---|---|"]
    n_stroke = len(baseline.get("evaluated", {}).get("participants", [])) or None
    for arch in pretrain:
        if arch not in baseline:
            continue
        for cond, label in (("without_alignment", "w/o alignment"), ("with_alignment", "w/ alignment")):
            c = baseline[arch][cond]
            lines.append(f"| {arch} | {label} | {_ms(c['rmse_pct'])} | {_ms(c['r2'])} | {_ms(c['f1'])} | "
                         f"{_timing(c['hs_timing_error_ms'], n_stroke or c['rmse_pct']['n'])} |")
    lines += ["", "## Personalization (one configuration: params.yaml `stage1:` / `stage2:`)", "",
              "| model | stage | RMSE (%GC) | R² | F1 | HS timing error (ms) | updates |",
              "|---|---|---|---|---|---|---|"]
    for arch in pretrain:
        if arch not in personalize:
            continue
        p = personalize[arch]
        for stage, s in p["stages"].items():
            upd = f"{p['updates']['mean']:.1f}" if stage == "stage2" else "0"
            lines.append(f"| {arch} | {STAGE_LABELS.get(stage, stage)} | {_ms(s['rmse_pct'])} | {_ms(s['r2'])} | "
                         f"{_ms(s['f1'])} | {_timing(s['hs_timing_error_ms'], s['n_participants'])} | {upd} |")
    return "\n".join(lines) + "\n"
