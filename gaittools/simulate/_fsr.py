"""Heel force-sensitive resistor: raw 12-bit ADC counts of a noisy, saturating loading curve.

The heel is loaded over intervals [on, off): from a heel strike (or from the start of quiet
standing) to heel-off. Within an interval the normalized load is

    L(t) = level(t) · (1 − e^{−(t−on)/τ_rise}) · ½ (1 + tanh((off − t)/τ_fall))

(no rise term for standing intervals), and the ADC reads

    counts = baseline + A · (4095 − baseline) · (1 − e^{−gain·L}) + noise,   rounded, clipped to [0, 4095]

with the divider's asymptote A ≥ 1 above full scale, so a strong heel rails at 4095 (the ADC
saturates) and a weak (paretic) heel loads to well above baseline but far from full scale. Between intervals the reading is the baseline plus noise.

Faults of a paretic heel (drawn per strike by the stroke simulator, :mod:`._stroke`): the heel
sensor loads 5–20 ms after the true initial contact on a heel-first strike, 20–50 ms after on a
flat-foot contact (slower rise, weaker load) and 40–80 ms after on a forefoot contact (much weaker:
on a weak heel sometimes under the detector's threshold, a missed strike); a heel re-contact after
heel-off (heel drop in terminal stance) is an extra loaded interval, a doubled strike.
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


def loading_mask(*, t: np.ndarray, on_s: np.ndarray, off_s: np.ndarray, rises: np.ndarray, rise_s,
                 fall_s: float) -> np.ndarray:
    """Contact mask in [0, 1] for loaded intervals [on_k, off_k) (``rises[k]``: the interval starts at a
    strike; ``rise_s``: one rise time or one per interval)."""
    on_s, off_s = np.asarray(on_s, float), np.asarray(off_s, float)
    k = np.searchsorted(on_s, t, side="right") - 1
    valid = k >= 0
    kk = np.clip(k, 0, None)
    since = t - on_s[kk]
    tau_r = np.broadcast_to(np.asarray(rise_s, float), on_s.shape)[kk]
    rise = np.where(rises[kk], 1.0 - np.exp(-np.clip(since, 0, None) / tau_r), 1.0)
    fall = 0.5 * (1.0 + np.tanh(np.clip((off_s[kk] - t) / fall_s, -50, 50)))
    return np.where(valid, rise * fall, 0.0)


def interval_values(*, t: np.ndarray, on_s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per-sample value of the interval [on_k, on_k+1) each sample falls in (``values[0]`` before the first)."""
    k = np.clip(np.searchsorted(np.asarray(on_s, float), t, side="right") - 1, 0, None)
    return np.asarray(values, float)[k]


def stance_level(*, tau: np.ndarray, peak: float) -> np.ndarray:
    """Normalized heel load over stance phase τ: loading-response peak near 8 %, then ~0.9."""
    return 0.9 + peak * von_mises_bump(tau=tau, center=0.08, kappa=25.0)


def counts(*, rng: np.random.Generator, load: np.ndarray, model: FsrModel) -> np.ndarray:
    """ADC counts (int16) of a normalized load."""
    span = model.asymptote * (ADC_MAX - model.baseline)
    v = model.baseline + span * (1.0 - np.exp(-model.gain * np.clip(load, 0, None)))
    v = v + model.noise_sd * rng.standard_normal(v.shape)
    return np.clip(np.round(v), 0, ADC_MAX).astype(np.int16)
