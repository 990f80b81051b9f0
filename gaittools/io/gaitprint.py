"""GaitPrint (NONAN) / Noraxon MR3 CSV reader (docs/formats.md section 1).

Columns are found by the fields parsed from their names (:mod:`gaittools.io._columns`), never by
position, and converted to SI units from the unit in the name:

============  =================================  ==================================  ==========
quantity      selected by                        example name                        result
============  =================================  ==================================  ==========
``acc``       thigh, side, acc, x/y/z            ``Thigh Accel Sensor X RT (mG)``     m/s², (n, 3)
``gyr``       thigh, side, gyr, x/y/z            ``…-Thigh RT-Gyroscope-x (deg/s)``   rad/s, (n, 3)
``pitch``     thigh, side, pitch                 ``Thigh pitch RT (deg)``             rad, (n,)
``contact``   side, contact                      ``Contact RT`` / ``contact_rt``      bool, (n,)
``heel``      heel, side, position, x/y/z        ``…-Trajectories-Heel RT-x (mm)``    m, (n, 3)
============  =================================  ==================================  ==========

Contact is MR3's 0 (swing) / 1000 (contact); a sample is in contact when its value is at least
half of 1000. The renamed columns of the real excerpt (``thigh_pitch_rt_deg``, ``contact_rt``)
go through the same code path.

Validation: the time column must be strictly increasing at the declared rate (no gaps); a run of
missing values (empty cells / NaN) of at most ``max_nan_run`` samples is filled (signals:
linear interpolation; contact: the previous state), a longer run is an error; a row cut short is
an error naming its line.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from gaittools.conventions import ACC_CHANNELS, GAITPRINT_RATE_HZ, GYR_CHANNELS, PITCH_CHANNEL, SIDES
from gaittools.io._columns import parse_header
from gaittools.io._csv import check_time_base, fill_short_nan_runs, read_header, read_numeric_columns
from gaittools.io._select import factor_to, select_columns, side_abbr
from gaittools.io.errors import DataFormatError

CONTACT_ON_VALUE: float = 1000.0
"""MR3's contact value while the foot is on the ground (0 in the air)."""
QUANTITIES: tuple[str, ...] = ("acc", "gyr", "pitch", "contact", "heel")
DEFAULT_QUANTITIES: tuple[str, ...] = ("acc", "gyr", "pitch", "contact")
GAITPRINT_NAME = re.compile(r"^(S\d{3})_G(\d{2})_D(\d{2})_B(\d{2})_T(\d{2})$")
"""File stem of a GaitPrint trial: subject, group, day, block, trial."""

# quantity -> (what, segment, quantity word, axes, SI unit, example names with {S}/{s} side, {A}/{a} axis)
_REQUESTS: dict[str, tuple[str, str | None, str, tuple[str, ...] | None, str | None, tuple[str, ...]]] = {
    "acc": ("thigh accelerometer", "thigh", "acc", ("x", "y", "z"), "m/s^2",
            ("Thigh Accel Sensor {A} {S} (mG)",)),
    "gyr": ("thigh gyroscope", "thigh", "gyr", ("x", "y", "z"), "rad/s",
            ("Noraxon MyoMotion-Segments-Thigh {S}-Gyroscope-{a} (deg/s)",)),
    "pitch": ("thigh pitch", "thigh", "pitch", None, "rad",
              ("Thigh pitch {S} (deg)", "thigh_pitch_{s}_deg")),
    "contact": ("foot contact", None, "contact", None, None, ("Contact {S}", "contact_{s}")),
    "heel": ("heel trajectory", "heel", "position", ("x", "y", "z"), "m",
             ("Noraxon MyoMotion-Trajectories-Heel {S}-{a} (mm)",)),
}


@dataclass(frozen=True)
class GaitPrintName:
    """The fields of a GaitPrint file stem ``S###_G##_D##_B##_T##``."""

    participant: str
    group: int
    day: int
    block: int
    trial: int


def parse_gaitprint_name(path: str | Path) -> GaitPrintName:
    """Parse ``S001_G01_D01_B01_T01.csv``; any other name is a :class:`DataFormatError`."""
    p = Path(path)
    m = GAITPRINT_NAME.match(p.stem)
    if p.suffix.lower() != ".csv" or not m:
        raise DataFormatError(p, "file name is not a GaitPrint trial name S###_G##_D##_B##_T##.csv")
    return GaitPrintName(m.group(1), int(m.group(2)), int(m.group(3)), int(m.group(4)), int(m.group(5)))


