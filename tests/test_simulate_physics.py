"""Physics of the simulator, on its private pure functions (no files)."""

from __future__ import annotations

import numpy as np
import pytest

from gaittools.conventions import CANONICAL_AXES_IN_WORLD, STANDARD_GRAVITY_M_S2
from gaittools.simulate import _fsr, _kinematics as kin, _profile, _timing, _track
from gaittools.simulate._pattern import LegPattern, constant, leg_angles, walking_envelope
from gaittools.simulate._stroke import EXO_CONVENTION_LEFT, EXO_CONVENTION_RIGHT

DT = 0.002


def _smooth_angles(t: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random smooth angle trajectories (rad) with exact rates (rad/s)."""
    out = {}
    for name, amp in (("pitch", 0.5), ("abd", 0.15), ("rot", 0.2), ("psi", 1.0)):
        f = rng.uniform(0.5, 2.0, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        a = amp * rng.uniform(0.3, 1.0, 3) / 3
        out[name] = (a[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None])).sum(0)
        out[name + "_rate"] = (a[:, None] * 2 * np.pi * f[:, None] * np.cos(2 * np.pi * f[:, None] * t + ph[:, None])).sum(0)
    return out


@pytest.mark.parametrize("left", [False, True])
def test_planar_sagittal_gyro_is_the_pitch_derivative(left):
    rng = np.random.default_rng(1)
    t = np.arange(0, 3, DT)
    a = _smooth_angles(t, rng)
    z = np.zeros_like(t)
    r, w = kin.thigh_orientation(pitch=a["pitch"], abd=z, rot=z, psi=a["psi"], pitch_rate=a["pitch_rate"],
                                 abd_rate=z, rot_rate=z, psi_rate=a["psi_rate"], left=left)
    omega = kin.body_rates(r_wc=r, omega_w=w)
    # heading turns about world Z, which is perpendicular to the flexion axis of a planar thigh
    np.testing.assert_allclose(omega[:, 1], a["pitch_rate"], atol=1e-12)
    # and the pitch is the sagittal angle of the long axis (superior axis tilts back in flexion)
    sup_h = np.einsum("nji,nj->ni", kin.rot_z(a["psi"]), r[:, :, 0])  # long axis in the heading frame
    np.testing.assert_allclose(np.arctan2(-sup_h[:, 0], sup_h[:, 2]), a["pitch"], atol=1e-12)


@pytest.mark.parametrize("left", [False, True])
def test_3d_angular_velocity_matches_finite_differences_and_the_euler_formula(left):
    rng = np.random.default_rng(2)
    t = np.arange(0, 3, DT)
    a = _smooth_angles(t, rng)
    r, w = kin.thigh_orientation(pitch=a["pitch"], abd=a["abd"], rot=a["rot"], psi=a["psi"],
                                 pitch_rate=a["pitch_rate"], abd_rate=a["abd_rate"], rot_rate=a["rot_rate"],
                                 psi_rate=a["psi_rate"], left=left)
    omega = kin.body_rates(r_wc=r, omega_w=w)
    numeric = kin.numeric_body_rates(r_wc=r, dt=DT)
    np.testing.assert_allclose(omega[2:-2], numeric[2:-2], atol=2e-4 * np.abs(omega).max())
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    # exact coupling of R_y(θ) R_z(−α) R_x(ρ): ω_y = θ̇ cos α cos ρ − α̇ sin ρ (+ heading projection)
    e_z_body = np.einsum("nji,j->ni", r, np.array([0.0, 0.0, 1.0]))
    expected = (a["pitch_rate"] * np.cos(a["abd"]) * np.cos(a["rot"]) - a["abd_rate"] * np.sin(a["rot"])
                + a["psi_rate"] * e_z_body[:, 1])
    np.testing.assert_allclose(omega[:, 1], expected, atol=1e-10)


def test_left_leg_is_the_mirror_image_with_flexion_positive():
    t = np.arange(0, 1, DT)
    a = {"pitch": 0.3 * np.sin(2 * np.pi * t), "abd": 0.1 + 0 * t, "rot": 0.1 + 0 * t}
    z = np.zeros_like(t)
    kw = dict(pitch=a["pitch"], abd=a["abd"], rot=a["rot"], psi=z, pitch_rate=0.6 * np.pi * np.cos(2 * np.pi * t),
              abd_rate=z, rot_rate=z, psi_rate=z)
    r_r, _ = kin.thigh_orientation(left=False, **kw)
    r_l, _ = kin.thigh_orientation(left=True, **kw)
    knee_r, knee_l = -r_r[:, :, 0], -r_l[:, :, 0]  # thigh long axis pointing to the knee (world)
    np.testing.assert_allclose(knee_l, knee_r * np.array([1.0, -1.0, 1.0]), atol=1e-12)
    assert np.all(knee_r[:, 1] < 0) and np.all(knee_l[:, 1] > 0)  # abduction moves each knee laterally
    # standing: both canonical frames coincide with CANONICAL_AXES_IN_WORLD
    z1 = np.zeros(1)
    for left in (False, True):
        r0, _ = kin.thigh_orientation(pitch=z1, abd=z1, rot=z1, psi=z1, pitch_rate=z1, abd_rate=z1, rot_rate=z1,
                                      psi_rate=z1, left=left)
        np.testing.assert_allclose(r0[0].T, CANONICAL_AXES_IN_WORLD, atol=1e-15)


def test_resting_sensor_reads_plus_g_up():
    n = 5
    z = np.zeros(n)
    r, w = kin.thigh_orientation(pitch=z, abd=z, rot=z, psi=z + 0.7, pitch_rate=z, abd_rate=z, rot_rate=z,
                                 psi_rate=z, left=False)
    f = kin.specific_force_rigid(r_wc=r, omega_w=w, alpha_w=np.zeros((n, 3)), a_hip_w=np.zeros((n, 3)),
                                 r_c=np.array([-0.2, 0.07, 0.02]))
    np.testing.assert_allclose(f, np.tile([STANDARD_GRAVITY_M_S2, 0.0, 0.0], (n, 1)), atol=1e-12)


def test_rigid_specific_force_equals_double_differentiated_sensor_position():
    rng = np.random.default_rng(3)
    t = np.arange(0, 3, DT)
    a = _smooth_angles(t, rng)
    r, w = kin.thigh_orientation(pitch=a["pitch"], abd=a["abd"], rot=a["rot"], psi=a["psi"],
                                 pitch_rate=a["pitch_rate"], abd_rate=a["abd_rate"], rot_rate=a["rot_rate"],
                                 psi_rate=a["psi_rate"], left=False)
    hip = np.stack([1.2 * t, 0.02 * np.sin(2 * np.pi * t), 0.9 + 0.02 * np.cos(4 * np.pi * t)], -1)
    a_hip = np.gradient(np.gradient(hip, DT, axis=0), DT, axis=0)
    r_c = np.array([-0.2, 0.07, 0.02])
    f_rigid = kin.specific_force_rigid(r_wc=r, omega_w=w, alpha_w=np.gradient(w, DT, axis=0), a_hip_w=a_hip, r_c=r_c)
    p = kin.sensor_position(r_wc=r, p_hip_w=hip, r_c=r_c)
    f_num = kin.specific_force_numeric(r_wc=r, p_sensor_w=p, dt=DT)
    inner = slice(5, -5)
    err = np.abs(f_rigid[inner] - f_num[inner]).max()
    assert err < 1e-3 * np.abs(f_num[inner]).max(), err
    # without the tangential and centripetal terms the force is clearly wrong: the test can fail
    f_bad = kin.specific_force_rigid(r_wc=r, omega_w=np.zeros_like(w), alpha_w=np.zeros_like(w), a_hip_w=a_hip, r_c=r_c)
    assert np.abs(f_bad[inner] - f_num[inner]).max() > 100 * err


def test_fourier_fit_and_derivatives():
    tau = np.arange(50) / 50
    values = _profile.fourier_eval(coefs=_profile.THIGH_PITCH_COEFS, tau=tau)
    np.testing.assert_allclose(_profile.fit_fourier(tau=tau, values=values, k_max=6), _profile.THIGH_PITCH_COEFS,
                               atol=1e-9)
    fine = np.linspace(0, 1, 20001)
    p = _profile.fourier_eval(coefs=_profile.THIGH_PITCH_COEFS, tau=fine)
    d1 = _profile.fourier_eval(coefs=_profile.THIGH_PITCH_COEFS, tau=fine, deriv=1)
    np.testing.assert_allclose(np.gradient(p, fine)[1:-1], d1[1:-1], rtol=0, atol=1e-3 * np.abs(d1).max())
    shifted = _profile.shift_coefs(_profile.THIGH_PITCH_COEFS, 0.13)
    np.testing.assert_allclose(_profile.fourier_eval(coefs=shifted, tau=tau),
                               _profile.fourier_eval(coefs=_profile.THIGH_PITCH_COEFS, tau=tau + 0.13), atol=1e-12)


def test_embedded_profiles_are_the_fit_of_the_real_excerpt(excerpt_dir):
    fits = _profile.fit_reference_profiles(excerpt_dir)
    np.testing.assert_allclose(fits["thigh_pitch"], _profile.THIGH_PITCH_COEFS, atol=1e-3)
    np.testing.assert_allclose(fits["knee_flexion"], _profile.KNEE_FLEXION_COEFS, atol=1e-3)
    np.testing.assert_allclose(fits["ankle_dorsiflexion"], _profile.ANKLE_DORSIFLEXION_COEFS, atol=1e-3)
    pct, real = _profile.read_thigh_table_grand_mean(excerpt_dir / "thigh_pitch_by_gait_cycle_2pct.csv")
    model = _profile.fourier_eval(coefs=_profile.THIGH_PITCH_COEFS, tau=pct / 100)
    assert np.abs(model - real).max() < 0.5  # deg


def test_phase_hits_heel_strike_knots_exactly_and_is_c1():
    rng = np.random.default_rng(4)
    durs = _timing.cycle_durations(rng=rng, n=40, mean_s=1.1, cv=0.05, rho=0.8)
    knots = np.concatenate([[0.0], np.cumsum(durs)])
    phase = _timing.Phase(knots, np.arange(knots.size, dtype=float))
    phi, dphi = phase(knots)
    np.testing.assert_allclose(phi, np.arange(knots.size), atol=1e-12)
    t = np.arange(0, knots[-1], 0.001)
    phi, dphi = phase(t)
    assert np.all(np.diff(phi) > 0) and np.all(dphi > 0)
    assert np.abs(np.diff(dphi)).max() < 0.01  # continuous phase rate (1/s per ms)
    levels = np.array([3.0, 7.25, 12.6])
    tc = phase.crossing_times(levels)
    np.testing.assert_allclose(phase(tc)[0], levels, atol=1e-9)
    assert tc[0] == knots[3]


def test_cycle_durations_are_a_correlated_process_with_the_requested_statistics():
    rng = np.random.default_rng(5)
    d = _timing.cycle_durations(rng=rng, n=20000, mean_s=1.45, cv=0.08, rho=0.7)
    assert abs(d.mean() - 1.45) < 0.01
    assert abs(d.std() / d.mean() - 0.08) < 0.005
    lag1 = np.corrcoef(d[1:], d[:-1])[0, 1]
    assert 0.65 < lag1 < 0.75


def test_track_is_a_closed_200_m_stadium_with_eased_bends():
    path = _track.stadium_path(length_m=200.0, turn_radius_m=12.0, transition_m=3.0, start_m=0.0, distance_m=200.0)
    end = path.at(np.array([200.0]))
    assert abs(end["psi"][0] - 2 * np.pi) < 1e-3
    assert np.hypot(end["x"][0], end["y"][0]) < 0.05
    k = path.kappa
    assert np.abs(np.diff(k)).max() < 1.0 / 12.0 / 3.0 * 0.05  # curvature ramps (no jumps)
    straight = (200.0 - 2 * np.pi * 12.0) / 2
    mid = path.at(np.array([straight / 2, straight + np.pi * 6.0]))
    assert mid["kappa"][0] == 0.0 and abs(mid["kappa"][1] - 1 / 12.0) < 1e-9
    with pytest.raises(ValueError, match="simulate.track"):
        _track.stadium_path(length_m=60.0, turn_radius_m=12.0, transition_m=3.0, start_m=0.0, distance_m=10.0)


def test_exo_axis_conventions_face_laterally_on_both_legs():
    for conv in (EXO_CONVENTION_RIGHT, EXO_CONVENTION_LEFT):
        np.testing.assert_allclose(conv @ conv.T, np.eye(3), atol=1e-15)
        assert np.isclose(np.linalg.det(conv), 1.0)
    # the board normal (device z) points to the participant's right on a right thigh and left on a left one
    np.testing.assert_allclose(EXO_CONVENTION_RIGHT[2], [0, 1, 0])
    np.testing.assert_allclose(EXO_CONVENTION_LEFT[2], [0, -1, 0])
    # the left device is the right one turned half about the superior (canonical x) axis
    half_turn_x = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(EXO_CONVENTION_LEFT, EXO_CONVENTION_RIGHT @ half_turn_x, atol=1e-15)
    rng = np.random.default_rng(0)
    for _ in range(20):
        r = kin.random_rotation(rng=rng, max_deg=15.0)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))) <= 15.0 * np.sqrt(3) + 1e-9


def test_fsr_counts_saturate_and_a_weak_heel_still_crosses_the_threshold():
    rng = np.random.default_rng(6)
    t = np.arange(0, 3, 0.01)
    hs = np.array([0.5, 1.9])
    ho = hs + 0.5
    mask = _fsr.loading_mask(t=t, on_s=hs, off_s=ho, rises=np.array([True, True]), rise_s=0.008, fall_s=0.03)
    load = mask * 1.0
    strong = _fsr.counts(rng=rng, load=load * 1.3, model=_fsr.FsrModel(200, 3.0, 20, 0.008, 0.03))
    weak = _fsr.counts(rng=rng, load=load * 0.9, model=_fsr.FsrModel(400, 0.5, 20, 0.008, 0.03))
    assert strong.max() == _fsr.ADC_MAX and strong.min() >= 0
    stance = (t > hs[0] + 0.03) & (t < ho[0] - 0.06)
    swing = (t > ho[0] + 0.12) & (t < hs[1])
    assert weak[stance].min() >= 1200 and weak[stance].max() < 2500
    assert weak[swing].max() < 600 and np.median(weak[swing]) == pytest.approx(400, abs=30)
    # the rise is fast: the first sample at least 10 ms after the strike is already above 800 counts
    first = np.searchsorted(t, hs[0] + 0.01 - 1e-9)
    assert weak[first] > 800


def test_leg_angles_rates_are_exact_derivatives():
    t = np.arange(0, 4, 0.001)
    knots = np.array([-1.0, 0.0, 0.5, 1.6, 2.7, 3.5, 5.0])
    phase = _timing.Phase(knots, np.array([0.4, 0.4, 1.0, 2.0, 3.0, 3.3, 3.3]))
    phi, dphi = phase(t)
    pat = LegPattern(pitch_coefs=_profile.THIGH_PITCH_COEFS, abd_coefs=np.array([0.0, 1.0, -4.0, 0.5, 0.2]),
                     rot_coefs=np.array([1.0, 3.0, 2.0, 0.0, 0.5]), stand_pitch_deg=2.0, ext_reduction=0.4,
                     flex_reduction=0.2, warp_beta=0.2, circumduction_deg=6.0)
    env = walking_envelope(phi_start=0.4, ramp_in=1.0, phi_stop=3.3, ramp_out=1.0)
    ang = leg_angles(pat, phi=phi, phi_dot=dphi, scale=constant(0.9), offset=constant(1.0), envelope=env)
    for name in ("pitch", "abd", "rot"):
        num = np.gradient(ang[name], t)
        np.testing.assert_allclose(ang[name + "_rate"][2:-2], num[2:-2], atol=2e-3 * np.abs(num).max())
    still = (t < 0.0) | (t > 3.5)
    np.testing.assert_allclose(ang["pitch"][still], np.deg2rad(2.0), atol=1e-12)  # standing posture
