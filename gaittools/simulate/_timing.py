"""Gait timing: cycle durations as a correlated random process and a smooth phase Φ(t).

Φ(t) is the continuous gait phase of the instrumented leg in cycles: heel strike k happens
exactly when Φ crosses the integer k. It is a monotone C¹ piecewise-cubic (PCHIP) through the
knots (t_k, k), so the phase rate Φ̇ (1/s) — and with it the thigh angular velocity — is
continuous, and the heel-strike instants are the knots themselves (the simulator's truth).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator


def ar1(*, rng: np.random.Generator, n: int, sd: float, rho: float) -> np.ndarray:
    """Stationary AR(1) series x_k = ρ x_{k−1} + √(1−ρ²) σ ε_k with marginal SD ``sd``."""
    if not 0.0 <= rho < 1.0:
        raise ValueError(f"AR(1) correlation must be in [0, 1), got {rho}")
    eps = rng.standard_normal(n)
    x = np.empty(n)
    if n == 0:
        return x
    x[0] = sd * eps[0]
    a, b = rho, np.sqrt(1.0 - rho * rho) * sd
    # the recursion is linear: x_k = Σ_j a^(k−j) b ε_j — evaluate with a scan-free filter
    from scipy.signal import lfilter

    x[1:] = lfilter([b], [1.0, -a], eps[1:], zi=np.array([a * x[0]]))[0]
    return x


def cycle_durations(*, rng: np.random.Generator, n: int, mean_s: float, cv: float, rho: float) -> np.ndarray:
    """``n`` cycle durations (s): log-normal AR(1) around ``mean_s`` with coefficient of variation ``cv``."""
    sigma = np.sqrt(np.log1p(cv * cv))
    return mean_s * np.exp(ar1(rng=rng, n=n, sd=sigma, rho=rho) - 0.5 * sigma * sigma)


class Phase:
    """Φ(t) through knots (``knot_t``, ``knot_phi``); flat (Φ̇ = 0) outside the knots."""

    def __init__(self, knot_t: np.ndarray, knot_phi: np.ndarray):
        knot_t = np.asarray(knot_t, dtype=np.float64)
        knot_phi = np.asarray(knot_phi, dtype=np.float64)
        if np.any(np.diff(knot_t) <= 0):
            raise ValueError("phase knots must have strictly increasing times")
        if np.any(np.diff(knot_phi) < 0):
            raise ValueError("phase knots must be non-decreasing")
        self.knot_t, self.knot_phi = knot_t, knot_phi
        self._p = PchipInterpolator(knot_t, knot_phi, extrapolate=False)
        self._dp = self._p.derivative(1)

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Φ, Φ̇) at times ``t`` (s); clamped to the end knots outside them."""
        t = np.asarray(t, dtype=np.float64)
        tc = np.clip(t, self.knot_t[0], self.knot_t[-1])
        phi = self._p(tc)
        dphi = np.where((t >= self.knot_t[0]) & (t <= self.knot_t[-1]), self._dp(tc), 0.0)
        return phi, dphi

    def crossing_times(self, levels: np.ndarray) -> np.ndarray:
        """Times at which Φ reaches each of ``levels`` (must lie within the knots' range)."""
        levels = np.asarray(levels, dtype=np.float64)
        out = np.empty(levels.shape)
        # exact at knots; elsewhere bisection on the monotone interpolant (vectorized)
        lo = np.interp(levels, self.knot_phi, self.knot_t, left=np.nan, right=np.nan)
        idx = np.searchsorted(self.knot_phi, levels, side="right") - 1
        idx = np.clip(idx, 0, self.knot_t.size - 2)
        a, b = self.knot_t[idx], self.knot_t[idx + 1]
        for _ in range(60):
            mid = 0.5 * (a + b)
            below = self._p(mid) < levels
            a = np.where(below, mid, a)
            b = np.where(below, b, mid)
        out[:] = 0.5 * (a + b)
        exact = np.isin(levels, self.knot_phi)
        if np.any(exact):
            # the first knot carrying that phase value
            first = np.searchsorted(self.knot_phi, levels[exact], side="left")
            out[exact] = self.knot_t[first]
        out[np.isnan(lo)] = np.nan
        return out


def smooth_process(*, knots_phi: np.ndarray, values: np.ndarray):
    """C² cubic spline of per-cycle values placed at phases ``knots_phi``; returns f with f(Φ) → (v, dv/dΦ)."""
    spline = CubicSpline(knots_phi, values, bc_type="natural", extrapolate=True)
    d = spline.derivative(1)
    lo, hi = knots_phi[0], knots_phi[-1]

    def f(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.clip(phi, lo, hi)
        inside = (phi >= lo) & (phi <= hi)
        return spline(p), np.where(inside, d(p), 0.0)

    return f
