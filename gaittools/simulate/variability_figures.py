"""Cycle-to-cycle variability figures of the stroke cohort, the published stroke ranges and the real
healthy floor (the GaitPrint excerpt), computed the same way for both.

Per participant × condition over steady cycles (the figures are then averaged over a participant's
conditions): CV of the stride time, of the single-support time (contralateral toe-off to
contralateral heel strike), of the peak-extension and peak-flexion amplitudes of the thigh pitch
(from the cycle's mean pitch), of the stride length; SD of the stance fraction and of the phase of
peak thigh extension (%GC); the swing-time ratio (instrumented/paretic over contralateral swing).

Published stroke ranges (faster walkers … slow walkers, < 0.34 m/s): Öken et al. 2008 (Gait &
Posture 27:506–511, 90 inpatients, within-session CV): single-support time 6.3–11.9 %, peak hip
extension in stance 3.7–11.5 % (here: the thigh's peak-extension amplitude), knee flexion in
swing 6.5–11.8 % (here: the thigh's peak swing flexion, which the knee drives), step length
7.5–12.5 % (here: stride length). Patterson et al. 2008 (Arch Phys Med Rehabil 89:304–310, 54
community-ambulating survivors): 55 % temporally asymmetric against the normative swing ratio
0.9–1.1, the slower the more asymmetric.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

PUBLISHED: dict[str, tuple[float, float, str]] = {
    "single_support_cv_pct": (6.3, 11.9, "Oeken 2008 single-support time"),
    "peak_extension_cv_pct": (3.7, 11.5, "Oeken 2008 peak hip extension"),
    "peak_flexion_cv_pct": (6.5, 11.8, "Oeken 2008 knee flexion in swing"),
    "stride_length_cv_pct": (7.5, 12.5, "Oeken 2008 step length"),
}
"""Figure → (faster walkers, slow walkers, source)."""
SYMMETRIC_SWING_RATIO: tuple[float, float] = (0.9, 1.1)
"""Patterson 2008: the normative range of the swing-time ratio; outside it a walker is asymmetric."""
PATTERSON_ASYMMETRIC_SHARE: float = 0.55
FIGURES: tuple[str, ...] = ("stride_time_cv_pct", "single_support_cv_pct", "peak_extension_cv_pct",
                            "peak_flexion_cv_pct", "stride_length_cv_pct", "stance_sd_pct_gc",
                            "peak_extension_phase_sd_pct_gc", "swing_ratio")


def cycle_table(*, t: np.ndarray, pitch: np.ndarray, hs: np.ndarray, next_hs: np.ndarray, toe_off: np.ndarray,
                contra_to: np.ndarray, contra_hs: np.ndarray) -> pd.DataFrame:
    """Per-cycle timing and thigh-pitch landmarks of cycles [hs, next_hs) (times in s, pitch in deg)."""
    rows = []
    for a, b, to, cto, chs in zip(hs, next_hs, toe_off, contra_to, contra_hs):
        sel = (t >= a) & (t < b)
        if sel.sum() < 10:
            continue
        p, tt = pitch[sel], t[sel]
        mean = float(p.mean())
        i_min = int(np.argmin(p))
        rows.append({
            "duration": b - a, "stance": (to - a) / (b - a), "single_support": chs - cto,
            "swing": b - to, "contra_swing": chs - cto,
            "ext_amp": mean - float(p[i_min]), "flex_amp": float(p.max()) - mean,
            "ext_phase": (tt[i_min] - a) / (b - a),
        })
    return pd.DataFrame(rows)


def _cv(x: pd.Series) -> float:
    return float(100.0 * x.std() / x.mean())


def group_figures(c: pd.DataFrame) -> dict[str, float]:
    """The figures of one participant × condition's cycle table (``stride_m`` optional)."""
    out = {
        "stride_time_cv_pct": _cv(c["duration"]),
        "single_support_cv_pct": _cv(c["single_support"]),
        "peak_extension_cv_pct": _cv(c["ext_amp"]),
        "peak_flexion_cv_pct": _cv(c["flex_amp"]),
        "stance_sd_pct_gc": float(100.0 * c["stance"].std()),
        "peak_extension_phase_sd_pct_gc": float(100.0 * c["ext_phase"].std()),
        "swing_ratio": float(c["swing"].mean() / c["contra_swing"].mean()),
        "stride_length_cv_pct": _cv(c["stride_m"]) if "stride_m" in c else np.nan,
    }
    return out


