"""Rigid-segment kinematics of the thigh → what an IMU strapped to it measures.

Frames (see gaittools.conventions): world W (X forward at heading 0, Y left, Z up); the canonical
thigh frame C of a leg (x superior, y toward the participant's right, z anterior). For the right
thigh y points laterally, for the left thigh medially; in both, flexion is a positive rotation
about +y, so ``gyr_y = d(pitch)/dt`` for planar motion. The left leg's motion is the mirror image
(Y → −Y) of a right-leg motion with the left leg's own angle profiles, so its frontal and
transverse rotations are mirrored.

Orientation of a thigh (columns = canonical axes in world coordinates):

    R_WC = R_Z(ψ) · M · B · R_y(θ) · R_z(−α) · R_x(ρ) · D

with heading ψ, pitch θ (+ flexion), abduction α (+ knee away from the midline), internal rotation
ρ; B = the standing canonical axes (``CANONICAL_AXES_IN_WORLD.T``); M = D = I for the right leg
and M = diag(1, −1, 1) (world mirror), D = diag(1, −1, 1) (keeps y toward the right) for the left.
With flexion outermost, the sagittal projection angle of the thigh's long axis is exactly θ.

The IMU at body offset r (in C) reads the specific force f = R_WCᵀ (a_hip + α × r + ω × (ω × r) − g)
with g = (0, 0, −9.81) m/s² (a resting sensor reads +9.81 "up") and the angular velocity
ω_C = R_WCᵀ ω_W. All angles in rad, rates in rad/s, lengths in m, time in s.
"""

from __future__ import annotations

import numpy as np

from gaittools.conventions import CANONICAL_AXES_IN_WORLD, STANDARD_GRAVITY_M_S2

GRAVITY_W: np.ndarray = np.array([0.0, 0.0, -STANDARD_GRAVITY_M_S2])
"""Gravitational acceleration in the world frame (m/s²)."""
B_STANDING: np.ndarray = CANONICAL_AXES_IN_WORLD.T.copy()
"""Columns: canonical axes in world coordinates for a standing thigh at heading 0."""
MIRROR_W: np.ndarray = np.diag([1.0, -1.0, 1.0])
"""World mirror Y → −Y: turns a right-leg motion into the left leg's."""
FLIP_Y: np.ndarray = np.diag([1.0, -1.0, 1.0])


def rot_x(a: np.ndarray) -> np.ndarray:
    """Rotations about x by angles ``a`` (rad): (n, 3, 3)."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (n, 3) (rad) → matrices (n, 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    th = np.linalg.norm(w, axis=-1)
    safe = np.where(th > 1e-12, th, 1.0)
    k = w / safe[..., None]
    kx = skew(k)
    s = np.where(th > 1e-12, np.sin(th), 0.0)[..., None, None]
    c = np.where(th > 1e-12, 1.0 - np.cos(th), 0.0)[..., None, None]
    eye = np.broadcast_to(np.eye(3), kx.shape)
    return eye + s * kx + c * (kx @ kx)


def skew(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skew` on the skew-symmetric part."""
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)


def _anatomical(*, pitch: np.ndarray, abd: np.ndarray, rot: np.ndarray) -> np.ndarray:
    return rot_y(pitch) @ rot_z(-abd) @ rot_x(rot)


def _anatomical_rates(*, pitch: np.ndarray, abd: np.ndarray, rot: np.ndarray, pitch_rate: np.ndarray,
                      abd_rate: np.ndarray, rot_rate: np.ndarray) -> np.ndarray:
    """Body angular velocity (in C, rad/s) of R_y(θ) R_z(−α) R_x(ρ) from the angle rates."""
    rx, rz = rot_x(rot), rot_z(-abd)
    ey = np.array([0.0, 1.0, 0.0])
    ez = np.array([0.0, 0.0, 1.0])
    w_pitch = np.einsum("nji,nj->ni", rx, np.einsum("nji,j->ni", rz, ey)) * pitch_rate[:, None]
    w_abd = np.einsum("nji,j->ni", rx, ez) * (-abd_rate)[:, None]
    w_rot = np.zeros_like(w_abd)
    w_rot[:, 0] = rot_rate
    return w_pitch + w_abd + w_rot


