"""Seeded, order-independent random streams: one generator per (seed, participant, trial, purpose)."""

from __future__ import annotations

import zlib

import numpy as np


def _key(x: str | int) -> int:
    if isinstance(x, (int, np.integer)):
        return int(x) & 0xFFFFFFFF
    return zlib.crc32(str(x).encode("utf-8"))


def rng_for(seed: int, *keys: str | int) -> np.random.Generator:
    """A generator that depends only on ``seed`` and ``keys`` (e.g. ``"S001", "trial", 2``).

    Adding participants or trials never changes the draws of the others.
    """
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *(_key(k) for k in keys)]))


def uniform_in(rng: np.random.Generator, bounds, size=None) -> np.ndarray | float:
    """A uniform draw in ``bounds = [lo, hi]``."""
    lo, hi = float(bounds[0]), float(bounds[1])
    return rng.uniform(lo, hi, size=size)