def stroke_variability(raw_exo: Path, truth: Path, *, trim: int = 2) -> pd.DataFrame:
    """Per participant: the figures (mean over conditions) from the exo logs' pitch and the truth."""
    cycles = pd.read_parquet(Path(truth) / "exo_cycles.parquet")
    rows = []
    for (pid, cond), g in cycles.groupby(["participant", "condition"], sort=True):
        tables = []
        for trial, ct in g.groupby("trial"):
            ct = ct.sort_values("cycle")
            ct = ct[(ct["cycle"] >= trim) & (ct["cycle"] < len(ct) - trim)]
            if ct.empty:
                continue
            log = pd.read_csv(Path(raw_exo) / pid / f"{trial}.csv", usecols=["t_ms", "pitch_deg"])
            tab = cycle_table(t=log["t_ms"].to_numpy() / 1000.0, pitch=log["pitch_deg"].to_numpy(float),
                              hs=ct["t_hs_s"].to_numpy(), next_hs=ct["t_next_hs_s"].to_numpy(),
                              toe_off=ct["t_toe_off_s"].to_numpy(), contra_to=ct["t_contra_toe_off_s"].to_numpy(),
                              contra_hs=ct["t_contra_hs_s"].to_numpy())
            tab["stride_m"] = ct["stride_m"].to_numpy()[:len(tab)]
            tables.append(tab)
        if tables:
            rows.append({"participant": pid, "condition": cond, **group_figures(pd.concat(tables))})
    per_cond = pd.DataFrame(rows)
    return per_cond.groupby("participant")[list(FIGURES)].mean().reset_index()


def _events(contact: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    on = np.flatnonzero(contact[1:] & ~contact[:-1]) + 1
    off = np.flatnonzero(~contact[1:] & contact[:-1]) + 1
    return t[on], t[off]


def healthy_floor(excerpt_dir: Path) -> pd.DataFrame:
    """The same figures for the real excerpt's participants (right thigh; stride length: n/a)."""
    rows = []
    for f in sorted(Path(excerpt_dir).glob("healthy_*.csv")):
        d = pd.read_csv(f)
        t = d["time"].to_numpy(float)
        hs_r, to_r = _events(d["contact_rt"].to_numpy() > 0, t)
        hs_l, to_l = _events(d["contact_lt"].to_numpy() > 0, t)
        hs, nxt = hs_r[:-1], hs_r[1:]
        keep = []
        for a, b in zip(hs, nxt):
            to = to_r[(to_r > a) & (to_r < b)]
            cto = to_l[(to_l > a) & (to_l < b)]
            chs = hs_l[(hs_l > a) & (hs_l < b)]
            if to.size == 1 and cto.size == 1 and chs.size == 1 and cto[0] < chs[0] < to[0]:
                keep.append((a, b, to[0], cto[0], chs[0]))
        k = np.array(keep)
        tab = cycle_table(t=t, pitch=d["thigh_pitch_rt_deg"].to_numpy(float), hs=k[:, 0], next_hs=k[:, 1],
                          toe_off=k[:, 2], contra_to=k[:, 3], contra_hs=k[:, 4])
        rows.append({"participant": f.stem, **group_figures(tab)})
    return pd.DataFrame(rows)


def format_variability(stroke: pd.DataFrame, floor: pd.DataFrame | None) -> str:
    """The table: each stroke participant, the published range and the real healthy floor."""
    lines = ["Stroke cycle-to-cycle variability (per participant x condition, steady cycles; mean over conditions)"]
    head = f"  {'figure':32s}" + "".join(f"{p:>7s}" for p in stroke["participant"]) + \
        f"  {'published stroke':>22s}  {'healthy excerpt':>16s}"
    lines.append(head)
    for fig in FIGURES:
        vals = "".join(f"{v:7.2f}" for v in stroke[fig])
        if fig in PUBLISHED:
            lo, hi, _ = PUBLISHED[fig]
            pub = f"{lo:g}-{hi:g}"
        elif fig == "swing_ratio":
            pub = f"sym. {SYMMETRIC_SWING_RATIO[0]:g}-{SYMMETRIC_SWING_RATIO[1]:g}"
        else:
            pub = "-"
        if floor is not None and fig in floor and floor[fig].notna().any():
            fl = f"{floor[fig].min():.2f}-{floor[fig].max():.2f}"
        else:
            fl = "n/a"
        lines.append(f"  {fig:32s}{vals}  {pub:>22s}  {fl:>16s}")
    asym = float(((stroke["swing_ratio"] < SYMMETRIC_SWING_RATIO[0]) |
                  (stroke["swing_ratio"] > SYMMETRIC_SWING_RATIO[1])).mean())
    lines.append(f"  temporally asymmetric participants {asym:.0%} (Patterson 2008: "
                 f"{PATTERSON_ASYMMETRIC_SHARE:.0%} of 54)")
    for fig, (lo, hi, src) in PUBLISHED.items():
        inside = stroke[fig].between(lo, hi).all()
        lines.append(f"  {fig:32s} all inside {lo:g}-{hi:g} ({src}): {'ok' if inside else 'OUT'}")
    return "\n".join(lines)
