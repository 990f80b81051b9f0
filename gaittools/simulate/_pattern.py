"""The angle pattern of one thigh over the gait cycle: pitch, ab/adduction, internal rotation.

Pitch (deg) at phase Φ (cycles), for a leg with pattern P and per-cycle processes s(Φ), o(Φ):

    u      = w(Φ) = Φ − β/(2π) · sin 2π(Φ − τ_w)             timing warp (β = 0: none; |β| < 1)
    base   = c + G(Φ) · (F(u) − c)                             F: the leg's Fourier profile, c its mean
    G(Φ)   = 1 − r_ext · b(Φ; 0.5) − r_flex · b(Φ; 0.85)       reduced terminal-stance extension and
                                                                swing flexion (b: von Mises bumps)
    cyc    = c + o(Φ) + s(Φ) · (base − c)                      per-cycle range and offset
    pitch  = θ_stand + e(Φ) · (cyc − θ_stand)                  e: walking envelope (gait start/stop)

Ab/adduction α = e(Φ) · (A(Φ) + circ · b(Φ; 0.8)) (+ abduction, circumduction in swing) and
internal rotation ρ = e(Φ) · Rot(Φ), with A, Rot small Fourier profiles. Every quantity comes with
its exact time derivative (chain rule through Φ̇), so the gyroscope is the derivative of the pitch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gaittools.conventions import DEG_TO_RAD
from gaittools.simulate._profile import fourier_eval, von_mises_bump, von_mises_bump_dtau

Process = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""f(Φ) → (value, d value / dΦ)."""

EXTENSION_CENTER: float = 0.50
FLEXION_CENTER: float = 0.85
CIRCUMDUCTION_CENTER: float = 0.80


@dataclass(frozen=True)
class LegPattern:
    """Angle pattern of one leg (degrees; phases in cycles)."""

    pitch_coefs: np.ndarray
    abd_coefs: np.ndarray
    rot_coefs: np.ndarray
    stand_pitch_deg: float = 0.0
    ext_reduction: float = 0.0
    flex_reduction: float = 0.0
    bump_kappa: float = 6.0
    warp_beta: float = 0.0
    warp_center: float = 0.25
    circumduction_deg: float = 0.0
    circumduction_kappa: float = 4.0


def constant(value: float) -> Process:
    def f(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full(np.shape(phi), float(value)), np.zeros(np.shape(phi))

    return f


def smoothstep(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quintic smoothstep on [0, 1] (C²) and its derivative."""
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u), 30 * u * u * (1 - u) ** 2


def walking_envelope(*, phi_start: float, ramp_in: float, phi_stop: float, ramp_out: float) -> Process:
    """e(Φ): 0 before ``phi_start``, rising to 1 over ``ramp_in`` cycles, falling to 0 at ``phi_stop``."""
    def f(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, da = smoothstep((phi - phi_start) / ramp_in)
        b, db = smoothstep((phi_stop - phi) / ramp_out)
        return a * b, da / ramp_in * b - a * db / ramp_out

    return f


def _warp(p: LegPattern, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = 2.0 * np.pi * (phi - p.warp_center)
    return phi - p.warp_beta / (2.0 * np.pi) * np.sin(x), 1.0 - p.warp_beta * np.cos(x)


def base_pitch(p: LegPattern, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(base, d base/dΦ) in deg and deg/cycle — the pattern before per-cycle processes."""
    c = float(p.pitch_coefs[0])
    u, du = _warp(p, phi)
    f = fourier_eval(coefs=p.pitch_coefs, tau=u) - c
    df = fourier_eval(coefs=p.pitch_coefs, tau=u, deriv=1) * du
    g = 1.0 - p.ext_reduction * von_mises_bump(tau=phi, center=EXTENSION_CENTER, kappa=p.bump_kappa) \
        - p.flex_reduction * von_mises_bump(tau=phi, center=FLEXION_CENTER, kappa=p.bump_kappa)
    dg = -p.ext_reduction * von_mises_bump_dtau(tau=phi, center=EXTENSION_CENTER, kappa=p.bump_kappa) \
        - p.flex_reduction * von_mises_bump_dtau(tau=phi, center=FLEXION_CENTER, kappa=p.bump_kappa)
    return c + g * f, dg * f + g * df


def leg_angles(p: LegPattern, *, phi: np.ndarray, phi_dot: np.ndarray, scale: Process, offset: Process,
               envelope: Process | None = None) -> dict[str, np.ndarray]:
    """Pitch, abduction, rotation (rad) and their rates (rad/s) at phases ``phi`` with rates ``phi_dot`` (1/s)."""
    phi = np.asarray(phi, dtype=np.float64)
    c = float(p.pitch_coefs[0])
    base, dbase = base_pitch(p, phi)
    s, ds = scale(phi)
    o, do = offset(phi)
    cyc = c + o + s * (base - c)
    dcyc = do + ds * (base - c) + s * dbase
    if envelope is None:
        e, de = np.ones_like(phi), np.zeros_like(phi)
    else:
        e, de = envelope(phi)
    th0 = p.stand_pitch_deg
    pitch = th0 + e * (cyc - th0)
    dpitch = de * (cyc - th0) + e * dcyc
    abd0 = fourier_eval(coefs=p.abd_coefs, tau=phi) + p.circumduction_deg * von_mises_bump(
        tau=phi, center=CIRCUMDUCTION_CENTER, kappa=p.circumduction_kappa)
    dabd0 = fourier_eval(coefs=p.abd_coefs, tau=phi, deriv=1) + p.circumduction_deg * von_mises_bump_dtau(
        tau=phi, center=CIRCUMDUCTION_CENTER, kappa=p.circumduction_kappa)
    rot0 = fourier_eval(coefs=p.rot_coefs, tau=phi)
    drot0 = fourier_eval(coefs=p.rot_coefs, tau=phi, deriv=1)
    k = DEG_TO_RAD
    return {
        "pitch": k * pitch, "pitch_rate": k * dpitch * phi_dot,
        "abd": k * e * abd0, "abd_rate": k * (de * abd0 + e * dabd0) * phi_dot,
        "rot": k * e * rot0, "rot_rate": k * (de * rot0 + e * drot0) * phi_dot,
    }
