"""Walking paths: the 200 m indoor track of GaitPrint (a stadium with eased bends) and a walkway.

A path is sampled on a fine arc-length grid: position (x, y) in m, heading ψ in rad (0 = +X,
counter-clockwise positive), curvature κ in 1/m. Curvature is a box-smoothed stadium curvature,
so each bend is entered through a linear curvature ramp of ``transition_m`` (a clothoid), and the
heading rate ψ̇ = κ ṡ is continuous: no acceleration spikes at the ends of the straights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_DS_M = 0.02


@dataclass(frozen=True)
class Path:
    """A path sampled at arc lengths ``s`` (m, from the path's start)."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray

    def at(self, s_m: np.ndarray) -> dict[str, np.ndarray]:
        """Position, heading, curvature and left normal at arc lengths ``s_m`` (m)."""
        s_m = np.asarray(s_m, dtype=np.float64)
        if s_m.size and (s_m.min() < self.s[0] - 1e-9 or s_m.max() > self.s[-1] + 1e-9):
            raise ValueError(f"arc length {s_m.min():.2f}..{s_m.max():.2f} m outside the path "
                             f"({self.s[0]:.2f}..{self.s[-1]:.2f} m)")
        psi = np.interp(s_m, self.s, self.psi)
        return {
            "x": np.interp(s_m, self.s, self.x),
            "y": np.interp(s_m, self.s, self.y),
            "psi": psi,
            "kappa": np.interp(s_m, self.s, self.kappa),
            "nx": -np.sin(psi),
            "ny": np.cos(psi),
        }


def _integrate(s: np.ndarray, kappa: np.ndarray, psi0: float) -> Path:
    ds = np.diff(s)
    psi = psi0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    c, sn = np.cos(psi), np.sin(psi)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * ds)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (sn[1:] + sn[:-1]) * ds)])
    return Path(s=s, x=x, y=y, psi=psi, kappa=kappa)


def stadium_curvature(*, s_m: np.ndarray, length_m: float, turn_radius_m: float, transition_m: float) -> np.ndarray:
    """Curvature (1/m) of a stadium track at arc lengths ``s_m`` measured from the start of a straight.

    Two straights of (length − 2πr)/2 and two semicircles of radius r, counter-clockwise; the
    piecewise-constant curvature is averaged over a window of ``transition_m`` (linear ramps).
    """
    straight = (length_m - 2.0 * np.pi * turn_radius_m) / 2.0
    if straight <= transition_m:
        raise ValueError(f"simulate.track: a {length_m} m track cannot have bends of radius {turn_radius_m} m "
                         f"and {transition_m} m transitions (straights of {straight:.1f} m)")
    bend = np.pi * turn_radius_m
    s_m = np.asarray(s_m, dtype=np.float64)
    half = max(transition_m, 1e-9) / 2.0
    # bends of every lap that can touch [s - half, s + half]: [L + n·len, L + πr + n·len] and
    # [2L + πr + n·len, len + n·len]; the box average of their indicator is overlap / width
    laps = np.arange(np.floor((s_m.min() - half) / length_m) - 1, np.floor((s_m.max() + half) / length_m) + 2)
    starts = np.concatenate([straight + laps * length_m, 2 * straight + bend + laps * length_m])
    ends = starts + bend
    lo = np.maximum(s_m[..., None] - half, starts)
    hi = np.minimum(s_m[..., None] + half, ends)
    return np.clip(hi - lo, 0.0, None).sum(axis=-1) / (2.0 * half) / turn_radius_m


def stadium_path(*, length_m: float, turn_radius_m: float, transition_m: float, start_m: float,
                 distance_m: float) -> Path:
    """The track from arc length ``start_m`` for ``distance_m`` (m), starting at the origin.

    The path's own frame: at ``start_m`` the walker is at (0, 0); headings are absolute track
    headings (0 along the first straight).
    """
    s = np.arange(0.0, distance_m + 2 * _DS_M, _DS_M)
    kappa = stadium_curvature(s_m=start_m + s, length_m=length_m, turn_radius_m=turn_radius_m,
                              transition_m=transition_m)
    # heading at start_m: integral of the curvature from the track origin
    pre = np.arange(0.0, start_m + _DS_M / 2, _DS_M)
    if pre.size > 1:
        k_pre = stadium_curvature(s_m=pre, length_m=length_m, turn_radius_m=turn_radius_m, transition_m=transition_m)
        psi0 = float(np.sum(0.5 * (k_pre[1:] + k_pre[:-1]) * np.diff(pre)))
    else:
        psi0 = 0.0
    return _integrate(s, kappa, psi0)


def straight_path(*, distance_m: float, heading_rad: float = 0.0) -> Path:
    """A straight walkway of ``distance_m`` (m) along ``heading_rad``."""
    s = np.arange(0.0, distance_m + 2 * _DS_M, _DS_M)
    return _integrate(s, np.zeros_like(s), heading_rad)
