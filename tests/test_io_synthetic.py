"""Small raw files in the real formats, written by the tests themselves (no simulator needed).

``write_gaitprint_trial`` writes an MR3-style CSV of a walk with known heel strikes and turns;
``write_exo_cohort`` writes an exoskeleton-log folder with known FSR heel strikes. Other test
modules import these helpers (``from test_io_synthetic import ...``); the tests below check that
the files are what docs/formats.md describes.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaittools.conventions import DEG_TO_RAD, MG_TO_M_S2

MR3_COLUMNS = {
    "acc": [f"Thigh Accel Sensor {a} RT (mG)" for a in "XYZ"],
    "gyr": [f"Noraxon MyoMotion-Segments-Thigh RT-Gyroscope-{a} (deg/s)" for a in "xyz"],
    "pitch": "Thigh pitch RT (deg)",
    "contact": "Contact RT",
    "heel": [f"Noraxon MyoMotion-Trajectories-Heel RT-{a} (mm)" for a in "xyz"],
}
DISTRACTORS = (
    [f"Thigh Accel Sensor {a} LT (mG)" for a in "XYZ"]
    + [f"Foot Accel Sensor {a} RT (mG)" for a in "XYZ"]
    + [f"Noraxon MyoMotion-Segments-Shank RT-Gyroscope-{a} (deg/s)" for a in "xyz"]
    + ["Thigh pitch LT (deg)", "Shank pitch RT (deg)", "Contact LT"]
    + [f"Noraxon MyoMotion-Trajectories-Heel LT-{a} (mm)" for a in "xyz"]
)


@dataclass
class WalkTruth:
    """What a written GaitPrint trial contains, in SI units."""

    hs_s: np.ndarray
    """Heel-strike instants (s), exactly on the 200 Hz grid."""
    turning: np.ndarray
    """Per cycle (len(hs_s) - 1): True when the heading changes during the cycle."""
    time_s: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    pitch: np.ndarray
    contact: np.ndarray
    heel: np.ndarray


def _track_position(s: np.ndarray, *, straight_m: float, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and heading (rad) at arc length s on straight → 180° turn → straight."""
    turn_len = np.pi * radius_m
    x = np.empty_like(s)
    y = np.empty_like(s)
    head = np.empty_like(s)
    a = s <= straight_m
    x[a], y[a], head[a] = s[a], 0.0, 0.0
    b = (s > straight_m) & (s <= straight_m + turn_len)
    phi = (s[b] - straight_m) / radius_m
    x[b] = straight_m + radius_m * np.sin(phi)
    y[b] = radius_m * (1.0 - np.cos(phi))
    head[b] = phi
    c = s > straight_m + turn_len
    x[c] = straight_m - (s[c] - straight_m - turn_len)
    y[c] = 2.0 * radius_m
    head[c] = np.pi
    return np.column_stack([x, y]), head


