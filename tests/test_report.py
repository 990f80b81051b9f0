"""The study tables and headline figures, made from the committed metrics files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gaittools.report import summarize, tables_markdown

METRICS = Path(__file__).parents[1] / "metrics"
ARCHS = ("lstm", "tcn", "transformer")


@pytest.fixture(scope="module")
def inputs():
    pre = {a: json.loads((METRICS / "pretrain" / f"{a}.json").read_text()) for a in ARCHS}
    base = json.loads((METRICS / "baseline.json").read_text())
    pers = {a: json.loads((METRICS / "personalize" / f"{a}.json").read_text()) for a in ARCHS}
    return pre, base, pers


def test_summary_carries_the_stage_figures(inputs):
    pre, base, pers = inputs
    s = summarize(pre, base, pers)
    assert set(s) == set(ARCHS)
    for a in ARCHS:
        assert s[a]["pretrain_test_rmse_pct"] == pre[a]["test"]["rmse_pct"]["mean"]
        assert s[a]["zero_shot_rmse_pct_with_alignment"] == base[a]["with_alignment"]["rmse_pct"]["mean"]
        assert s[a]["stage2_rmse_pct"] == pers[a]["stages"]["stage2"]["rmse_pct"]["mean"]
        assert s[a]["stage2_updates_mean"] == pers[a]["updates"]["mean"]
    json.dumps(s, allow_nan=False)


def test_tables_show_every_row_and_the_ni_rule(inputs):
    pre, base, pers = inputs
    md = tables_markdown(pre, base, pers)
    for a in ARCHS:
        r = pers[a]["stages"]["stage2"]["rmse_pct"]
        assert f"| {a} | Stage 1+2 | {r['mean']:.2f} ± {r['sd']:.2f} |" in md
    # the zero-shot baseline without alignment has no participant with F1 >= 0.5 on this cohort
    t = base["lstm"]["without_alignment"]["hs_timing_error_ms"]
    if t.get("status") == "N/I":
        assert f"N/I (n={t['n']})" in md
    # a subset timing figure states its n
    partial = {k: dict(v) for k, v in pers.items()}
    partial["tcn"] = json.loads(json.dumps(pers["tcn"]))
    partial["tcn"]["stages"]["baseline"]["hs_timing_error_ms"].update(n=3)
    assert "(n=3)" in tables_markdown(pre, base, partial)
