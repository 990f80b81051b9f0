"""Periodic joint/segment angle profiles over the gait cycle: Fourier fits and their derivatives.

Pure numerics, no randomness. A profile is a real Fourier series in the gait phase τ (cycles),

    P(τ) = a0 + Σ_{k=1..K} a_k cos 2πkτ + b_k sin 2πkτ        (degrees)

stored as ``coefs = [a0, a1, b1, a2, b2, …]``. The healthy thigh pitch is fitted to the real
GaitPrint excerpt's table of right-thigh means per 2 % of the cycle (``THIGH_PITCH_COEFS``, the
grand mean of the young, middle-aged and older participant); the knee flexion and ankle
dorsiflexion profiles used for the distractor segments (shank, foot) are fitted to cycle averages
of the excerpt's time series. The embedded coefficients are re-derived from the excerpt by
:func:`fit_reference_profiles` (a test checks they agree when the excerpt is present).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

THIGH_PITCH_HARMONICS: int = 6
"""Harmonics of the thigh-pitch fit (max. residual 0.31 deg on the 2 % table)."""
JOINT_HARMONICS: int = 6

# Fitted by fit_reference_profiles(../shared/data/gaitprint-excerpt); degrees, τ in cycles, τ=0 at
# heel strike of the same leg. Flexion positive.
THIGH_PITCH_COEFS: np.ndarray = np.array([
    8.0436, 21.9091, -5.3554, -4.6423, -0.9607, 0.7666, 0.9843, -0.3345, -0.1961, 0.2069,
    0.2007, 0.1578, -0.2259,
])
"""Right-thigh pitch (deg, + flexion), grand mean of the excerpt's three participants."""
KNEE_FLEXION_COEFS: np.ndarray = np.array([
    18.9840, -2.3978, -23.6416, -15.8685, 7.7797, 0.8026, 3.9582, -0.7931, 0.8174, 0.4902,
    0.9374, 0.4683, -0.1285,
])
"""Knee flexion (deg), mean over the excerpt's participants and sides; shank pitch = thigh − knee."""
ANKLE_DORSIFLEXION_COEFS: np.ndarray = np.array([
    -2.1322, -2.6086, 4.8245, 3.3151, -5.6335, -2.2738, -0.0629, 2.1028, -0.2362, 0.0351,
    -0.9948, 0.4321, 0.1712,
])
"""Ankle dorsiflexion (deg); foot pitch = shank pitch + ankle dorsiflexion (approximately)."""


def n_harmonics(coefs: np.ndarray) -> int:
    """Number of harmonics K of a coefficient vector of length 2K+1."""
    c = np.asarray(coefs)
    if c.ndim != 1 or c.size % 2 != 1:
        raise ValueError(f"Fourier coefficients must be a 1-D vector of length 2K+1, got shape {c.shape}")
    return (c.size - 1) // 2


def _design(*, tau: np.ndarray, k_max: int) -> np.ndarray:
    """Design matrix [1, cos 2πτ, sin 2πτ, …, cos 2πKτ, sin 2πKτ] (n × 2K+1)."""
    t = np.asarray(tau, dtype=np.float64)
    k = np.arange(1, k_max + 1)
    ang = 2.0 * np.pi * t[:, None] * k[None, :]
    out = np.empty((t.size, 2 * k_max + 1))
    out[:, 0] = 1.0
    out[:, 1::2] = np.cos(ang)
    out[:, 2::2] = np.sin(ang)
    return out


