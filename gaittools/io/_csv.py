"""Shared CSV mechanics of the readers: header, fast numeric columns, time-base and NaN checks.

Every failure is a :class:`~gaittools.io.errors.DataFormatError` naming the file, the column or
line, what was expected and what was found. Line numbers are 1-based file lines (line 1 = header).
"""

from __future__ import annotations

import csv
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from gaittools.io.errors import DataFormatError


def read_header(path: Path) -> list[str]:
    """The column names of the CSV's first line (a missing, empty or duplicated header fails)."""
    if not path.is_file():
        raise DataFormatError(path, "file not found")
    with path.open(newline="", encoding="utf-8-sig") as fh:
        first = fh.readline()
    if not first.strip():
        raise DataFormatError(path, "empty file: expected a header row of column names")
    names = next(csv.reader([first]))
    names = [n.strip() for n in names]
    dups = sorted(n for n, count in Counter(names).items() if count > 1)
    if dups:
        raise DataFormatError(path, f"duplicated column name(s) {dups} in the header")
    return names


def _check_final_newline(path: Path) -> None:
    """A complete CSV ends with a newline; one that does not was cut while being written."""
    with path.open("rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        if size == 0:
            return
        fh.seek(max(size - 256, 0))
        tail = fh.read()
    if not tail.endswith(b"\n"):
        last = tail.splitlines()[-1].decode("utf-8", "replace") if tail.splitlines() else ""
        raise DataFormatError(path, f"file does not end with a newline: the last row {last!r} may be cut "
                                    "mid-row (a complete export ends every row with a newline)")


def _first_bad_line(path: Path, n_fields: int) -> tuple[int, int] | None:
    """(line number, field count) of the first data line whose field count is not ``n_fields``."""
    with path.open(newline="", encoding="utf-8-sig") as fh:
        for lineno, row in enumerate(csv.reader(fh), start=1):
            if row and len(row) != n_fields:
                return lineno, len(row)
    return None


def read_numeric_columns(path: Path, header: list[str], names: list[str]) -> dict[str, np.ndarray]:
    """Read the named columns as float64 arrays (empty cells and ``NaN`` → NaN), with pyarrow.

    A row with the wrong number of fields (a file cut mid-row), a file that does not end with a
    newline (its last row may be cut inside a number: ``…,1000`` written as ``…,10``), an unknown
    column or a non-numeric cell is an error naming the line or the column.
    """
    try:
        table = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(use_threads=False, encoding="utf8", column_names=list(header),
                                           skip_rows=1),
            parse_options=pacsv.ParseOptions(newlines_in_values=False),
            convert_options=pacsv.ConvertOptions(
                include_columns=list(names),
                column_types={n: pa.float64() for n in names},
                strings_can_be_null=True,
            ),
        )
    except pa.ArrowKeyError as exc:
        raise DataFormatError(path, f"column not found by the CSV parser: {exc}") from None
    except pa.ArrowInvalid as exc:
        msg = str(exc)
        if "Expected" in msg and "columns" in msg:
            bad = _first_bad_line(path, len(header))
            where = f"line {bad[0]} has {bad[1]} fields" if bad else msg
            raise DataFormatError(
                path, f"malformed CSV (cut mid-row?): {where}, expected {len(header)} like the header"
            ) from None
        if "conversion error" in msg:
            m = re.search(r"column #(\d+)", msg)
            col = f"column {header[int(m.group(1))]!r}: " if m and int(m.group(1)) < len(header) else ""
            raise DataFormatError(path, f"non-numeric value in {col}{msg}") from None
        raise DataFormatError(path, f"cannot parse CSV: {msg}") from None
    _check_final_newline(path)  # the rows all parsed, but the last may still be cut inside a number
    if table.num_rows == 0:
        raise DataFormatError(path, "no data rows after the header")
    return {n: table.column(n).to_numpy(zero_copy_only=False).astype(np.float64, copy=False) for n in names}


def check_time_base(
    path: Path, column: str, time_s: np.ndarray, *, rate_hz: float, tolerance: float
) -> None:
    """Check that ``time_s`` (s) is sampled at ``rate_hz``: strictly increasing, no gaps.

    ``tolerance`` is the allowed deviation of any one step from 1/rate_hz, as a fraction of the
    step; the median step must be within the same fraction of 1/rate_hz (else the file's rate is
    not the declared one).
    """
    t = np.asarray(time_s, dtype=np.float64)
    if t.size < 2:
        raise DataFormatError(path, f"column {column!r}: fewer than 2 samples")
    nan = np.flatnonzero(~np.isfinite(t))
    if nan.size:
        raise DataFormatError(path, f"column {column!r}: missing time stamp at line {nan[0] + 2}")
    dt = np.diff(t)
    back = np.flatnonzero(dt <= 0)
    if back.size:
        i = back[0]
        raise DataFormatError(
            path,
            f"column {column!r}: time goes backwards (or repeats) at line {i + 3}: "
            f"{t[i + 1]:.6g} s after {t[i]:.6g} s; expected strictly increasing time",
        )
    step = 1.0 / rate_hz
    median = float(np.median(dt))
    if abs(median - step) > tolerance * step:
        raise DataFormatError(
            path,
            f"column {column!r}: sampling rate is {1.0 / median:.6g} Hz (median step {median:.6g} s), "
            f"expected the declared {rate_hz:g} Hz",
        )
    bad = np.flatnonzero(np.abs(dt - step) > tolerance * step)
    if bad.size:
        i = bad[0]
        kind = "gap" if dt[i] > step else "irregular step"
        raise DataFormatError(
            path,
            f"column {column!r}: {kind} of {dt[i]:.6g} s at line {i + 3} ({t[i]:.6g} s → {t[i + 1]:.6g} s); "
            f"expected steps of {step:.6g} s ± {tolerance:.0%} ({bad.size} such step(s) in the file)",
        )


def nan_runs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(start index, length) of every run of NaN in the 1-D array ``x``."""
    isnan = np.isnan(x)
    if not isnan.any():
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    edges = np.diff(np.concatenate(([0], isnan.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return starts, stops - starts


def fill_short_nan_runs(
    path: Path, column: str, x: np.ndarray, *, max_run: int, method: str = "linear"
) -> tuple[np.ndarray, int]:
    """Fill NaN runs of at most ``max_run`` samples; a longer run is an error naming its line.

    ``method="linear"`` interpolates linearly between the neighbouring samples (a run at the start
    or end of the file holds the nearest valid sample); ``method="previous"`` holds the previous
    valid sample (for 0/1000 contact states). Returns the filled copy and the number of filled
    samples.
    """
    starts, lengths = nan_runs(x)
    if starts.size == 0:
        return x, 0
    if lengths.max() > max_run:
        k = int(np.argmax(lengths > max_run))
        raise DataFormatError(
            path,
            f"column {column!r}: {int(lengths[k])} consecutive missing values (NaN) from line "
            f"{int(starts[k]) + 2}; at most {max_run} are interpolated (ingest max_nan_run)",
        )
    valid = ~np.isnan(x)
    if not valid.any():
        raise DataFormatError(path, f"column {column!r}: every value is missing")
    idx = np.arange(x.size)
    if method == "linear":
        out = np.interp(idx, idx[valid], x[valid])
    elif method == "previous":
        last = np.maximum.accumulate(np.where(valid, idx, -1))
        first_valid = int(np.argmax(valid))
        out = x[np.where(last < 0, first_valid, last)]
    else:  # pragma: no cover - programming error
        raise ValueError(f"unknown fill method {method!r}")
    return out, int((~valid).sum())