def make_walk(*, n_cycles: int = 24, cycle_s: float = 1.1, stride_m: float = 1.3, straight_m: float = 12.0,
              radius_m: float = 2.0, rate_hz: float = 200.0, seed: int = 0) -> WalkTruth:
    """A walk with heel strikes every ~cycle_s s (jittered, on the sample grid) and one 180° turn."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    durations = np.round(cycle_s * (1.0 + 0.03 * rng.standard_normal(n_cycles)) / dt) * dt
    t0 = 0.37
    hs = np.round((t0 + np.concatenate([[0.0], np.cumsum(durations)])) / dt) * dt
    n = int(round((hs[-1] + 0.6) / dt))
    t = np.arange(n) * dt
    k = np.clip(np.searchsorted(hs, t, side="right") - 1, 0, hs.size - 2)
    tau = np.clip((t - hs[k]) / (hs[k + 1] - hs[k]), 0.0, None)
    before = t < hs[0]
    tau[before] = 1.0 - (hs[0] - t[before]) / cycle_s
    contact = (tau % 1.0 < 0.6) & ~before
    # heel on the ground at its landing point during stance, moving to the next one in swing
    land_s = np.arange(hs.size + 1) * stride_m
    land, heading = _track_position(land_s, straight_m=straight_m, radius_m=radius_m)
    k_all = np.clip(np.searchsorted(hs, t, side="right") - 1, -1, hs.size - 1)
    frac = np.clip((tau % 1.0 - 0.6) / 0.4, 0.0, 1.0)
    i0 = np.maximum(k_all, 0)  # heel strike k lands at landing point k (before the first: at 0)
    frac[before] = 0.0
    heel_xy = land[i0] + frac[:, None] * (land[np.minimum(i0 + 1, land.shape[0] - 1)] - land[i0])
    heel_z = 0.05 + 0.08 * np.sin(np.pi * frac)
    heel = np.column_stack([heel_xy, heel_z])
    # cycle k is the stride from landing point k to k+1: it turns if the heading changes on it
    turning = np.abs(np.diff(heading))[: hs.size - 1] > 1e-9
    pitch = (15.0 + 25.0 * np.cos(2 * np.pi * tau)) * DEG_TO_RAD
    rate = 1.0 / (hs[k + 1] - hs[k])
    gyr = np.column_stack([
        0.3 * np.sin(2 * np.pi * tau + 0.4),
        -25.0 * DEG_TO_RAD * 2 * np.pi * rate * np.sin(2 * np.pi * tau),
        0.2 * np.cos(4 * np.pi * tau),
    ])
    acc = np.column_stack([
        9.81 * np.cos(pitch) + 1.5 * np.sin(4 * np.pi * tau),
        0.4 * np.sin(2 * np.pi * tau),
        9.81 * np.sin(pitch) + 0.8 * np.cos(2 * np.pi * tau),
    ])
    return WalkTruth(hs_s=hs, turning=turning, time_s=t, acc=acc, gyr=gyr, pitch=pitch,
                     contact=contact, heel=heel)


def write_gaitprint_trial(path: Path, walk: WalkTruth, *, shuffle_seed: int = 1,
                          drop: tuple[str, ...] = (), rename: dict[str, str] | None = None) -> Path:
    """Write ``walk`` as an MR3 export (mG, deg/s, deg, 0/1000, mm) with distractor columns.

    Columns are shuffled (the reader must not use positions); ``drop`` removes named columns and
    ``rename`` renames them.
    """
    rng = np.random.default_rng(shuffle_seed)
    n = walk.time_s.size
    cols: dict[str, np.ndarray] = {"time": walk.time_s}
    for i, name in enumerate(MR3_COLUMNS["acc"]):
        cols[name] = walk.acc[:, i] / MG_TO_M_S2
    for i, name in enumerate(MR3_COLUMNS["gyr"]):
        cols[name] = walk.gyr[:, i] / DEG_TO_RAD
    cols[MR3_COLUMNS["pitch"]] = walk.pitch / DEG_TO_RAD
    cols[MR3_COLUMNS["contact"]] = walk.contact * 1000.0
    for i, name in enumerate(MR3_COLUMNS["heel"]):
        cols[name] = walk.heel[:, i] * 1000.0
    for name in DISTRACTORS:
        cols[name] = 1000.0 * (rng.random(n) > 0.5) if name.startswith("Contact") else 7.0 + rng.standard_normal(n)
    names = [c for c in cols if c not in drop]
    order = ["time"] + [names[i] for i in rng.permutation(np.arange(1, len(names)))]
    rename = rename or {}
    header = [rename.get(c, c) for c in order]
    data = np.column_stack([cols[c] for c in order])
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        fh.write(",".join(header) + "\n")
        np.savetxt(fh, data, delimiter=",", fmt="%.6f")
    return path


# --- exoskeleton logs ------------------------------------------------------------------------------

EXO_PARTICIPANTS = [
    # participant, sex, age, height, weight, years, side, type, fac, order
    ("S01", "M", 52, 172, 94, 4, "left", "ischemic", 3, "NA>PD>AIF"),
    ("S02", "M", 59, 160, 65, 38, "right", "ischemic", 4, "NA>AIF>PD"),
]
PARTICIPANT_HEADER = ["participant", "sex", "age_yr", "height_cm", "weight_kg", "years_since_stroke",
                      "affected_side", "stroke_type", "fac", "condition_order"]


@dataclass
class ExoTruth:
    """Heel strikes (s) of one written exoskeleton trial and its signals in SI units."""

    hs_s: np.ndarray
    time_s: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    pitch: np.ndarray
    fsr: np.ndarray


def make_exo_walk(*, n_cycles: int = 7, cycle_s: float = 1.45, sd_s: float = 0.05, rate_hz: float = 100.0,
                  seed: int = 0, first_long: bool = False) -> ExoTruth:
    """A short walkway trial: heel FSR with baseline ~150 counts, stance loading ~2000 counts.

    The FSR rises within ~20 ms after each true heel strike (which falls between samples) and falls
    at heel-off (60 % of the cycle). ``first_long`` makes the second cycle 40 % longer
    (a slow start).
    """
    rng = np.random.default_rng(seed)
    durations = cycle_s + sd_s * rng.standard_normal(n_cycles)
    if first_long:
        durations[1] *= 1.4
    hs = 0.53 + np.concatenate([[0.0], np.cumsum(durations)])
    dt = 1.0 / rate_hz
    n = int(round((hs[-1] + 0.8) / dt))
    t = np.arange(n) * dt
    k = np.clip(np.searchsorted(hs, t, side="right") - 1, 0, hs.size - 2)
    k_hs = np.clip(np.searchsorted(hs, t, side="right") - 1, 0, hs.size - 1)  # the last HS included
    since = t - hs[k_hs]
    inside = (t >= hs[0]) & (since < 0.6 * np.append(durations, durations[-1])[k_hs])
    rise = np.clip(since / 0.02, 0.0, 1.0)
    fsr = 150.0 + 10.0 * rng.standard_normal(n) + inside * rise * 1850.0
    fsr = np.clip(fsr, 0, 4095)
    tau = np.clip((t - hs[k]) / (hs[k + 1] - hs[k]), 0.0, 1.0)
    pitch = (10.0 + 20.0 * np.cos(2 * np.pi * tau)) * DEG_TO_RAD
    acc = np.column_stack([np.cos(pitch), 0.05 * np.sin(2 * np.pi * tau), np.sin(pitch)])  # in g
    gyr = np.column_stack([5 * np.sin(2 * np.pi * tau), -60 * np.sin(2 * np.pi * tau), 3 * np.cos(2 * np.pi * tau)])
    return ExoTruth(hs_s=hs, time_s=t, acc=acc * 9.80665, gyr=gyr * DEG_TO_RAD, pitch=pitch, fsr=fsr)


def make_exo_static(*, seconds: float = 3.0, rate_hz: float = 100.0, seed: int = 0) -> ExoTruth:
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    t = np.arange(n) / rate_hz
    acc = np.tile([0.99, 0.05, 0.12], (n, 1)) + 0.002 * rng.standard_normal((n, 3))
    gyr = 0.3 * rng.standard_normal((n, 3))
    return ExoTruth(hs_s=np.zeros(0), time_s=t, acc=acc * 9.80665, gyr=gyr * DEG_TO_RAD,
                    pitch=np.full(n, 4.0 * DEG_TO_RAD), fsr=2000.0 + rng.standard_normal(n))


def write_exo_trial(path: Path, walk: ExoTruth, *, with_pitch: bool = True) -> Path:
    """Write one trial CSV in the exo log format (t_ms, g, deg/s, deg, counts)."""
    header = ["t_ms", "acc_x_g", "acc_y_g", "acc_z_g", "gyr_x_dps", "gyr_y_dps", "gyr_z_dps"]
    cols = [np.round(walk.time_s * 1000.0), *(walk.acc / 9.80665).T, *(walk.gyr / DEG_TO_RAD).T]
    if with_pitch:
        header.append("pitch_deg")
        cols.append(walk.pitch / DEG_TO_RAD)
    header.append("fsr_heel")
    cols.append(np.round(walk.fsr))
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        fh.write(",".join(header) + "\n")
        np.savetxt(fh, np.column_stack(cols), delimiter=",", fmt=["%d"] + ["%.6f"] * (len(cols) - 2) + ["%d"])
    return path


def write_exo_cohort(root: Path, *, trials_per_condition: int = 2, skip: tuple[str, ...] = ("S02/NA_T1",),
                     participants=EXO_PARTICIPANTS) -> dict[str, ExoTruth]:
    """participants.csv + folders; returns truth per ``"S01/NA_T1"`` (``skip``: trials not written)."""
    root.mkdir(parents=True, exist_ok=True)
    with (root / "participants.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(PARTICIPANT_HEADER)
        w.writerows(participants)
    truth: dict[str, ExoTruth] = {}
    seed = 0
    for row in participants:
        pid, order = row[0], row[-1].split(">")
        write_exo_trial(root / pid / "static.csv", make_exo_static(seed=seed))
        for cond in order:
            for k in range(1, trials_per_condition + 1):
                seed += 1
                name = f"{pid}/{cond}_T{k}"
                if name in skip:
                    continue
                walk = make_exo_walk(seed=seed, first_long=(seed % 3 == 0))
                write_exo_trial(root / pid / f"{cond}_T{k}.csv", walk)
                truth[name] = walk
    return truth


# --- the helpers' own checks --------------------------------------------------------------------------

def test_written_gaitprint_csv_is_an_mr3_export(tmp_path):
    walk = make_walk(n_cycles=6)
    path = write_gaitprint_trial(tmp_path / "S001_G01_D01_B01_T01.csv", walk)
    header = path.read_text().splitlines()[0].split(",")
    assert header[0] == "time"
    assert set(MR3_COLUMNS["acc"]) <= set(header) and "Contact RT" in header
    assert header.index(MR3_COLUMNS["acc"][0]) != 1  # shuffled: positions carry no meaning
    # contact is 0/1000 and its 0→1000 transitions are the truth's heel strikes
    rows = np.loadtxt(path, delimiter=",", skiprows=1)
    contact = rows[:, header.index("Contact RT")]
    assert set(np.unique(contact)) == {0.0, 1000.0}
    rising = np.flatnonzero((contact[1:] > 0) & (contact[:-1] == 0)) + 1
    np.testing.assert_allclose(rows[rising, 0], walk.hs_s, atol=1e-9)


def test_written_walk_has_straight_and_turning_cycles():
    walk = make_walk()
    assert walk.turning.size == walk.hs_s.size - 1
    assert 3 <= walk.turning.sum() < walk.turning.size - 5


def test_written_exo_cohort_layout(tmp_path):
    truth = write_exo_cohort(tmp_path)
    assert (tmp_path / "participants.csv").is_file()
    assert (tmp_path / "S01" / "static.csv").is_file()
    assert not (tmp_path / "S02" / "NA_T1.csv").exists()
    assert "S02/AIF_T2" in truth and "S02/NA_T1" not in truth
    header = (tmp_path / "S01" / "NA_T1.csv").read_text().splitlines()[0]
    assert header == "t_ms,acc_x_g,acc_y_g,acc_z_g,gyr_x_dps,gyr_y_dps,gyr_z_dps,pitch_deg,fsr_heel"
