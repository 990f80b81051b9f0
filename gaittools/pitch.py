"""A trustworthy sagittal thigh angle.

Real thigh IMUs often log an unusable pitch: one public recording sits in gimbal lock and its
pitch output is uncorrelated with the integrated gyro. This module checks a logged pitch against
the sagittal angular velocity and, where the pitch is absent or fails the check, computes it
causally from acceleration and angular velocity with a complementary filter.

All signals are in the canonical thigh frame of :mod:`gaittools.conventions` (x superior,
y right = flexion axis, z anterior), i.e. *after* the functional alignment. In that frame a
sensor at rest with the thigh flexed by θ reads specific force g·(cos θ, 0, sin θ), so the
accelerometer's tilt estimate is ``atan2(acc_z, acc_x)`` and ``d(pitch)/dt = gyr_y``.

The consistency check
---------------------
``pitch_consistency`` correlates the pitch's time derivative (a backward difference, in rad/s)
with ``gyr_y`` over a walking trial. A working pitch output and a working gyro describe the same
rotation, so the correlation is close to 1 (the simulated device: > 0.95); a gimbal-locked or
wrongly-signed pitch falls far below. The pass threshold ``min_correlation`` (default 0.8) sits
between the two; the derivative is compared rather than the angle, so a constant bias of the
pitch output (mounting tilt) does not fail the check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from gaittools.conventions import SAMPLE_PERIOD_S

DEFAULT_TIME_CONSTANT_S = 1.0
"""Complementary-filter crossover: the gyro is trusted below, the accelerometer above ~1 s."""
DEFAULT_MIN_CORRELATION = 0.8


def _alpha(time_constant_s: float, dt_s: float) -> float:
    if not time_constant_s > 0:
        raise ValueError(f"pitch: time_constant_s must be > 0, got {time_constant_s!r}")
    if not dt_s > 0:
        raise ValueError(f"pitch: dt_s must be > 0, got {dt_s!r}")
    return time_constant_s / (time_constant_s + dt_s)


def accelerometer_pitch(acc: np.ndarray) -> np.ndarray:
    """Tilt (rad) of the thigh in the sagittal plane from specific force (N, 3) in m/s²."""
    acc = np.asarray(acc, dtype=np.float64)
    if acc.ndim != 2 or acc.shape[1] != 3:
        raise ValueError(f"pitch: acc must have shape (N, 3), got {acc.shape}")
    return np.arctan2(acc[:, 2], acc[:, 0])


def complementary_pitch(
    acc: np.ndarray,
    gyr: np.ndarray,
    *,
    dt_s: float = SAMPLE_PERIOD_S,
    time_constant_s: float = DEFAULT_TIME_CONSTANT_S,
    initial_rad: float | None = None,
) -> np.ndarray:
    """Causal complementary-filter pitch (rad) from acc (N, 3) m/s² and gyr (N, 3) rad/s.

    θ_k = α (θ_{k-1} + gyr_y,k · dt) + (1 − α) atan2(acc_z,k, acc_x,k), α = τ / (τ + dt).
    Sample k depends only on samples ≤ k (a first-order recursive filter, run with ``lfilter``).
    The filter starts at ``initial_rad`` (default: the first accelerometer tilt).
    """
    gyr = np.asarray(gyr, dtype=np.float64)
    if gyr.ndim != 2 or gyr.shape[1] != 3:
        raise ValueError(f"pitch: gyr must have shape (N, 3), got {gyr.shape}")
    tilt = accelerometer_pitch(acc)
    if tilt.shape[0] != gyr.shape[0]:
        raise ValueError(f"pitch: acc has {tilt.shape[0]} samples but gyr has {gyr.shape[0]}")
    if tilt.size == 0:
        return tilt
    if not (np.all(np.isfinite(tilt)) and np.all(np.isfinite(gyr[:, 1]))):
        raise ValueError("pitch: acc and gyr must be finite (NaN or inf found)")
    a = _alpha(time_constant_s, dt_s)
    u = a * gyr[:, 1] * dt_s + (1.0 - a) * tilt
    theta0 = tilt[0] if initial_rad is None else float(initial_rad)
    out, _ = lfilter([1.0], [1.0, -a], u, zi=np.array([a * theta0]))
    return out


@dataclass
class ComplementaryPitch:
    """Streaming form of :func:`complementary_pitch`: ``step(acc3, gyr3) -> pitch (rad)``."""

    dt_s: float = SAMPLE_PERIOD_S
    time_constant_s: float = DEFAULT_TIME_CONSTANT_S

    def __post_init__(self) -> None:
        self._alpha = _alpha(self.time_constant_s, self.dt_s)
        self.theta_: float | None = None

    def step(self, acc: np.ndarray, gyr: np.ndarray) -> float:
        return self.step_values(float(acc[0]), float(acc[2]), float(gyr[1]))

    def step_values(self, acc_x: float, acc_z: float, gyr_y: float) -> float:
        """:meth:`step` on the three values the filter reads (Python floats: no array overhead)."""
        tilt = math.atan2(acc_z, acc_x)
        if self.theta_ is None:
            self.theta_ = tilt
        a = self._alpha
        self.theta_ = a * (self.theta_ + gyr_y * self.dt_s) + (1.0 - a) * tilt
        return self.theta_


@dataclass(frozen=True)
class PitchCheck:
    """Result of :func:`pitch_consistency`."""

    correlation: float
    min_correlation: float
    n_samples: int

    @property
    def passed(self) -> bool:
        return bool(np.isfinite(self.correlation) and self.correlation >= self.min_correlation)


def pitch_consistency(
    pitch_rad: np.ndarray,
    gyr_sagittal_rad_s: np.ndarray,
    *,
    dt_s: float = SAMPLE_PERIOD_S,
    min_correlation: float = DEFAULT_MIN_CORRELATION,
) -> PitchCheck:
    """Correlate d(pitch)/dt (backward difference, rad/s) with the sagittal gyro (rad/s).

    Returns a :class:`PitchCheck`; ``passed`` is False for a pitch that does not follow the
    integrated gyro (gimbal lock, a constant or frozen output, a flipped sign).
    """
    p = np.asarray(pitch_rad, dtype=np.float64)
    w = np.asarray(gyr_sagittal_rad_s, dtype=np.float64)
    if p.shape != w.shape or p.ndim != 1:
        raise ValueError(f"pitch: pitch {p.shape} and gyro {w.shape} must be equal 1-D shapes")
    if p.size < 3:
        raise ValueError(f"pitch: need at least 3 samples for the consistency check, got {p.size}")
    dp = np.diff(p) / dt_s
    ww = w[1:]
    ok = np.isfinite(dp) & np.isfinite(ww)
    dp, ww = dp[ok], ww[ok]
    if dp.size < 3 or np.std(dp) == 0 or np.std(ww) == 0:
        r = float("nan")  # a frozen pitch (or gyro) cannot be trusted
    else:
        r = float(np.corrcoef(dp, ww)[0, 1])
    return PitchCheck(correlation=r, min_correlation=min_correlation, n_samples=int(dp.size))


def trustworthy_pitch(
    acc: np.ndarray,
    gyr: np.ndarray,
    pitch_rad: np.ndarray | None,
    *,
    dt_s: float = SAMPLE_PERIOD_S,
    time_constant_s: float = DEFAULT_TIME_CONSTANT_S,
    min_correlation: float = DEFAULT_MIN_CORRELATION,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, dict]:
    """The logged pitch if it passes the check, else the complementary-filter pitch.

    ``reference`` optionally gives (pitch, gyr_sagittal) of a walking trial on which to run the
    check (e.g. the calibration trial, so the decision is made once per participant); by default
    the check runs on the given signals. Returns (pitch (rad), report dict with ``source`` =
    "logged" | "complementary", the correlation and the reason).
    """
    if pitch_rad is None:
        return (
            complementary_pitch(acc, gyr, dt_s=dt_s, time_constant_s=time_constant_s),
            {"source": "complementary", "reason": "no pitch channel in the log", "correlation": None},
        )
    ref_p, ref_w = reference if reference is not None else (pitch_rad, np.asarray(gyr)[:, 1])
    check = pitch_consistency(ref_p, ref_w, dt_s=dt_s, min_correlation=min_correlation)
    corr = None if not np.isfinite(check.correlation) else round(check.correlation, 4)
    if check.passed:
        return np.asarray(pitch_rad, dtype=np.float64), {
            "source": "logged", "reason": "passed the consistency check", "correlation": corr}
    return (
        complementary_pitch(acc, gyr, dt_s=dt_s, time_constant_s=time_constant_s),
        {"source": "complementary",
         "reason": f"logged pitch failed the consistency check (r={corr} < {min_correlation})",
         "correlation": corr},
    )
