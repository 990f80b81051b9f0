"""simulate_cohort: the whole synthetic cohort in the raw formats of docs/formats.md."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd

from gaittools._atomic import atomic_path
from gaittools.conventions import CONDITIONS
from gaittools.simulate import _healthy, _stroke
from gaittools.simulate._config import Section
from gaittools.simulate._writers import write_csv, write_mounting, write_truth_parquet

NONAN_TRUTH_COLUMNS = ["participant", "trial", "cycle", "t_hs_s", "t_next_hs_s", "t_toe_off_s", "heading_deg",
                       "heading_change_deg", "turning"]
EXO_TRUTH_COLUMNS = ["participant", "trial", "condition", "cycle", "t_hs_s", "t_next_hs_s", "t_toe_off_s",
                     "t_contra_toe_off_s", "t_contra_hs_s", "t_fsr_on_s", "t_next_fsr_on_s", "contact",
                     "contact_load", "next_contact_load", "fsr_double", "stride_m"]
PARTICIPANT_COLUMNS = ["participant", "sex", "age_yr", "height_cm", "weight_kg", "years_since_stroke",
                       "affected_side", "stroke_type", "fac", "condition_order"]


def healthy_ids(n: int) -> list[str]:
    """GaitPrint participant ids S001..S{n}."""
    return [f"S{i:03d}" for i in range(1, n + 1)]


def gaitprint_stem(pid: str, trial: int) -> str:
    """File stem S###_G##_D##_B##_T## (group 01, day 01, block 01)."""
    return f"{pid}_G01_D01_B01_T{trial:02d}"


def stroke_cycle_shift(*, seed: int, cfg: Section, pids: list[str]) -> float:
    """Shift (s) that re-centres the participants' mean cycle durations on ``stroke.cycle_s_mean``."""
    if not pids:
        return 0.0
    raw = [_stroke.raw_cycle_mean(seed=seed, pid=p, cfg=cfg) for p in pids]
    return cfg.sub("stroke").num("cycle_s_mean") - float(np.mean(raw))


def _validate(c: Section) -> tuple[int, int, list[str], dict[str, set[str]]]:
    """Check the cohort-level parameters before anything is simulated or written."""
    n_healthy = c.int("n_healthy", lo=0, hi=10000)
    n_trials = c.sub("healthy").int("trials_per_participant", lo=1, hi=100)
    sc = c.sub("stroke")
    stroke_ids = [str(p) for p in sc.list("participants")]
    if len(set(stroke_ids)) != len(stroke_ids):
        raise ValueError(f"params: simulate.stroke.participants has duplicates: {stroke_ids}")
    for p in stroke_ids:
        if p not in _stroke.PAPER_PARTICIPANTS:
            raise ValueError(f"params: simulate.stroke.participants: unknown participant {p!r}; "
                             f"the paper's table has {sorted(_stroke.PAPER_PARTICIPANTS)}")
    n_per_cond = sc.int("trials_per_condition", lo=1, hi=50)
    missing = {str(k): set(map(str, v or [])) for k, v in sc.mapping("missing_trials").items()}
    for p, trials in missing.items():
        for trial in trials:
            cond, _, k = trial.partition("_T")
            if cond not in CONDITIONS or not k.isdigit() or not 1 <= int(k) <= n_per_cond:
                raise ValueError(f"params: simulate.stroke.missing_trials.{p}: {trial!r} is not a trial "
                                 f"<COND>_T<k> with COND in {list(CONDITIONS)} and k in 1..{n_per_cond}")
        if p in stroke_ids and len(trials) >= n_per_cond * len(CONDITIONS):
            raise ValueError(f"params: simulate.stroke.missing_trials.{p} leaves no walking trial")
    return n_healthy, n_trials, stroke_ids, missing


