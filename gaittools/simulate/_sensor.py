"""From the true thigh kinematics to a device's readout: impacts, strap wobble, mounting, errors.

- Heel-strike transient: a damped oscillation of the specific force after each heel strike of the
  same leg (the shock that travels up the leg), mostly along the thigh axis.
- Strap wobble: a small rotation w(t) of the sensor relative to the segment (soft tissue and
  strap): damped oscillations kicked at each heel strike plus narrow-band noise. The sensor then
  reads f_S = R_sc W(t)ᵀ f_C and ω_S = R_sc W(t)ᵀ (ω_C + ẇ) (small-angle relative rate), so the
  gyroscope is never planar.
- Mounting: ``R_sc`` (rows = sensor axes in canonical coordinates), fixed per participant and
  device.
- Errors: constant bias per channel (uniform within ± the bound) and white noise; the device pitch
  is the true pitch + a constant offset + a slow drift (sum of slow sinusoids) + white noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, sosfilt

from gaittools.conventions import DEG_TO_RAD, MG_TO_M_S2
from gaittools.simulate import _kinematics as kin


@dataclass(frozen=True)
class ImuErrors:
    """Error model of one device type, in device units (mG, deg/s, deg)."""

    acc_noise_mg: float
    acc_bias_mg: float
    gyro_noise_dps: float
    gyro_bias_dps: float
    pitch_noise_deg: float
    pitch_offset_deg: float
    pitch_drift_deg: float


@dataclass(frozen=True)
class Artifacts:
    """Impact and wobble model (g, Hz, s, deg)."""

    impact_g: tuple[float, float]
    impact_freq_hz: float
    impact_decay_s: float
    wobble_kick_deg: tuple[float, float]
    wobble_freq_hz: float
    wobble_decay_s: float
    wobble_noise_deg: float


def heel_strike_impact(*, rng: np.random.Generator, t: np.ndarray, hs_s: np.ndarray, art: Artifacts) -> np.ndarray:
    """Specific-force transient (m/s², canonical frame (n, 3)) after each heel strike."""
    amp = rng.uniform(*art.impact_g, size=hs_s.size) * 9.80665
    direction = np.array([0.85, 0.15, -0.5])
    direction = direction / np.linalg.norm(direction)
    per_event = amp[:, None] * (direction + 0.15 * rng.standard_normal((hs_s.size, 3)))
    return kin.damped_transients(t=t, events_s=hs_s, amplitudes=per_event, freq_hz=art.impact_freq_hz,
                                 decay_s=art.impact_decay_s)


def wobble(*, rng: np.random.Generator, t: np.ndarray, hs_s: np.ndarray, art: Artifacts,
           activity: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(w, ẇ): rotation vector (rad) of the sensor relative to the segment and its rate (rad/s).

    The narrow-band part is scaled by ``activity`` (0 standing … 1 walking; default 1).
    """
    dt = float(t[1] - t[0])
    kicks = rng.uniform(*art.wobble_kick_deg, size=hs_s.size)[:, None] * rng.standard_normal((hs_s.size, 3))
    kicks *= DEG_TO_RAD / np.sqrt(3.0)
    w = kin.damped_transients(t=t, events_s=hs_s, amplitudes=kicks, freq_hz=art.wobble_freq_hz,
                              decay_s=art.wobble_decay_s)
    if art.wobble_noise_deg > 0:
        fs = 1.0 / dt
        lo, hi = 0.6 * art.wobble_freq_hz, min(1.4 * art.wobble_freq_hz, 0.45 * fs)
        sos = butter(2, [lo, hi], btype="bandpass", fs=fs, output="sos")
        pad = int(fs)  # let the filter settle
        noise = sosfilt(sos, rng.standard_normal((t.size + pad, 3)), axis=0)[pad:]
        noise *= art.wobble_noise_deg * DEG_TO_RAD / max(noise.std(), 1e-12)
        if activity is not None:
            noise *= np.asarray(activity)[:, None]
        w = w + noise
    return w, np.gradient(w, dt, axis=0)


def slow_drift(*, rng: np.random.Generator, t: np.ndarray, amplitude: float) -> np.ndarray:
    """A slow, smooth drift: three sinusoids of 20–90 s period with random phases, RMS ≈ ``amplitude``."""
    periods = rng.uniform(20.0, 90.0, size=3)
    phases = rng.uniform(0, 2 * np.pi, size=3)
    return amplitude * np.sqrt(2.0 / 3.0) * np.sin(2 * np.pi * t[:, None] / periods + phases).sum(axis=1)


@dataclass
class Readout:
    acc_m_s2: np.ndarray
    gyr_rad_s: np.ndarray
    pitch_rad: np.ndarray


def readout(*, rng: np.random.Generator, t: np.ndarray, f_c: np.ndarray, omega_c: np.ndarray, pitch: np.ndarray,
            hs_s: np.ndarray, r_sc: np.ndarray, errors: ImuErrors, art: Artifacts | None,
            bias: dict[str, np.ndarray] | None = None, activity: np.ndarray | None = None) -> Readout:
    """The device's accelerometer (m/s²), gyroscope (rad/s) and pitch (rad), in its own frame.

    ``bias`` (acc m/s², gyr rad/s, pitch rad) is drawn from ``rng`` unless given (a device keeps its
    biases across the trials of a session).
    """
    n = t.size
    f = f_c.copy()
    om = omega_c.copy()
    if art is not None and hs_s.size:
        f += heel_strike_impact(rng=rng, t=t, hs_s=hs_s, art=art)
        w, wdot = wobble(rng=rng, t=t, hs_s=hs_s, art=art, activity=activity)
        wt = np.transpose(kin.rotvec_to_matrix(w), (0, 2, 1))
        f = np.einsum("nij,nj->ni", wt, f)
        om = np.einsum("nij,nj->ni", wt, om + wdot)
    if bias is None:
        bias = draw_bias(rng=rng, errors=errors)
    acc = f @ r_sc.T + bias["acc"] + errors.acc_noise_mg * MG_TO_M_S2 * rng.standard_normal((n, 3))
    gyr = om @ r_sc.T + bias["gyr"] + errors.gyro_noise_dps * DEG_TO_RAD * rng.standard_normal((n, 3))
    p = (pitch + bias["pitch"] + DEG_TO_RAD * slow_drift(rng=rng, t=t, amplitude=errors.pitch_drift_deg)
         + errors.pitch_noise_deg * DEG_TO_RAD * rng.standard_normal(n))
    return Readout(acc_m_s2=acc, gyr_rad_s=gyr, pitch_rad=p)


def draw_bias(*, rng: np.random.Generator, errors: ImuErrors) -> dict[str, np.ndarray]:
    """Constant per-channel biases: uniform within ± the bounds (acc m/s², gyr rad/s, pitch rad)."""
    return {
        "acc": rng.uniform(-1, 1, 3) * errors.acc_bias_mg * MG_TO_M_S2,
        "gyr": rng.uniform(-1, 1, 3) * errors.gyro_bias_dps * DEG_TO_RAD,
        "pitch": rng.normal(0.0, errors.pitch_offset_deg) * DEG_TO_RAD,
    }
