"""The column-name parser: MR3 names, the real excerpt's renamed columns, the exo-log names."""

from __future__ import annotations

import pytest

from gaittools.conventions import DEG_TO_RAD, G_TO_M_S2, MG_TO_M_S2
from gaittools.io import parse_column_name
from gaittools.io._columns import si_factor


@pytest.mark.parametrize(
    "name, segment, side, quantity, axis, unit",
    [
        ("Thigh Accel Sensor X RT (mG)", "thigh", "right", "acc", "x", "mG"),
        ("Thigh Accel Sensor Z LT (mG)", "thigh", "left", "acc", "z", "mG"),
        ("Noraxon MyoMotion-Segments-Thigh RT-Gyroscope-y (deg/s)", "thigh", "right", "gyr", "y", "deg/s"),
        ("Noraxon MyoMotion-Segments-Shank RT-Gyroscope-x (deg/s)", "shank", "right", "gyr", "x", "deg/s"),
        ("Foot Accel Sensor X RT (mG)", "foot", "right", "acc", "x", "mG"),
        ("Thigh pitch RT (deg)", "thigh", "right", "pitch", None, "deg"),
        ("Contact RT", None, "right", "contact", None, None),
        ("Contact LT", None, "left", "contact", None, None),
        ("Noraxon MyoMotion-Trajectories-Heel RT-x (mm)", "heel", "right", "position", "x", "mm"),
        ("thigh_pitch_rt_deg", "thigh", "right", "pitch", None, "deg"),
        ("shank_pitch_lt_deg", "shank", "left", "pitch", None, "deg"),
        ("contact_rt", None, "right", "contact", None, None),
        ("hip_flexion_rt_deg", "hip", "right", "flexion", None, "deg"),
        ("time", None, None, "time", None, "s"),
        ("t_ms", None, None, "time", None, "ms"),
        ("acc_y_g", None, None, "acc", "y", "g"),
        ("gyr_z_dps", None, None, "gyr", "z", "deg/s"),
        ("gyr_x_rad_s", None, None, "gyr", "x", "rad/s"),
        ("pitch_deg", None, None, "pitch", None, "deg"),
        ("fsr_heel", "heel", None, "fsr", None, None),
        ("  THIGH ACCEL SENSOR Y RT (MG) ", "thigh", "right", "acc", "y", "mG"),
    ],
)
def test_parse_column_name(name, segment, side, quantity, axis, unit):
    spec = parse_column_name(name)
    assert (spec.segment, spec.side, spec.quantity, spec.axis, spec.unit) == (segment, side, quantity, axis, unit)
    assert spec.name == name


def test_unknown_words_give_no_fields():
    spec = parse_column_name("lumbar_flexion_deg")
    assert spec.side is None and spec.axis is None
    assert parse_column_name("Marker 12").quantity is None


@pytest.mark.parametrize(
    "name, si, factor",
    [
        ("Thigh Accel Sensor X RT (mG)", "m/s^2", MG_TO_M_S2),
        ("acc_x_g", "m/s^2", G_TO_M_S2),
        ("gyr_x_dps", "rad/s", DEG_TO_RAD),
        ("Thigh pitch RT (deg)", "rad", DEG_TO_RAD),
        ("Noraxon MyoMotion-Trajectories-Heel RT-x (mm)", "m", 1e-3),
        ("t_ms", "s", 1e-3),
    ],
)
def test_si_factor_from_the_unit_in_the_name(name, si, factor):
    assert si_factor(parse_column_name(name), si) == pytest.approx(factor)


def test_si_factor_refuses_a_wrong_or_missing_unit():
    with pytest.raises(ValueError, match="not convertible to rad/s"):
        si_factor(parse_column_name("Thigh pitch RT (deg)"), "rad/s")
    with pytest.raises(ValueError, match="states no unit"):
        si_factor(parse_column_name("Thigh Accel Sensor X RT"), "m/s^2")
