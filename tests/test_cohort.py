"""Cohort personalization: every participant, one configuration, the paper's group figures."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from gaittools.align import participant_rotations, reference_basis
from gaittools.cohort import CohortError, personalize_cohort
from gaittools.models import build_model
from gaittools.stage2 import STAGES


@pytest.fixture(scope="module")
def tiny_setup(tiny_interim, tiny_params):
    nonan, exo = tiny_interim["nonan"], tiny_interim["exo"]
    basis, _ = reference_basis(nonan, tiny_params["align"])
    rotations = {p: e["R"] for p, e in participant_rotations(exo, basis, tiny_params["align"]).items()}
    model = build_model("tcn", **tiny_params["models"]["tcn"]).eval()
    params = json.loads(json.dumps(tiny_params))
    params["stage1"]["epochs"] = [2]
    return exo, model, rotations, params


def test_every_participant_is_personalized_on_identical_samples(tiny_setup, tmp_path):
    exo, model, rotations, params = tiny_setup
    before = {k: v.clone() for k, v in model.state_dict().items()}
    table, cycles, summary = personalize_cohort(exo, model, rotations, params=params, out_dir=tmp_path,
                                                progress=False)
    pids = sorted(exo["participant"].unique())
    assert table["participant"].tolist() == pids == summary["participants"]
    for pid in pids:
        assert (tmp_path / pid / "report.json").is_file() and (tmp_path / pid / "stage2_adapters.pt").is_file()
    # the pre-trained model is shared by all participants and never modified
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    # the three stages are scored on the same cycles of the same participants
    n = {s: summary["stages"][s]["rmse_pct"]["n"] for s in STAGES}
    assert len(set(n.values())) == 1 and n["stage1"] == len(pids)
    group = np.mean(table["rmse_pct_stage2"])
    assert summary["stages"]["stage2"]["rmse_pct"]["mean"] == pytest.approx(group, rel=1e-9)
    assert set(cycles["participant"]) == set(pids) and len(cycles) == table["cycles"].sum()
    assert summary["reduction_pct"]["stage12_vs_baseline"]["n"] == len(pids)


def test_a_participant_without_rotation_is_named(tiny_setup):
    exo, model, rotations, params = tiny_setup
    partial = {k: v for k, v in rotations.items() if k != "S04"}
    with pytest.raises(CohortError, match="S04"):
        personalize_cohort(exo, model, partial, params=params, progress=False)


def test_cohort_baseline_equals_the_zero_shot_stage(tiny_setup):
    """metrics/baseline.json (aligned) and the baseline inside the personalization runs agree."""
    from gaittools.baseline import zero_shot_report

    exo, model, rotations, params = tiny_setup
    table, _, summary = personalize_cohort(exo, model, rotations, params=params, progress=False)
    rep = zero_shot_report({"tcn": model}, exo, rotations, metrics_params=params["metrics"],
                           window=int(params["windows"]["length"]), pitch=params["personalize"]["pitch"])
    aligned = rep["tcn"]["with_alignment"]
    assert aligned["n_samples"] == summary["stages"]["baseline"]["n_samples"]
    for pid, row in table.set_index("participant").iterrows():
        assert aligned["per_participant"][pid]["rmse_pct"] == pytest.approx(row["rmse_pct_baseline"], rel=1e-5)