def fit_fourier(*, tau: np.ndarray, values: np.ndarray, k_max: int) -> np.ndarray:
    """Least-squares Fourier coefficients of ``values`` sampled at phases ``tau`` (cycles)."""
    tau = np.asarray(tau, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if tau.shape != values.shape or tau.ndim != 1:
        raise ValueError(f"tau and values must be 1-D of equal length, got {tau.shape} and {values.shape}")
    if tau.size < 2 * k_max + 1:
        raise ValueError(f"{tau.size} samples cannot determine {k_max} harmonics")
    coefs, *_ = np.linalg.lstsq(_design(tau=tau, k_max=k_max), values, rcond=None)
    return coefs


def fourier_eval(*, coefs: np.ndarray, tau: np.ndarray, deriv: int = 0) -> np.ndarray:
    """Evaluate a Fourier profile (deriv=0) or its derivative d^n P / dτ^n (deg per cycle^n).

    ``coefs`` may be (2K+1,) for one profile or (n, 2K+1) for one profile per sample.
    """
    c = np.asarray(coefs, dtype=np.float64)
    k_max = (c.shape[-1] - 1) // 2
    t = np.asarray(tau, dtype=np.float64)
    k = np.arange(1, k_max + 1)
    w = 2.0 * np.pi * k
    ang = t[..., None] * w
    cos, sin = np.cos(ang), np.sin(ang)
    a, b = c[..., 1::2], c[..., 2::2]
    if deriv == 0:
        return c[..., 0] + np.sum(a * cos + b * sin, axis=-1)
    if deriv == 1:
        return np.sum(w * (-a * sin + b * cos), axis=-1)
    if deriv == 2:
        return np.sum(w**2 * (-a * cos - b * sin), axis=-1)
    raise ValueError(f"deriv must be 0, 1 or 2, got {deriv}")


def cycle_average(*, time_s: np.ndarray, signal: np.ndarray, hs_times_s: np.ndarray,
                  pct_step: float = 2.0) -> np.ndarray:
    """Mean of ``signal`` at 0, step, …, 100 % of every complete cycle (cycles × points → points).

    Each cycle [hs_k, hs_{k+1}] is interpolated linearly at the percentages, then averaged over
    cycles — the construction of the excerpt's ``thigh_pitch_by_gait_cycle_2pct.csv``.
    """
    hs = np.asarray(hs_times_s, dtype=np.float64)
    if hs.size < 2:
        raise ValueError("cycle_average needs at least two heel strikes")
    pct = np.arange(0.0, 100.0 + 1e-9, pct_step) / 100.0
    grid = hs[:-1, None] + pct[None, :] * np.diff(hs)[:, None]
    return np.interp(grid.ravel(), time_s, signal).reshape(grid.shape).mean(axis=0)


def heel_strikes_from_contact(*, time_s: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """Times of 0 → non-zero transitions of an MR3 contact column (s)."""
    c = np.asarray(contact) > 0
    idx = np.flatnonzero(c[1:] & ~c[:-1]) + 1
    return np.asarray(time_s)[idx]


def read_thigh_table_grand_mean(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(pct, grand mean deg) of the ``*_rt_thigh_mean`` columns of the excerpt's 2 % table."""
    import pandas as pd

    table = pd.read_csv(path)
    cols = [c for c in table.columns if c.endswith("_rt_thigh_mean")]
    if "pct_gait_cycle" not in table.columns or not cols:
        raise ValueError(f"{path}: expected pct_gait_cycle and *_rt_thigh_mean columns, found {list(table.columns)}")
    return table["pct_gait_cycle"].to_numpy(float), table[cols].to_numpy(float).mean(axis=1)


def read_thigh_table_participants(path: str | Path) -> dict[str, np.ndarray]:
    """Per-participant right-thigh mean curves of the excerpt's 2 % table (deg)."""
    import pandas as pd

    table = pd.read_csv(path)
    return {c.removesuffix("_rt_thigh_mean"): table[c].to_numpy(float)
            for c in table.columns if c.endswith("_rt_thigh_mean")}


def fit_reference_profiles(excerpt_dir: str | Path) -> dict[str, np.ndarray]:
    """Re-derive the embedded profiles from the real excerpt (thigh table + time series)."""
    import pandas as pd

    d = Path(excerpt_dir)
    pct, thigh = read_thigh_table_grand_mean(d / "thigh_pitch_by_gait_cycle_2pct.csv")
    keep = pct < 100.0  # 100 % duplicates 0 %
    out = {"thigh_pitch": fit_fourier(tau=pct[keep] / 100.0, values=thigh[keep], k_max=THIGH_PITCH_HARMONICS)}
    curves: dict[str, list[np.ndarray]] = {"knee_flexion": [], "ankle_dorsiflexion": []}
    for f in sorted(d.glob("healthy_*.csv")):
        frame = pd.read_csv(f)
        t = frame["time"].to_numpy(float)
        for side in ("rt", "lt"):
            hs = heel_strikes_from_contact(time_s=t, contact=frame[f"contact_{side}"].to_numpy())
            for name in curves:
                curves[name].append(cycle_average(time_s=t, signal=frame[f"{name}_{side}_deg"].to_numpy(float),
                                                  hs_times_s=hs))
    grid = np.arange(0.0, 100.0 + 1e-9, 2.0)[:-1] / 100.0
    for name, cs in curves.items():
        mean = np.mean(cs, axis=0)[:-1]
        out[name] = fit_fourier(tau=grid, values=mean, k_max=JOINT_HARMONICS)
    return out


def von_mises_bump(*, tau: np.ndarray, center: float, kappa: float) -> np.ndarray:
    """Periodic bump exp(κ(cos 2π(τ−c) − 1)): 1 at τ = c, smooth and periodic in τ."""
    return np.exp(kappa * (np.cos(2.0 * np.pi * (np.asarray(tau) - center)) - 1.0))


def von_mises_bump_dtau(*, tau: np.ndarray, center: float, kappa: float) -> np.ndarray:
    """d/dτ of :func:`von_mises_bump` (per cycle)."""
    x = 2.0 * np.pi * (np.asarray(tau) - center)
    return von_mises_bump(tau=tau, center=center, kappa=kappa) * (-kappa * 2.0 * np.pi * np.sin(x))


def shift_coefs(coefs: np.ndarray, delta: float) -> np.ndarray:
    """Coefficients of τ ↦ P(τ + δ) (δ in cycles): each harmonic's phase rotated by 2πkδ."""
    c = np.array(coefs, dtype=np.float64)
    k = np.arange(1, n_harmonics(c) + 1)
    a, b = c[1::2].copy(), c[2::2].copy()
    ang = 2.0 * np.pi * k * delta
    c[1::2] = a * np.cos(ang) + b * np.sin(ang)
    c[2::2] = b * np.cos(ang) - a * np.sin(ang)
    return c


def perturb_coefs(*, rng: np.random.Generator, coefs: np.ndarray, sd_deg: float) -> np.ndarray:
    """Random shape change: N(0, sd/k) added to the cosine and sine terms of harmonic k (deg)."""
    c = np.array(coefs, dtype=np.float64)
    k = np.arange(1, n_harmonics(c) + 1)
    c[1::2] += rng.normal(0.0, 1.0, k.size) * sd_deg / k
    c[2::2] += rng.normal(0.0, 1.0, k.size) * sd_deg / k
    return c


def sinusoid_coefs(*, mean: float, amplitude: float, peak_at: float, second: float = 0.0,
                   second_peak_at: float = 0.0, k_max: int = 2) -> np.ndarray:
    """Coefficients of mean + A cos 2π(τ − peak) + A₂ cos 4π(τ − peak₂) (deg)."""
    c = np.zeros(2 * k_max + 1)
    c[0] = mean
    c[1], c[2] = amplitude * np.cos(2 * np.pi * peak_at), amplitude * np.sin(2 * np.pi * peak_at)
    if k_max >= 2:
        c[3], c[4] = second * np.cos(4 * np.pi * second_peak_at), second * np.sin(4 * np.pi * second_peak_at)
    return c
