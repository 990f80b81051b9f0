"""Sequential leave-one-subject-out selection (the paper's Methods), as pure functions of result tables.

For a held-out participant h, the training side is every other participant of the cohort (four in
the paper). Stage 1: the candidate with the lowest mean (over the training side) Stage 1 RMSE over
their subsequent trials, the lower epoch count on a tie. Stage 2, with that Stage 1 configuration
fixed: the lowest mean prequential RMSE over the same participants, the lower mean update count on a
tie. Remaining exact ties go to the earlier candidate in grid order (params order), so the choice is
a function of the table alone. h's own results never enter its fold: these functions do not even
receive them (:func:`training_side` drops h before anything is averaged).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any


class SelectionError(ValueError):
    """A fold cannot be selected (a missing result, no training-side participant)."""


def training_side(participants: Sequence[str], held_out: str) -> list[str]:
    """The participants whose results select the configuration of ``held_out``'s fold (sorted)."""
    if held_out not in participants:
        raise SelectionError(f"LOSO: held-out participant {held_out} is not in the cohort {sorted(participants)}")
    side = sorted(p for p in participants if p != held_out)
    if not side:
        raise SelectionError(f"LOSO: no training-side participant for {held_out} (the cohort has one participant)")
    return side


def _mean(values: list[float]) -> float:
    return math.fsum(values) / len(values)


def _scores(table: Mapping[tuple[str, int], Any], side: list[str], n: int, what: str) -> list[list[Any]]:
    out = []
    for i in range(n):
        row = []
        for p in side:
            if (p, i) not in table:
                raise SelectionError(f"LOSO {what}: no result of candidate {i} for participant {p}")
            row.append(table[(p, i)])
        out.append(row)
    return out


def select_stage1(table: Mapping[tuple[str, int], float], candidates: Sequence[Mapping[str, Any]], *,
                  participants: Sequence[str], held_out: str) -> tuple[int, float]:
    """(index into ``candidates``, mean training-side RMSE) of the fold's Stage 1 choice.

    ``table[(participant, i)]`` = the mean cycle RMSE (%GC) of candidate ``i`` over that participant's
    subsequent trials; ``candidates[i]["epochs"]`` breaks ties (lower first)."""
    side = training_side(participants, held_out)
    rows = _scores(table, side, len(candidates), "stage 1")
    means = [_mean([float(v) for v in r]) for r in rows]
    if not means:
        raise SelectionError("LOSO stage 1: no candidate")
    best = min(range(len(means)), key=lambda i: (means[i], int(candidates[i]["epochs"]), i))
    return best, means[best]


def select_stage2(table: Mapping[tuple[str, int], tuple[float, float]], candidates: Sequence[Mapping[str, Any]], *,
                  participants: Sequence[str], held_out: str) -> tuple[int, float, float]:
    """(index, mean training-side prequential RMSE, mean update count) of the fold's Stage 2 choice.

    ``table[(participant, i)]`` = (mean prequential cycle RMSE %GC, update count) of candidate ``i``
    on that participant, every candidate starting from the fold's Stage 1 configuration."""
    side = training_side(participants, held_out)
    rows = _scores(table, side, len(candidates), "stage 2")
    if not rows:
        raise SelectionError("LOSO stage 2: no candidate")
    means = [(_mean([float(v[0]) for v in r]), _mean([float(v[1]) for v in r])) for r in rows]
    best = min(range(len(means)), key=lambda i: (means[i][0], means[i][1], i))
    return best, means[best][0], means[best][1]


__all__ = ["SelectionError", "select_stage1", "select_stage2", "training_side"]
