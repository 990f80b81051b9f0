"""GaitPrint / MR3 reader: column selection by name, SI units, validation, and the real excerpt."""

from __future__ import annotations

import numpy as np
import pytest
from test_io_synthetic import MR3_COLUMNS, make_walk, write_gaitprint_trial

from gaittools.conventions import DEG_TO_RAD
from gaittools.ingest._events import heel_strikes_from_contact
from gaittools.io import DataFormatError, parse_gaitprint_name, read_gaitprint_trial

ALL = ("acc", "gyr", "pitch", "contact", "heel")
NAME = "S001_G01_D01_B01_T01.csv"


@pytest.fixture(scope="module")
def walk():
    return make_walk(n_cycles=8, seed=11)


def _edit_lines(path, fn):
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(fn(lines)))
    return path


def _set_cell(line: str, col: int, value: str) -> str:
    cells = line.rstrip("\n").split(",")
    cells[col] = value
    return ",".join(cells) + "\n"


def test_reads_columns_by_name_in_si_units(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk, shuffle_seed=5)
    trial = read_gaitprint_trial(path, quantities=ALL)
    np.testing.assert_allclose(trial.time_s, walk.time_s, atol=1e-9)
    np.testing.assert_allclose(trial.acc, walk.acc, atol=1e-5)  # mG → m/s², 6 decimals written
    np.testing.assert_allclose(trial.gyr, walk.gyr, atol=1e-6)  # deg/s → rad/s
    np.testing.assert_allclose(trial.pitch, walk.pitch, atol=1e-6)  # deg → rad
    np.testing.assert_allclose(trial.heel, walk.heel, atol=1e-8)  # mm → m
    np.testing.assert_array_equal(trial.contact, walk.contact)
    assert trial.columns["acc"] == tuple(MR3_COLUMNS["acc"])
    assert trial.columns["contact"] == ("Contact RT",)
    assert trial.nan_filled == {}
    frame = trial.to_frame()
    assert list(frame.columns[:8]) == ["time_s", "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z", "pitch"]


def test_column_order_does_not_matter(tmp_path, walk):
    a = read_gaitprint_trial(write_gaitprint_trial(tmp_path / "a" / NAME, walk, shuffle_seed=1), quantities=ALL)
    b = read_gaitprint_trial(write_gaitprint_trial(tmp_path / "b" / NAME, walk, shuffle_seed=2), quantities=ALL)
    header_a = (tmp_path / "a" / NAME).read_text().splitlines()[0]
    header_b = (tmp_path / "b" / NAME).read_text().splitlines()[0]
    assert header_a != header_b
    np.testing.assert_array_equal(a.acc, b.acc)
    np.testing.assert_array_equal(a.gyr, b.gyr)


