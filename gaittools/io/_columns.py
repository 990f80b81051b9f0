"""Column-name parser: a raw column name → (segment, side, quantity, axis, unit).

Readers select columns by these fields, never by position. The parser understands

- Noraxon MR3 export names: ``Thigh Accel Sensor X RT (mG)``,
  ``Noraxon MyoMotion-Segments-Thigh RT-Gyroscope-x (deg/s)``, ``Thigh pitch RT (deg)``,
  ``Contact RT``, ``Noraxon MyoMotion-Trajectories-Heel RT-x (mm)``;
- the renamed columns of the real GaitPrint excerpt: ``thigh_pitch_rt_deg``, ``contact_rt``;
- the exoskeleton-log names of docs/formats.md: ``t_ms``, ``acc_x_g``, ``gyr_y_dps``,
  ``pitch_deg``, ``fsr_heel``.

Matching is case-insensitive on whole words (split at spaces, ``-``, ``_``, ``.``, ``/``). The unit
is the text in a trailing ``( … )``; without parentheses, a trailing unit word (``_deg``, ``_g``,
``_dps``, ``_ms``, ``_deg_s`` …). Fields that the name does not state are ``None``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from gaittools.conventions import DEG_TO_RAD, G_TO_M_S2, MG_TO_M_S2

SEGMENT_WORDS: dict[str, str] = {
    w: w
    for w in (
        "thigh", "shank", "foot", "pelvis", "heel", "toe", "trunk", "lumbar", "thoracic",
        "head", "hip", "knee", "ankle", "forearm", "hand", "shoulder", "elbow", "wrist",
        "sacrum", "cervical", "upperarm", "arm",
    )
} | {"shin": "shank", "upper": "upperarm"}
"""Words naming a body segment (or landmark) → canonical segment name."""

QUANTITY_WORDS: dict[str, str] = {
    "accel": "acc", "acceleration": "acc", "accelerometer": "acc", "acc": "acc",
    "gyroscope": "gyr", "gyro": "gyr", "gyr": "gyr", "angularvelocity": "gyr",
    "pitch": "pitch", "roll": "roll", "yaw": "yaw",
    "contact": "contact",
    "trajectories": "position", "trajectory": "position", "position": "position",
    "fsr": "fsr",
    "time": "time",
    "flexion": "flexion", "dorsiflexion": "flexion", "abduction": "abduction",
    "rotation": "rotation",
}
"""Words naming a measured quantity → canonical quantity name."""

SIDE_WORDS: dict[str, str] = {"rt": "right", "right": "right", "lt": "left", "left": "left"}
AXIS_WORDS: frozenset[str] = frozenset({"x", "y", "z"})

# Unit spellings (lower case, spaces removed) → canonical unit.
_UNIT_SPELLINGS: dict[str, str] = {
    "mg": "mG", "g": "g", "m/s^2": "m/s^2", "m/s2": "m/s^2", "m/s²": "m/s^2", "mps2": "m/s^2",
    "deg/s": "deg/s", "dps": "deg/s", "°/s": "deg/s", "degs": "deg/s", "deg_s": "deg/s",
    "rad/s": "rad/s", "rads": "rad/s", "rad_s": "rad/s", "rps": "rad/s",
    "deg": "deg", "°": "deg", "degrees": "deg", "rad": "rad", "radians": "rad",
    "mm": "mm", "cm": "cm", "m": "m",
    "s": "s", "sec": "s", "ms": "ms",
    "counts": "counts", "adc": "counts", "count": "counts",
}

UNIT_TO_SI: dict[str, tuple[str, float]] = {
    "mG": ("m/s^2", MG_TO_M_S2),
    "g": ("m/s^2", G_TO_M_S2),
    "m/s^2": ("m/s^2", 1.0),
    "deg/s": ("rad/s", DEG_TO_RAD),
    "rad/s": ("rad/s", 1.0),
    "deg": ("rad", DEG_TO_RAD),
    "rad": ("rad", 1.0),
    "mm": ("m", 1e-3),
    "cm": ("m", 1e-2),
    "m": ("m", 1.0),
    "s": ("s", 1.0),
    "ms": ("s", 1e-3),
    "counts": ("counts", 1.0),
}
"""Canonical unit → (SI unit, factor): value_SI = value * factor."""

_PAREN_UNIT = re.compile(r"\(([^()]*)\)\s*$")
_SPLIT = re.compile(r"[\s\-_./]+")


@dataclass(frozen=True)
class ColumnSpec:
    """What a column name says about its column (``None`` where the name says nothing)."""

    name: str
    segment: str | None
    side: str | None
    """``"left"`` / ``"right"``."""
    quantity: str | None
    """``acc``, ``gyr``, ``pitch``, ``contact``, ``position``, ``fsr``, ``time``, or another angle."""
    axis: str | None
    """``x`` / ``y`` / ``z``."""
    unit: str | None
    """Canonical unit (keys of ``UNIT_TO_SI``)."""


def _norm_unit(text: str) -> str | None:
    return _UNIT_SPELLINGS.get(text.strip().lower().replace(" ", ""))


def parse_column_name(name: str) -> ColumnSpec:
    """Parse one column name into a :class:`ColumnSpec` (never fails; unknown words are ignored)."""
    text = name.strip()
    unit: str | None = None
    m = _PAREN_UNIT.search(text)
    if m:
        unit = _norm_unit(m.group(1))
        text = text[: m.start()]
    words = [w for w in _SPLIT.split(text.lower()) if w]
    if unit is None and not m and len(words) >= 2:
        # trailing unit word(s) of underscore-style names: ..._deg_s, ..._deg, ..._g, t_ms
        two = _norm_unit("_".join(words[-2:])) if len(words) >= 3 else None
        if two is not None and "/" in two:
            unit, words = two, words[:-2]
        else:
            one = _norm_unit(words[-1])
            if one is not None and words[-1] not in SIDE_WORDS and words[-1] not in AXIS_WORDS:
                unit, words = one, words[:-1]
    segment = side = quantity = axis = None
    for w in words:
        if segment is None and w in SEGMENT_WORDS:
            segment = SEGMENT_WORDS[w]
        elif side is None and w in SIDE_WORDS:
            side = SIDE_WORDS[w]
        elif quantity is None and w in QUANTITY_WORDS:
            quantity = QUANTITY_WORDS[w]
        elif axis is None and w in AXIS_WORDS:
            axis = w
    if quantity is None and words == ["t"]:
        quantity = "time"
    if quantity == "time" and unit is None:
        unit = "s"
    return ColumnSpec(name=name, segment=segment, side=side, quantity=quantity, axis=axis, unit=unit)


def parse_header(names: list[str]) -> list[ColumnSpec]:
    """Parse every column name of a header."""
    return [parse_column_name(n) for n in names]


def si_factor(spec: ColumnSpec, si_unit: str) -> float:
    """Factor that converts ``spec``'s column to ``si_unit``; raises ``ValueError`` if impossible."""
    if spec.unit is None or spec.unit not in UNIT_TO_SI:
        raise ValueError(f"column {spec.name!r} states no unit convertible to {si_unit}")
    target, factor = UNIT_TO_SI[spec.unit]
    if target != si_unit:
        raise ValueError(f"column {spec.name!r} is in {spec.unit}, which is not convertible to {si_unit}")
    return factor
