"""Selecting columns by (segment, side, quantity, axis) and converting them to SI units."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from gaittools.io._columns import ColumnSpec, si_factor
from gaittools.io.errors import DataFormatError

_SIDE_ABBR = {"right": "RT", "left": "LT"}


def side_abbr(side: str) -> str:
    """``"right"`` → ``"RT"`` (the MR3 spelling), ``"left"`` → ``"LT"``."""
    return _SIDE_ABBR[side]


def _matches(spec: ColumnSpec, *, segment: str | None, side: str | None, quantity: str,
             axis: str | None) -> bool:
    return (
        spec.quantity == quantity
        and (segment is None or spec.segment == segment)
        and (side is None or spec.side == side)
        and (axis is None or spec.axis == axis)
    )


def select_columns(
    path: Path,
    specs: Sequence[ColumnSpec],
    *,
    what: str,
    quantity: str,
    segment: str | None = None,
    side: str | None = None,
    axes: Sequence[str] | None = None,
    examples: Sequence[str] = (),
) -> list[ColumnSpec]:
    """The one column per axis (or the one column, ``axes=None``) that matches the request.

    ``examples`` are example names for the message; ``{A}`` / ``{a}`` in them stand for the
    missing axis in upper / lower case. A missing or ambiguous column is a :class:`DataFormatError` naming the file, the column(s)
    expected (fields and example names) and the candidate columns found (same segment or same
    quantity, any side or axis).
    """
    wanted = list(axes) if axes is not None else [None]
    chosen: list[ColumnSpec] = []
    missing: list[str | None] = []
    for ax in wanted:
        hits = [s for s in specs if _matches(s, segment=segment, side=side, quantity=quantity, axis=ax)]
        if axes is None and len(hits) > 1:
            # a single-column quantity: prefer the column without an axis
            no_axis = [s for s in hits if s.axis is None]
            hits = no_axis if len(no_axis) == 1 else hits
        if len(hits) == 1:
            chosen.append(hits[0])
        elif not hits:
            missing.append(ax)
        else:
            raise DataFormatError(
                path,
                f"ambiguous {what} column{'' if ax is None else f' for axis {ax}'}: "
                f"{[s.name for s in hits]} all match; expected exactly one",
            )
    if missing:
        fields = ", ".join(
            f"{k}={v}" for k, v in (("segment", segment), ("side", side), ("quantity", quantity)) if v
        )
        axes_txt = "" if axes is None else f" for axis {'/'.join(str(a) for a in missing)}"
        shown = [e.format(A=str(ax).upper(), a=ax) for e in examples for ax in missing]
        shown = list(dict.fromkeys(shown))
        candidates = [s.name for s in specs if (segment is not None and s.segment == segment)
                      or s.quantity == quantity]
        raise DataFormatError(
            path,
            f"missing {what} column{axes_txt} ({fields}); expected column(s) like "
            f"{shown}; candidate columns found: {candidates or 'none'}",
        )
    return chosen


def factor_to(path: Path, spec: ColumnSpec, si_unit: str) -> float:
    """SI conversion factor of a column from the unit in its name, or a DataFormatError."""
    try:
        return si_factor(spec, si_unit)
    except ValueError as exc:
        raise DataFormatError(path, f"{exc} (state the unit in the name, e.g. '(mG)' or '_deg')") from None