def test_left_side_picks_the_lt_columns(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    trial = read_gaitprint_trial(path, side="left", quantities=("acc", "pitch", "contact"))
    assert trial.columns["acc"] == tuple(f"Thigh Accel Sensor {a} LT (mG)" for a in "XYZ")
    assert trial.columns["pitch"] == ("Thigh pitch LT (deg)",)
    assert trial.columns["contact"] == ("Contact LT",)


def test_excerpt_style_names_go_through_the_same_path(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk,
                                 rename={"Thigh pitch RT (deg)": "thigh_pitch_rt_deg", "Contact RT": "contact_rt"})
    trial = read_gaitprint_trial(path, quantities=("pitch", "contact"))
    assert trial.columns == {"pitch": ("thigh_pitch_rt_deg",), "contact": ("contact_rt",)}
    np.testing.assert_allclose(trial.pitch, walk.pitch, atol=1e-6)
    np.testing.assert_array_equal(trial.contact, walk.contact)


def test_missing_thigh_column_names_file_expected_and_candidates(tmp_path, walk):
    gyr_y = "Noraxon MyoMotion-Segments-Thigh RT-Gyroscope-y (deg/s)"
    path = write_gaitprint_trial(tmp_path / NAME, walk, drop=(gyr_y,))
    with pytest.raises(DataFormatError) as err:
        read_gaitprint_trial(path)
    msg = str(err.value)
    assert str(path) in msg
    assert "missing right thigh gyroscope column for axis y" in msg
    assert gyr_y in msg  # the expected name
    assert "Noraxon MyoMotion-Segments-Thigh RT-Gyroscope-x (deg/s)" in msg  # a candidate found
    assert err.value.path == path


def test_ambiguous_column_is_an_error(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk, rename={"Shank pitch RT (deg)": "thigh_pitch_rt_deg"})
    with pytest.raises(DataFormatError, match="ambiguous right thigh pitch column"):
        read_gaitprint_trial(path, quantities=("pitch",))


def test_a_column_without_unit_is_an_error(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk, rename={MR3_COLUMNS["acc"][0]: "Thigh Accel Sensor X RT"})
    with pytest.raises(DataFormatError, match=r"'Thigh Accel Sensor X RT' states no unit"):
        read_gaitprint_trial(path)


def test_csv_cut_mid_row(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    text = path.read_text()
    cut = text[: len(text) - len(text.splitlines()[-1]) // 2 - 1]  # half of the last line
    path.write_text(cut)
    n_lines = cut.count("\n") + 1
    with pytest.raises(DataFormatError, match=rf"cut mid-row\?\): line {n_lines} has \d+ fields, expected") as err:
        read_gaitprint_trial(path)
    assert str(path) in str(err.value)


def test_isolated_nans_are_interpolated(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    header = path.read_text().splitlines()[0].split(",")
    col = header.index("Thigh pitch RT (deg)")
    rows = (100, 101, 500)  # data rows (0-based); file lines are row + 2
    _edit_lines(path, lambda lines: [_set_cell(ln, col, "") if i - 1 in rows else ln for i, ln in enumerate(lines)])
    trial = read_gaitprint_trial(path, quantities=("pitch",), max_nan_run=2)
    assert trial.nan_filled == {"Thigh pitch RT (deg)": 3}
    expected = walk.pitch.copy()
    expected[[100, 101]] = np.interp([100, 101], [99, 102], walk.pitch[[99, 102]])
    expected[500] = 0.5 * (walk.pitch[499] + walk.pitch[501])
    np.testing.assert_allclose(trial.pitch, expected, atol=1e-6)


def test_nan_run_longer_than_the_limit(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    header = path.read_text().splitlines()[0].split(",")
    col = header.index("Thigh Accel Sensor Y RT (mG)")
    bad = set(range(300, 306))  # 6 consecutive samples
    _edit_lines(path, lambda lines: [_set_cell(ln, col, "NaN") if i - 1 in bad else ln for i, ln in enumerate(lines)])
    with pytest.raises(DataFormatError, match=r"'Thigh Accel Sensor Y RT \(mG\)': 6 consecutive missing values "
                                              r"\(NaN\) from line 302; at most 5") as err:
        read_gaitprint_trial(path, max_nan_run=5)
    assert str(path) in str(err.value)


def test_time_that_goes_backwards(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    _edit_lines(path, lambda lines: [_set_cell(ln, 0, "0.100000") if i == 41 else ln for i, ln in enumerate(lines)])
    with pytest.raises(DataFormatError, match=r"'time': time goes backwards \(or repeats\) at line 42"):
        read_gaitprint_trial(path)


def test_time_with_a_gap(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    _edit_lines(path, lambda lines: lines[:200] + lines[204:])  # 4 samples lost
    with pytest.raises(DataFormatError, match=r"'time': gap of 0.025 s at line 201") as err:
        read_gaitprint_trial(path)
    assert str(path) in str(err.value)


def test_sampling_rate_that_is_not_the_declared_one(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    with pytest.raises(DataFormatError, match=r"sampling rate is 200 Hz .* expected the declared 100 Hz"):
        read_gaitprint_trial(path, rate_hz=100.0)


def test_non_numeric_cell(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    _edit_lines(path, lambda lines: [_set_cell(ln, 0, "abc") if i == 10 else ln for i, ln in enumerate(lines)])
    with pytest.raises(DataFormatError, match="non-numeric value"):
        read_gaitprint_trial(path)


def test_gaitprint_file_names():
    n = parse_gaitprint_name("data/S012_G01_D02_B03_T04.csv")
    assert (n.participant, n.group, n.day, n.block, n.trial) == ("S012", 1, 2, 3, 4)
    with pytest.raises(DataFormatError, match="not a GaitPrint trial name"):
        parse_gaitprint_name("S12_T1.csv")


# --- the real excerpt ---------------------------------------------------------------------------------

EXCERPT_STRIDES_S = {"healthy_young": 1.13, "healthy_middle": 0.89, "healthy_old": 1.05}
"""Mean stride durations stated in the excerpt's PROVENANCE.md."""


@pytest.mark.parametrize("stem", sorted(EXCERPT_STRIDES_S))
def test_real_excerpt_pitch_and_contact(excerpt_dir, stem):
    trial = read_gaitprint_trial(excerpt_dir / f"{stem}.csv", quantities=("pitch", "contact"))
    assert trial.columns == {"pitch": ("thigh_pitch_rt_deg",), "contact": ("contact_rt",)}
    assert trial.n_samples == 10_000
    idx, hs = heel_strikes_from_contact(contact=trial.contact, time_s=trial.time_s)
    strides = np.diff(hs)
    assert 40 <= hs.size <= 60  # 50 s of walking
    assert round(float(strides.mean()), 2) == EXCERPT_STRIDES_S[stem]
    assert strides.max() < 1.25 * strides.min()  # every 0→1000 transition is a real heel strike
    # pitch in rad: the range over a cycle is 44–56 deg, the minimum near 50 % of the cycle
    cycles = [trial.pitch[a:b] for a, b in zip(idx[:-1], idx[1:])]
    ranges = np.array([c.max() - c.min() for c in cycles]) / DEG_TO_RAD
    assert 40.0 < np.median(ranges) < 60.0
    argmin = np.median([np.argmin(c) / c.size for c in cycles])
    assert 0.4 < argmin < 0.65


def test_real_excerpt_has_no_imu_columns(excerpt_dir):
    with pytest.raises(DataFormatError) as err:
        read_gaitprint_trial(excerpt_dir / "healthy_young.csv", quantities=("acc",))
    msg = str(err.value)
    assert "missing right thigh accelerometer column for axis x/y/z" in msg
    assert "'thigh_pitch_rt_deg'" in msg  # the thigh columns it did find


def test_real_excerpt_left_side(excerpt_dir):
    trial = read_gaitprint_trial(excerpt_dir / "healthy_old.csv", side="left", quantities=("pitch", "contact"))
    assert trial.columns == {"pitch": ("thigh_pitch_lt_deg",), "contact": ("contact_lt",)}
    _, hs = heel_strikes_from_contact(contact=trial.contact, time_s=trial.time_s)
    assert abs(np.diff(hs).mean() - EXCERPT_STRIDES_S["healthy_old"]) < 0.02


def test_csv_cut_inside_the_last_number(tmp_path, walk):
    """A cut that leaves the field count intact (``…,1000`` written as ``…,10``) is caught too."""
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    text = path.read_text()
    path.write_text(text.rstrip("\n")[:-2])
    with pytest.raises(DataFormatError, match="does not end with a newline") as err:
        read_gaitprint_trial(path)
    assert str(path) in str(err.value)


def test_non_numeric_cell_names_its_column(tmp_path, walk):
    path = write_gaitprint_trial(tmp_path / NAME, walk)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    col = next(i for i, name in enumerate(header) if name.startswith("Thigh pitch RT"))
    row = lines[5].split(",")
    row[col] = "abc"
    lines[5] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"non-numeric value in column 'Thigh pitch RT \(deg\)'"):
        read_gaitprint_trial(path)
