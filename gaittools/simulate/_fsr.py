"""Heel force-sensitive resistor: raw 12-bit ADC counts of a noisy, saturating loading curve.

The heel is loaded over intervals [on, off): from a heel strike (or from the start of quiet
standing) to heel-off. Within an interval the normalized load is

    L(t) = level(t) · (1 − e^{−(t−on)/τ_rise}) · ½ (1 + tanh((off − t)/τ_fall))

(no rise term for standing intervals), and the ADC reads

    counts = baseline + A · (4095 − baseline) · (1 − e^{−gain·L}) + noise,   rounded, clipped to [0, 4095]

with the divider's asymptote A ≥ 1 above full scale, so a strong heel rails at 4095 (the ADC
saturates) and a weak (paretic) heel loads to well above baseline but far from full scale. Between intervals the reading is the baseline plus noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaittools.simulate._profile import von_mises_bump

ADC_MAX: int = 4095


@dataclass(frozen=True)
class FsrModel:
    baseline: float
    gain: float
    noise_sd: float
    rise_s: float
    fall_s: float
    asymptote: float = 1.15


def loading_mask(*, t: np.ndarray, on_s: np.ndarray, off_s: np.ndarray, rises: np.ndarray, rise_s: float,
                 fall_s: float) -> np.ndarray:
    """Contact mask in [0, 1] for loaded intervals [on_k, off_k) (``rises[k]``: the interval starts at a strike)."""
    on_s, off_s = np.asarray(on_s, float), np.asarray(off_s, float)
    k = np.searchsorted(on_s, t, side="right") - 1
    valid = k >= 0
    kk = np.clip(k, 0, None)
    since = t - on_s[kk]
    rise = np.where(rises[kk], 1.0 - np.exp(-np.clip(since, 0, None) / rise_s), 1.0)
    fall = 0.5 * (1.0 + np.tanh(np.clip((off_s[kk] - t) / fall_s, -50, 50)))
    return np.where(valid, rise * fall, 0.0)


def stance_level(*, tau: np.ndarray, peak: float) -> np.ndarray:
    """Normalized heel load over stance phase τ: loading-response peak near 8 %, then ~0.9."""
    return 0.9 + peak * von_mises_bump(tau=tau, center=0.08, kappa=25.0)


def counts(*, rng: np.random.Generator, load: np.ndarray, model: FsrModel) -> np.ndarray:
    """ADC counts (int16) of a normalized load."""
    span = model.asymptote * (ADC_MAX - model.baseline)
    v = model.baseline + span * (1.0 - np.exp(-model.gain * np.clip(load, 0, None)))
    v = v + model.noise_sd * rng.standard_normal(v.shape)
    return np.clip(np.round(v), 0, ADC_MAX).astype(np.int16)