def simulate_cohort(cfg: dict, *, raw_nonan: Path, raw_exo: Path, truth: Path, seed: int) -> dict:
    """Simulate the healthy (GaitPrint) and stroke (exoskeleton) cohorts and write their raw files.

    ``cfg`` is the ``simulate:`` section of params.yaml. Writes ``raw_nonan/<stem>.csv`` (200 Hz MR3
    export), ``raw_exo/participants.csv`` and ``raw_exo/<id>/{static,<COND>_T<k>}.csv`` (100 Hz
    logger), and ``truth/{nonan_cycles,exo_cycles}.parquet``, ``truth/mounting.json``
    (docs/formats.md sections 1–3). The three directories are written beside their final places and
    renamed into them together at the end: a failure leaves the previous outputs (or none), never a
    partial cohort. Deterministic given ``cfg`` and ``seed``; each participant's and trial's draws
    depend only on the seed and their ids. Returns a summary (counts and the wall time in s).
    """
    t_start = time.perf_counter()
    c = Section(cfg, "simulate")
    raw_nonan, raw_exo, truth = Path(raw_nonan), Path(raw_exo), Path(truth)
    for p, what in ((raw_nonan, "raw_nonan"), (raw_exo, "raw_exo"), (truth, "truth")):
        if p.exists() and not p.is_dir():
            raise NotADirectoryError(f"{p}: the {what} output exists and is not a directory")
    n_healthy, n_trials, stroke_ids, missing = _validate(c)
    mounting: dict[str, dict] = {}
    nonan_rows: list[pd.DataFrame] = []
    exo_rows: list[pd.DataFrame] = []
    counts = {"n_nonan_samples": 0, "n_exo_trials": 0}

    def write_nonan(out: Path) -> None:
        for pid in healthy_ids(n_healthy):
            part = _healthy.draw_participant(seed=seed, pid=pid, cfg=c)
            mounting[pid] = {
                "thigh_rt": {"side": "right", "R_sensor_from_canonical": part.mounting["right"].round(9).tolist()},
                "thigh_lt": {"side": "left", "R_sensor_from_canonical": part.mounting["left"].round(9).tolist()},
            }
            for k in range(1, n_trials + 1):
                trial = _healthy.simulate_trial(seed=seed, part=part, trial=k, cfg=c)
                stem = gaitprint_stem(pid, k)
                write_csv(out / f"{stem}.csv", trial.columns)
                counts["n_nonan_samples"] += int(trial.columns["time"].size)
                frame = pd.DataFrame(trial.cycles)
                frame.insert(0, "trial", stem)
                frame.insert(0, "participant", pid)
                nonan_rows.append(frame)

    def write_exo(out: Path) -> None:
        shift = stroke_cycle_shift(seed=seed, cfg=c, pids=stroke_ids)
        table = []
        for pid in stroke_ids:
            part = _stroke.draw_participant(seed=seed, pid=pid, cfg=c, cycle_shift_s=shift)
            meta = part.meta
            table.append({**{k: meta[k] for k in PARTICIPANT_COLUMNS[1:-1]}, "participant": pid,
                          "condition_order": ">".join(meta["condition_order"])})
            mounting[pid] = {"exo_thigh": {"side": part.side,
                                           "R_sensor_from_canonical": part.mounting.round(9).tolist()}}
            folder = out / pid
            folder.mkdir(parents=True)
            write_csv(folder / "static.csv", _stroke.simulate_static(seed=seed, part=part, cfg=c).columns)
            trials = _stroke.session_trials(part=part, cfg=c)
            for idx, (cond, k, tid) in enumerate(trials):
                if tid in missing.get(pid, set()):
                    continue
                trial = _stroke.simulate_walk(seed=seed, part=part, condition=cond, k=k, session_index=idx,
                                              n_session=len(trials), cfg=c)
                write_csv(folder / f"{tid}.csv", trial.columns)
                counts["n_exo_trials"] += 1
                frame = pd.DataFrame(trial.cycles)
                frame.insert(0, "condition", cond)
                frame.insert(0, "trial", tid)
                frame.insert(0, "participant", pid)
                exo_rows.append(frame)
        write_csv(out / "participants.csv",
                  {k: np.array([row[k] for row in table], dtype=object if k in (
                      "participant", "sex", "affected_side", "stroke_type", "condition_order") else np.int64)
                   for k in PARTICIPANT_COLUMNS})

    # all three directories are written beside their final places and swapped in together
    with atomic_path(raw_nonan) as tmp_nonan, atomic_path(raw_exo) as tmp_exo, atomic_path(truth) as tmp_truth:
        for d in (tmp_nonan, tmp_exo, tmp_truth):
            d.mkdir(parents=True)
        write_nonan(tmp_nonan)
        write_exo(tmp_exo)
        nonan_truth = _typed(pd.concat(nonan_rows, ignore_index=True) if nonan_rows
                             else pd.DataFrame(columns=NONAN_TRUTH_COLUMNS), NONAN_TRUTH_COLUMNS)
        exo_truth = _typed(pd.concat(exo_rows, ignore_index=True) if exo_rows
                           else pd.DataFrame(columns=EXO_TRUTH_COLUMNS), EXO_TRUTH_COLUMNS)
        write_truth_parquet(tmp_truth / "nonan_cycles.parquet", nonan_truth)
        write_truth_parquet(tmp_truth / "exo_cycles.parquet", exo_truth)
        write_mounting(tmp_truth / "mounting.json", mounting)
    return {
        "n_healthy": n_healthy,
        "n_nonan_trials": n_healthy * n_trials,
        "n_nonan_cycles": int(len(nonan_truth)),
        "n_nonan_turning_cycles": int(nonan_truth["turning"].sum()),
        "n_nonan_samples": counts["n_nonan_samples"],
        "n_stroke": len(stroke_ids),
        "n_exo_trials": counts["n_exo_trials"],
        "n_exo_cycles": int(len(exo_truth)),
        "wall_s": round(time.perf_counter() - t_start, 3),
    }


def _typed(frame: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    out = frame[columns].copy()
    for col in ("participant", "trial", "condition", "contact"):
        if col in out:
            out[col] = out[col].astype("string")
    out["cycle"] = out["cycle"].astype("int32")
    for col in ("t_hs_s", "t_next_hs_s", "t_toe_off_s", "heading_deg", "heading_change_deg", "t_contra_toe_off_s",
                "t_contra_hs_s", "t_fsr_on_s", "t_next_fsr_on_s", "contact_load", "next_contact_load", "stride_m"):
        if col in out:
            out[col] = out[col].astype("float64")
    for col in ("turning", "fsr_double"):
        if col in out:
            out[col] = out[col].astype(bool)
    return out.reset_index(drop=True)