def thigh_orientation(*, pitch: np.ndarray, abd: np.ndarray, rot: np.ndarray, psi: np.ndarray,
                      pitch_rate: np.ndarray, abd_rate: np.ndarray, rot_rate: np.ndarray,
                      psi_rate: np.ndarray, left: bool) -> tuple[np.ndarray, np.ndarray]:
    """(R_WC (n,3,3), ω_W (n,3) rad/s) of a thigh from its angle and heading jets (rad, rad/s)."""
    ra = _anatomical(pitch=pitch, abd=abd, rot=rot)
    w_body = _anatomical_rates(pitch=pitch, abd=abd, rot=rot, pitch_rate=pitch_rate, abd_rate=abd_rate,
                               rot_rate=rot_rate)
    r_h = B_STANDING @ ra                      # heading frame, right-leg construction
    w_h = np.einsum("nij,nj->ni", r_h, w_body)
    if left:
        r_h = MIRROR_W @ r_h @ FLIP_Y
        w_h = -(w_h @ MIRROR_W.T)              # angular velocity is a pseudovector
    rz = rot_z(psi)
    r_wc = rz @ r_h
    w_w = np.einsum("nij,nj->ni", rz, w_h)
    w_w[:, 2] += psi_rate
    return r_wc, w_w


def body_rates(*, r_wc: np.ndarray, omega_w: np.ndarray) -> np.ndarray:
    """ω in the segment frame: R_WCᵀ ω_W (rad/s)."""
    return np.einsum("nji,nj->ni", r_wc, omega_w)


def numeric_body_rates(*, r_wc: np.ndarray, dt: float) -> np.ndarray:
    """ω in the segment frame from finite differences of the orientation: vee(Rᵀ dR/dt)."""
    d = np.gradient(r_wc, dt, axis=0)
    return vee(np.einsum("nji,njk->nik", r_wc, d))


def specific_force_rigid(*, r_wc: np.ndarray, omega_w: np.ndarray, alpha_w: np.ndarray, a_hip_w: np.ndarray,
                         r_c: np.ndarray) -> np.ndarray:
    """f_C = R_WCᵀ (a_hip + α × r + ω × (ω × r) − g), r = R_WC r_C (m/s², segment frame)."""
    r_w = np.einsum("nij,j->ni", r_wc, np.asarray(r_c, dtype=np.float64))
    a = a_hip_w + np.cross(alpha_w, r_w) + np.cross(omega_w, np.cross(omega_w, r_w)) - GRAVITY_W
    return np.einsum("nji,nj->ni", r_wc, a)


def specific_force_numeric(*, r_wc: np.ndarray, p_sensor_w: np.ndarray, dt: float) -> np.ndarray:
    """f = R_WCᵀ (p̈ − g) from finite differences of the sensor position (m/s²)."""
    acc = np.gradient(np.gradient(p_sensor_w, dt, axis=0), dt, axis=0)
    return np.einsum("nji,nj->ni", r_wc, acc - GRAVITY_W)


def sensor_position(*, r_wc: np.ndarray, p_hip_w: np.ndarray, r_c: np.ndarray) -> np.ndarray:
    return p_hip_w + np.einsum("nij,j->ni", r_wc, np.asarray(r_c, dtype=np.float64))


def random_rotation(*, rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation by Euler angles drawn uniformly in ±``max_deg`` about x, then y, then z."""
    a = np.deg2rad(rng.uniform(-max_deg, max_deg, size=3))
    return (rot_z(a[2:3]) @ rot_y(a[1:2]) @ rot_x(a[0:1]))[0]


def damped_transients(*, t: np.ndarray, events_s: np.ndarray, amplitudes: np.ndarray, freq_hz: float,
                      decay_s: float) -> np.ndarray:
    """Σ_k A_k e^{−(t−t_k)/τ} sin 2πf(t−t_k) for t ≥ t_k (only the latest event counts; τ ≪ cycle).

    ``amplitudes`` is (n_events,) or (n_events, d); returns (n,) or (n, d).
    """
    t = np.asarray(t, dtype=np.float64)
    ev = np.asarray(events_s, dtype=np.float64)
    amp = np.asarray(amplitudes, dtype=np.float64)
    out_shape = (t.size,) + amp.shape[1:]
    if ev.size == 0:
        return np.zeros(out_shape)
    k = np.searchsorted(ev, t, side="right") - 1
    valid = k >= 0
    kk = np.clip(k, 0, None)
    dtk = np.where(valid, t - ev[kk], 0.0)
    shape = np.where(valid, np.exp(-dtk / decay_s) * np.sin(2.0 * np.pi * freq_hz * dtk), 0.0)
    if amp.ndim == 1:
        return shape * amp[kk]
    return shape[:, None] * amp[kk]
