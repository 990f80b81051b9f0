"""Writing the raw formats of docs/formats.md (sections 1–3), atomically and fast.

CSV files are written with ``pyarrow.csv`` (an order of magnitude faster than
``DataFrame.to_csv``) from columns rounded to the resolution of the real exports, so the text
stays short: mG to 0.1, deg/s to 0.01, deg to 0.001, mm to 0.1, g to 1e-4.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from gaittools._atomic import atomic_path, write_json, write_parquet
from gaittools.conventions import MG_TO_M_S2, RAD_TO_DEG

AXES_UPPER = ("X", "Y", "Z")
AXES_LOWER = ("x", "y", "z")
SIDE_CODE = {"right": "RT", "left": "LT"}


def _mg(a: np.ndarray) -> np.ndarray:
    return np.round(a / MG_TO_M_S2, 1)


def _dps(w: np.ndarray) -> np.ndarray:
    return np.round(w * RAD_TO_DEG, 2)


def _deg(x: np.ndarray) -> np.ndarray:
    return np.round(x * RAD_TO_DEG, 3)


def gaitprint_columns(*, crop: slice, dev: dict, extra: dict, contact: dict, heel: dict) -> dict[str, np.ndarray]:
    """MR3-style columns (name → values) of one trial, in an order where the thigh is not first."""
    c: dict[str, np.ndarray] = {}
    for i, ax in enumerate(AXES_UPPER):
        c[f"Pelvis Accel Sensor {ax} (mG)"] = _mg(extra["pelvis_acc"][crop, i])
    for i, ax in enumerate(AXES_LOWER):
        c[f"Noraxon MyoMotion-Segments-Pelvis-Gyroscope-{ax} (deg/s)"] = _dps(extra["pelvis_gyr"][crop, i])
    for side in ("left", "right"):
        code = SIDE_CODE[side]
        pelvis_tilt = extra["pelvis_tilt"][crop]
        c[f"{code} Hip Flexion (deg)"] = _deg(dev[side].pitch_rad[crop] + pelvis_tilt)
        c[f"{code} Knee Flexion (deg)"] = _deg(extra[f"knee_{side}"][crop])
    c["Shank pitch LT (deg)"] = _deg(extra["shank_pitch_left"][crop])
    c["Shank pitch RT (deg)"] = _deg(extra["shank_pitch_right"][crop])
    for i, ax in enumerate(AXES_UPPER):
        c[f"Shank Accel Sensor {ax} RT (mG)"] = _mg(extra["shank_acc_right"][crop, i])
    for i, ax in enumerate(AXES_LOWER):
        c[f"Noraxon MyoMotion-Segments-Shank RT-Gyroscope-{ax} (deg/s)"] = _dps(extra["shank_gyr_right"][crop, i])
    for side in ("left", "right"):
        code = SIDE_CODE[side]
        d = dev[side]
        for i, ax in enumerate(AXES_UPPER):
            c[f"Thigh Accel Sensor {ax} {code} (mG)"] = _mg(d.acc_m_s2[crop, i])
        for i, ax in enumerate(AXES_LOWER):
            c[f"Noraxon MyoMotion-Segments-Thigh {code}-Gyroscope-{ax} (deg/s)"] = _dps(d.gyr_rad_s[crop, i])
        c[f"Thigh pitch {code} (deg)"] = _deg(d.pitch_rad[crop])
    for i, ax in enumerate(AXES_UPPER):
        c[f"Foot Accel Sensor {ax} RT (mG)"] = _mg(extra["foot_acc_right"][crop, i])
    c["Foot pitch RT (deg)"] = _deg(extra["foot_pitch_right"][crop])
    c["Contact RT"] = contact["right"][crop]
    c["Contact LT"] = contact["left"][crop]
    for side in ("right", "left"):
        code = SIDE_CODE[side]
        for i, ax in enumerate(AXES_LOWER):
            c[f"Noraxon MyoMotion-Trajectories-Heel {code}-{ax} (mm)"] = np.round(heel[side][crop, i] * 1000.0, 1)
    return c


def write_csv(path: str | Path, columns: dict[str, np.ndarray]) -> None:
    """Write named columns as a comma-separated CSV with a header row, atomically."""
    table = pa.table({k: pa.array(np.ascontiguousarray(v)) for k, v in columns.items()})
    opts = pacsv.WriteOptions(include_header=True, delimiter=",", quoting_style="none", quoting_header="none")
    with atomic_path(path) as tmp:
        pacsv.write_csv(table, str(tmp), write_options=opts)


def write_truth_parquet(path: str | Path, frame) -> None:
    write_parquet(path, frame)


def write_mounting(path: str | Path, mounting: dict) -> None:
    write_json(path, mounting)