@dataclass(frozen=True)
class GaitPrintTrial:
    """One GaitPrint trial of one side, in SI units (``None`` for quantities not requested)."""

    path: Path
    side: str
    rate_hz: float
    time_s: np.ndarray
    """(n,) s, as recorded."""
    acc: np.ndarray | None = None
    """(n, 3) m/s², thigh specific force, sensor frame, columns x, y, z."""
    gyr: np.ndarray | None = None
    """(n, 3) rad/s, thigh angular velocity, sensor frame."""
    pitch: np.ndarray | None = None
    """(n,) rad, sagittal thigh angle, + = flexion."""
    contact: np.ndarray | None = None
    """(n,) bool, foot on the ground."""
    heel: np.ndarray | None = None
    """(n, 3) m, heel position in the track frame."""
    columns: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """quantity → the source column names it was read from."""
    nan_filled: dict[str, int] = field(default_factory=dict)
    """source column → number of missing values filled."""

    @property
    def n_samples(self) -> int:
        return int(self.time_s.shape[0])

    def to_frame(self) -> pd.DataFrame:
        """The requested quantities as columns ``time_s, acc_x…, gyr_x…, pitch, contact, heel_x…``."""
        cols: dict[str, np.ndarray] = {"time_s": self.time_s}
        if self.acc is not None:
            cols.update(zip(ACC_CHANNELS, self.acc.T))
        if self.gyr is not None:
            cols.update(zip(GYR_CHANNELS, self.gyr.T))
        if self.pitch is not None:
            cols[PITCH_CHANNEL] = self.pitch
        if self.contact is not None:
            cols["contact"] = self.contact
        if self.heel is not None:
            cols.update(zip(("heel_x", "heel_y", "heel_z"), self.heel.T))
        return pd.DataFrame(cols)


def read_gaitprint_trial(
    path: str | Path,
    *,
    side: str = "right",
    quantities: Sequence[str] = DEFAULT_QUANTITIES,
    rate_hz: float = GAITPRINT_RATE_HZ,
    time_tolerance: float = 0.1,
    max_nan_run: int = 5,
) -> GaitPrintTrial:
    """Read one GaitPrint / MR3 CSV: ``quantities`` of the ``side`` thigh (and foot), in SI units.

    Parameters
    ----------
    path:
        The CSV file.
    side:
        ``"right"`` or ``"left"`` (MR3's ``RT`` / ``LT``).
    quantities:
        Any of ``acc``, ``gyr``, ``pitch``, ``contact``, ``heel`` (see the module table).
    rate_hz:
        Declared sampling rate (Hz); the time column must match it.
    time_tolerance:
        Allowed deviation of one time step from 1/rate_hz, as a fraction of the step.
    max_nan_run:
        Longest run of missing samples (per column) that is filled rather than an error.
    """
    p = Path(path)
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {side!r}")
    unknown = [q for q in quantities if q not in QUANTITIES]
    if unknown:
        raise ValueError(f"unknown quantities {unknown}; known: {QUANTITIES}")
    header = read_header(p)
    specs = parse_header(header)
    time_spec = select_columns(p, specs, what="time", quantity="time", examples=["time"])[0]
    abbr = side_abbr(side)
    plan: dict[str, list] = {}
    for q in quantities:
        what, segment, quantity, axes, si_unit, examples = _REQUESTS[q]
        ex = [e.replace("{S}", abbr).replace("{s}", abbr.lower()) for e in examples]
        chosen = select_columns(p, specs, what=f"{side} {what}", quantity=quantity, segment=segment,
                                side=side, axes=axes, examples=ex)
        factors = [factor_to(p, s, si_unit) if si_unit else 1.0 for s in chosen]
        plan[q] = list(zip(chosen, factors))
    names = [time_spec.name] + [s.name for pairs in plan.values() for s, _ in pairs]
    raw = read_numeric_columns(p, header, names)
    time_s = raw[time_spec.name] * factor_to(p, time_spec, "s")
    check_time_base(p, time_spec.name, time_s, rate_hz=rate_hz, tolerance=time_tolerance)
    out: dict[str, np.ndarray] = {}
    filled: dict[str, int] = {}
    for q, pairs in plan.items():
        arrays = []
        for spec, factor in pairs:
            method = "previous" if q == "contact" else "linear"
            x, n = fill_short_nan_runs(p, spec.name, raw[spec.name], max_run=max_nan_run, method=method)
            if n:
                filled[spec.name] = n
            arrays.append(x * factor)
        if q == "contact":
            values = arrays[0]
            if np.any((values < 0) | (values > CONTACT_ON_VALUE)):
                raise DataFormatError(
                    p, f"column {pairs[0][0].name!r}: contact values outside 0…{CONTACT_ON_VALUE:g}"
                )
            out[q] = values >= 0.5 * CONTACT_ON_VALUE
        elif len(arrays) == 1:
            out[q] = arrays[0]
        else:
            out[q] = np.column_stack(arrays)
    return GaitPrintTrial(
        path=p, side=side, rate_hz=float(rate_hz), time_s=time_s,
        columns={q: tuple(s.name for s, _ in pairs) for q, pairs in plan.items()},
        nan_filled=filled, **out,
    )
