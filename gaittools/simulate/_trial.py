"""One walking trial: phase → hip trajectory, heading and thigh kinematics → true IMU signals.

Everything here is the truth in the canonical frame of each thigh (before mounting, wobble,
noise and bias, which :mod:`gaittools.simulate._sensor` adds). Units: s, m, rad, m/s², rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaittools.simulate import _kinematics as kin
from gaittools.simulate._pattern import LegPattern, Process, leg_angles
from gaittools.simulate._profile import von_mises_bump
from gaittools.simulate._timing import Phase
from gaittools.simulate._track import Path


@dataclass(frozen=True)
class HipMotion:
    """Pelvis/hip trajectory parameters (m, cycles)."""

    hip_height_m: float
    hip_half_width_m: float
    bounce_m: float
    """Amplitude of the vertical oscillation, twice per cycle (lowest at the heel strikes)."""
    sway_m: float
    """Amplitude of the lateral oscillation, once per cycle (toward the stance leg)."""
    speed_fluctuation: float
    """Relative forward-speed oscillation, twice per cycle (slowest at mid-stance)."""
    hike_m: float = 0.0
    """Extra elevation of the instrumented-side hip in its swing (hip hiking)."""


def cumulative_trapezoid(y: np.ndarray, dt: float) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * dt)])


@dataclass
class Trajectory:
    t: np.ndarray
    phi: np.ndarray
    phi_dot: np.ndarray
    arc_m: np.ndarray
    psi: np.ndarray
    psi_rate: np.ndarray
    center_w: np.ndarray
    envelope: np.ndarray


def trajectory(*, t: np.ndarray, phase: Phase, path: Path, hip: HipMotion, stride: Process,
               envelope: Process | None, start_arc_m: float = 0.0) -> Trajectory:
    """Pelvis-centre trajectory in the world frame along ``path``.

    Forward speed v = L(Φ) Φ̇ (1 + f_v e cos 4πΦ) with stride length L (m); the arc length is its
    integral; heading and its rate follow the path (ψ̇ = κ v).
    """
    dt = float(t[1] - t[0])
    phi, phi_dot = phase(t)
    e = np.ones_like(phi) if envelope is None else envelope(phi)[0]
    length, _ = stride(phi)
    v = length * phi_dot * (1.0 + hip.speed_fluctuation * e * np.cos(4.0 * np.pi * phi))
    arc = start_arc_m + cumulative_trapezoid(v, dt)
    at = path.at(arc)
    sway = -hip.sway_m * e * np.sin(2.0 * np.pi * phi)  # right (−normal) in right stance
    z = hip.hip_height_m - hip.bounce_m * e * np.cos(4.0 * np.pi * phi)
    center = np.stack([at["x"] + at["nx"] * sway, at["y"] + at["ny"] * sway, z], axis=-1)
    return Trajectory(t=t, phi=phi, phi_dot=phi_dot, arc_m=arc, psi=at["psi"], psi_rate=at["kappa"] * v,
                      center_w=center, envelope=e)


def hip_position(tr: Trajectory, *, hip: HipMotion, left: bool, phi_leg: np.ndarray | None = None) -> np.ndarray:
    """World position of one hip joint (m): pelvis centre ± half width along the left normal."""
    sign = 1.0 if left else -1.0
    nx, ny = -np.sin(tr.psi), np.cos(tr.psi)
    p = tr.center_w.copy()
    p[:, 0] += sign * hip.hip_half_width_m * nx
    p[:, 1] += sign * hip.hip_half_width_m * ny
    if hip.hike_m and phi_leg is not None:
        p[:, 2] += hip.hike_m * tr.envelope * von_mises_bump(tau=phi_leg, center=0.8, kappa=4.0)
    return p


@dataclass
class ThighTruth:
    """True thigh kinematics and the ideal IMU signals in the canonical frame of the thigh."""

    r_wc: np.ndarray
    omega_w: np.ndarray
    pitch: np.ndarray
    pitch_rate: np.ndarray
    f_c: np.ndarray
    omega_c: np.ndarray
    p_sensor_w: np.ndarray
    p_hip_w: np.ndarray


def thigh_truth(tr: Trajectory, *, pattern: LegPattern, phi_leg: np.ndarray, scale: Process, offset: Process,
                envelope: Process | None, hip: HipMotion, left: bool, sensor_c: np.ndarray,
                phi_dot_leg: np.ndarray | None = None) -> ThighTruth:
    """Rigid-body thigh: orientation, angular velocity and specific force at the sensor (m/s², rad/s).

    ``phi_dot_leg`` is the rate of ``phi_leg`` (1/s) when the leg's phase is not ``tr.phi`` plus a
    constant (the stroke cohort's kinematic phase); None: ``tr.phi_dot``.
    """
    dt = float(tr.t[1] - tr.t[0])
    rate = tr.phi_dot if phi_dot_leg is None else phi_dot_leg
    ang = leg_angles(pattern, phi=phi_leg, phi_dot=rate, scale=scale, offset=offset, envelope=envelope)
    r_wc, w_w = kin.thigh_orientation(pitch=ang["pitch"], abd=ang["abd"], rot=ang["rot"], psi=tr.psi,
                                      pitch_rate=ang["pitch_rate"], abd_rate=ang["abd_rate"],
                                      rot_rate=ang["rot_rate"], psi_rate=tr.psi_rate, left=left)
    p_hip = hip_position(tr, hip=hip, left=left, phi_leg=phi_leg)
    a_hip = np.gradient(np.gradient(p_hip, dt, axis=0), dt, axis=0)
    alpha = np.gradient(w_w, dt, axis=0)
    f_c = kin.specific_force_rigid(r_wc=r_wc, omega_w=w_w, alpha_w=alpha, a_hip_w=a_hip, r_c=sensor_c)
    return ThighTruth(r_wc=r_wc, omega_w=w_w, pitch=ang["pitch"], pitch_rate=ang["pitch_rate"], f_c=f_c,
                      omega_c=kin.body_rates(r_wc=r_wc, omega_w=w_w),
                      p_sensor_w=kin.sensor_position(r_wc=r_wc, p_hip_w=p_hip, r_c=sensor_c), p_hip_w=p_hip)
