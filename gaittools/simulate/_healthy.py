"""Healthy GaitPrint-like participants: continuous walking on the 200 m track, both legs, 200 Hz.

Per participant (seeded by id): body size, mean cycle duration, stance fraction, stride length,
a thigh-pitch profile = the excerpt fit with a scale, offset, phase shift and harmonic shape
perturbation (left leg: the same plus a small asymmetry), small frontal/transverse profiles,
pelvis motion, sensor placement and mounting. Per trial: cycle durations as a log-normal AR(1)
(drift), per-cycle range/offset processes, a random start on the track and a random start phase.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gaittools.conventions import DEG_TO_RAD, GAITPRINT_RATE_HZ
from gaittools.simulate import _kinematics as kin
from gaittools.simulate import _sensor
from gaittools.simulate._config import Section
from gaittools.simulate._pattern import LegPattern, Process
from gaittools.simulate._profile import (
    ANKLE_DORSIFLEXION_COEFS,
    KNEE_FLEXION_COEFS,
    THIGH_PITCH_COEFS,
    fourier_eval,
    perturb_coefs,
    shift_coefs,
    sinusoid_coefs,
)
from gaittools.simulate._random import rng_for, uniform_in
from gaittools.simulate._timing import Phase, ar1, cycle_durations, smooth_process
from gaittools.simulate._track import stadium_path
from gaittools.simulate._trial import HipMotion, ThighTruth, thigh_truth, trajectory

PAD_S: float = 2.0
"""Simulated margin before and after each trial (s), cropped away: no edge effects of derivatives."""
GAITPRINT_LEFT_HALF_TURN: np.ndarray = np.diag([1.0, -1.0, -1.0])
"""A left-thigh sensor faces laterally: a half-turn about the long axis from the canonical frame."""


@dataclass
class Body:
    height_m: float
    hip_height_m: float
    thigh_m: float
    shank_m: float
    hip_half_width_m: float
    sensor_c_right: np.ndarray
    sensor_c_left: np.ndarray


def draw_body(*, rng: np.random.Generator, body: Section, height_cm: float) -> Body:
    h = height_cm / 100.0
    d_r, d_l = uniform_in(rng, body.range("sensor_distance_m", lo=0.05, hi=0.4), size=2)
    lat = body.num("sensor_lateral_m", lo=0.0, hi=0.2)
    return Body(
        height_m=h,
        hip_height_m=body.num("hip_height_per_height", lo=0.3, hi=0.7) * h,
        thigh_m=body.num("thigh_length_per_height", lo=0.15, hi=0.35) * h,
        shank_m=body.num("shank_length_per_height", lo=0.15, hi=0.35) * h,
        hip_half_width_m=float(uniform_in(rng, body.range("hip_half_width_m", lo=0.03, hi=0.2))),
        # canonical y points to the participant's right: lateral for the right thigh, medial for the left
        sensor_c_right=np.array([-d_r, lat, 0.02]),
        sensor_c_left=np.array([-d_l, -lat, 0.02]),
    )


@dataclass
class HealthyParticipant:
    pid: str
    height_cm: float
    cycle_s: float
    stance: dict[str, float]
    heel_off: dict[str, float]
    stride_m: float
    scale: float
    offset_deg: float
    patterns: dict[str, LegPattern]
    knee_coefs: dict[str, np.ndarray]
    hip: HipMotion
    body: Body
    step_width_m: float
    heel_lift_m: float
    left_lag: float
    """Left heel strike at Φ = k + 0.5 + left_lag (cycles)."""
    mounting: dict[str, np.ndarray]
    bias: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


def draw_participant(*, seed: int, pid: str, cfg: Section) -> HealthyParticipant:
    """All per-participant draws of a healthy participant (depends only on seed and id)."""
    hc, body_c, imu_c = cfg.sub("healthy"), cfg.sub("body"), cfg.sub("gaitprint_imu")
    rng = rng_for(seed, "healthy", pid)
    height = float(uniform_in(rng, hc.range("height_cm", lo=120, hi=220)))
    lo, hi = hc.range("cycle_s_range", lo=0.5, hi=2.5)
    cycle = float(np.clip(rng.normal(hc.num("cycle_s_mean", lo=0.5, hi=2.5), hc.num("cycle_s_between_sd", lo=0)),
                          lo, hi))
    stance = {s: float(uniform_in(rng, hc.range("stance_fraction", lo=0.4, hi=0.8))) for s in ("right", "left")}
    heel_off = {s: float(uniform_in(rng, hc.range("heel_off_fraction", lo=0.1, hi=0.6))) for s in ("right", "left")}
    stride = float(uniform_in(rng, hc.range("stride_per_height", lo=0.3, hi=1.2))) * height / 100.0
    scale = float(np.exp(rng.normal(0.0, hc.num("pitch_scale_sd", lo=0))))
    offset = float(rng.normal(0.0, hc.num("pitch_offset_sd_deg", lo=0)))
    shift = float(rng.normal(0.0, hc.num("phase_shift_sd", lo=0)))
    common = perturb_coefs(rng=rng, coefs=shift_coefs(THIGH_PITCH_COEFS, shift), sd_deg=hc.num("harmonic_sd_deg", lo=0))
    asym = hc.num("asymmetry_sd_deg", lo=0)
    patterns, knees = {}, {}
    for side in ("right", "left"):
        coefs = perturb_coefs(rng=rng, coefs=common, sd_deg=asym)
        abd = sinusoid_coefs(mean=float(rng.normal(0.0, 1.0)),
                             amplitude=float(uniform_in(rng, hc.range("abduction_amp_deg", lo=0, hi=20))),
                             peak_at=float(rng.normal(0.75, 0.03)), second=float(rng.uniform(0.0, 1.0)),
                             second_peak_at=float(rng.uniform(0, 1)))
        rot = sinusoid_coefs(mean=float(rng.normal(0.0, 2.0)),
                             amplitude=float(uniform_in(rng, hc.range("rotation_amp_deg", lo=0, hi=20))),
                             peak_at=float(rng.normal(0.15, 0.05)), second=float(rng.uniform(0.0, 1.5)),
                             second_peak_at=float(rng.uniform(0, 1)))
        patterns[side] = LegPattern(pitch_coefs=coefs, abd_coefs=abd, rot_coefs=rot)
        knees[side] = KNEE_FLEXION_COEFS * float(np.exp(rng.normal(0.0, hc.num("knee_scale_sd", lo=0))))
    bounce = float(uniform_in(rng, hc.range("bounce_m", lo=0, hi=0.1)))
    sway = float(uniform_in(rng, hc.range("sway_m", lo=0, hi=0.1)))
    fluct = float(uniform_in(rng, hc.range("speed_fluctuation", lo=0, hi=0.3)))
    body = draw_body(rng=rng, body=body_c, height_cm=height)
    hip = HipMotion(hip_height_m=body.hip_height_m, hip_half_width_m=body.hip_half_width_m, bounce_m=bounce,
                    sway_m=sway, speed_fluctuation=fluct)
    mount = imu_c.num("mount_max_deg", lo=0, hi=45)
    mounting = {
        "right": kin.random_rotation(rng=rng, max_deg=mount),
        "left": kin.random_rotation(rng=rng, max_deg=mount) @ GAITPRINT_LEFT_HALF_TURN,
    }
    errors = imu_errors(imu_c)
    bias = {side: _sensor.draw_bias(rng=rng, errors=errors) for side in ("right", "left", "shank_r", "foot", "pelvis")}
    return HealthyParticipant(
        pid=pid, height_cm=height, cycle_s=cycle, stance=stance, heel_off=heel_off, stride_m=stride, scale=scale,
        offset_deg=offset, patterns=patterns, knee_coefs=knees, hip=hip, body=body,
        step_width_m=float(uniform_in(rng, hc.range("step_width_m", lo=0, hi=0.4))),
        heel_lift_m=float(uniform_in(rng, hc.range("heel_lift_m", lo=0.02, hi=0.5))),
        left_lag=float(rng.normal(0.0, hc.num("left_lag_sd", lo=0, hi=0.2))), mounting=mounting, bias=bias,
    )


def imu_errors(c: Section) -> _sensor.ImuErrors:
    return _sensor.ImuErrors(
        acc_noise_mg=c.num("acc_noise_mg", lo=0), acc_bias_mg=c.num("acc_bias_mg", lo=0),
        gyro_noise_dps=c.num("gyro_noise_dps", lo=0), gyro_bias_dps=c.num("gyro_bias_dps", lo=0),
        pitch_noise_deg=c.num("pitch_noise_deg", lo=0), pitch_offset_deg=c.num("pitch_offset_deg", lo=0),
        pitch_drift_deg=c.num("pitch_drift_deg", lo=0),
    )


def artifacts(c: Section) -> _sensor.Artifacts:
    return _sensor.Artifacts(
        impact_g=c.range("impact_g", lo=0, hi=5), impact_freq_hz=c.num("impact_freq_hz", lo=1, hi=45),
        impact_decay_s=c.num("impact_decay_s", lo=1e-3, hi=0.5),
        wobble_kick_deg=c.range("wobble_kick_deg", lo=0, hi=10), wobble_freq_hz=c.num("wobble_freq_hz", lo=1, hi=45),
        wobble_decay_s=c.num("wobble_decay_s", lo=1e-3, hi=1.0), wobble_noise_deg=c.num("wobble_noise_deg", lo=0, hi=5),
    )


def cycle_processes(*, rng: np.random.Generator, n_cycles: int, first_cycle: int, scale: float, offset_deg: float,
                    scale_sd: float, offset_sd: float, rho: float) -> tuple[Process, Process]:
    """Per-cycle range scale and offset (deg), AR(1) across cycles, as smooth processes of Φ."""
    knots = first_cycle + np.arange(n_cycles) + 0.5
    s = scale * np.exp(ar1(rng=rng, n=n_cycles, sd=scale_sd, rho=rho))
    o = offset_deg + ar1(rng=rng, n=n_cycles, sd=offset_sd, rho=rho)
    return smooth_process(knots_phi=knots, values=s), smooth_process(knots_phi=knots, values=o)


@dataclass
class GaitPrintTrial:
    """One simulated GaitPrint trial: the MR3 columns and the truth."""

    columns: dict[str, np.ndarray]
    cycles: dict[str, np.ndarray]
    truth_right: ThighTruth | None = None
    time_s: np.ndarray | None = None


def _heel_trajectory(*, t: np.ndarray, phi_leg: np.ndarray, phase_levels_hs: np.ndarray, t_hs: np.ndarray,
                     t_ho: np.ndarray, arc_at_hs: np.ndarray, lateral: np.ndarray, lift_m: float, path,
                     marker_m: float = 0.045) -> np.ndarray:
    """Heel position (m, world) of one foot: still from heel strike to heel-off, then a minimum-jerk
    swing to the next landing point with a heel lift, along the path with a lateral offset."""
    k = np.clip(np.searchsorted(phase_levels_hs, phi_leg, side="right") - 1, 0, t_hs.size - 2)
    in_swing = t >= t_ho[k]
    u = np.clip((t - t_ho[k]) / (t_hs[k + 1] - t_ho[k]), 0.0, 1.0)
    mj = u**3 * (10 - 15 * u + 6 * u * u)
    arc = np.where(in_swing, arc_at_hs[k] + (arc_at_hs[k + 1] - arc_at_hs[k]) * mj, arc_at_hs[k])
    lat = np.where(in_swing, lateral[k] + (lateral[k + 1] - lateral[k]) * mj, lateral[k])
    bump = np.where(in_swing, (27.0 / 4.0) * u * (1 - u) ** 2, 0.0)  # peak 1 at u = 1/3
    at = path.at(arc)
    return np.stack([at["x"] + at["nx"] * lat, at["y"] + at["ny"] * lat, marker_m + lift_m * bump], axis=-1)


def simulate_trial(*, seed: int, part: HealthyParticipant, trial: int, cfg: Section,
                   keep_truth: bool = False) -> GaitPrintTrial:
    """Simulate one GaitPrint trial of ``part`` (1-based ``trial``) at 200 Hz."""
    hc, tc = cfg.sub("healthy"), cfg.sub("track")
    rng = rng_for(seed, "healthy", part.pid, "trial", trial)
    fs = GAITPRINT_RATE_HZ
    dt = 1.0 / fs
    duration = hc.num("trial_duration_s", lo=5.0, hi=3600.0)
    n_out = int(round(duration * fs))
    n_pad = int(round(PAD_S * fs))
    t = (np.arange(n_out + 2 * n_pad) - n_pad) * dt

    # --- timing: cycle durations (AR(1) drift) → phase knots covering the padded span
    n_cyc = int(np.ceil((duration + 2 * PAD_S) / (0.7 * part.cycle_s))) + 6
    durs = cycle_durations(rng=rng, n=n_cyc, mean_s=part.cycle_s, cv=hc.num("cycle_cv", lo=0, hi=0.5),
                           rho=hc.num("cycle_rho", lo=0, hi=0.99))
    phi0 = float(rng.uniform(0.0, 1.0))
    knot_t = t[0] - (2.0 + phi0) * durs[0] + np.concatenate([[0.0], np.cumsum(durs)])
    knot_k = np.arange(knot_t.size, dtype=float) - 2.0  # Φ = k at knot_t[k + 2]
    phase = Phase(knot_t, knot_k)
    rho_c = hc.num("cycle_process_rho", lo=0, hi=0.99)
    scale_sd, offset_sd = hc.num("cycle_scale_sd", lo=0), hc.num("cycle_offset_sd_deg", lo=0)
    procs = {}
    for side in ("right", "left"):
        procs[side] = cycle_processes(rng=rng, n_cycles=knot_k.size + 2, first_cycle=-4, scale=part.scale,
                                      offset_deg=part.offset_deg, scale_sd=scale_sd, offset_sd=offset_sd, rho=rho_c)
    stride_vals = part.stride_m * np.exp(ar1(rng=rng, n=knot_k.size + 2, sd=hc.num("stride_cv", lo=0, hi=0.5),
                                             rho=rho_c))
    stride = smooth_process(knots_phi=np.arange(knot_k.size + 2) - 4 + 0.5, values=stride_vals)

    # --- path and pelvis trajectory
    v_max = part.stride_m / (0.7 * part.cycle_s)
    lo_s, hi_s = tc.range("start_offset_m", lo=0)
    start = float(rng.uniform(lo_s, hi_s))
    path = stadium_path(length_m=tc.num("length_m", lo=20), turn_radius_m=tc.num("turn_radius_m", lo=1),
                        transition_m=tc.num("transition_m", lo=0), start_m=start,
                        distance_m=v_max * (duration + 2 * PAD_S) + 10.0)
    tr = trajectory(t=t, phase=phase, path=path, hip=part.hip, stride=stride, envelope=None, start_arc_m=2.0)

    lag = {"right": 0.0, "left": 0.5 + part.left_lag}
    phis = {s: tr.phi - lag[s] for s in ("right", "left")}
    truths = {}
    for side in ("right", "left"):
        truths[side] = thigh_truth(tr, pattern=part.patterns[side], phi_leg=phis[side], scale=procs[side][0],
                                   offset=procs[side][1], envelope=None, hip=part.hip, left=side == "left",
                                   sensor_c=part.body.sensor_c_right if side == "right" else part.body.sensor_c_left)

    # --- events of both legs (exact instants: Φ_leg crosses k, k + heel-off, k + stance)
    ks = np.arange(np.ceil(knot_k[0] + 1), np.floor(knot_k[-1] - 1) + 1)
    ev = {}
    for side in ("right", "left"):
        hs_levels = ks + lag[side]
        hs_levels = hs_levels[(hs_levels > knot_k[0]) & (hs_levels + 1 < knot_k[-1])]
        ev[side] = {
            "levels": hs_levels,
            "hs": phase.crossing_times(hs_levels),
            "ho": phase.crossing_times(hs_levels + part.heel_off[side]),
            "to": phase.crossing_times(hs_levels + part.stance[side]),
        }

    art = artifacts(cfg.sub("artifacts"))
    errors = imu_errors(cfg.sub("gaitprint_imu"))
    crop = slice(n_pad, n_pad + n_out)
    tt = t[crop] - t[crop][0]
    cols: dict[str, np.ndarray] = {"time": np.round(tt, 3)}
    dev = {}
    for side in ("right", "left"):
        th = truths[side]
        ro = _sensor.readout(rng=rng, t=t, f_c=th.f_c, omega_c=th.omega_c, pitch=th.pitch, hs_s=ev[side]["hs"],
                             r_sc=part.mounting[side], errors=errors, art=art, bias=part.bias[side])
        dev[side] = ro

    # --- distractor segments: shank (both), foot (right), pelvis; joint angles
    extra = _distractors(rng=rng, t=t, tr=tr, part=part, truths=truths, phis=phis, errors=errors, dt=dt)

    from gaittools.simulate._writers import gaitprint_columns

    heel = {}
    for side in ("right", "left"):
        e = ev[side]
        arc_hs = np.interp(e["hs"], t, tr.arc_m) + 0.25 * part.stride_m
        sign = -1.0 if side == "right" else 1.0
        lateral = sign * (0.5 * part.step_width_m + hc.num("foot_placement_sd_m", lo=0, hi=0.2)
                          * rng.standard_normal(e["hs"].size))
        heel[side] = _heel_trajectory(t=t, phi_leg=tr.phi, phase_levels_hs=e["levels"], t_hs=e["hs"], t_ho=e["ho"],
                                      arc_at_hs=arc_hs, lateral=lateral, lift_m=part.heel_lift_m, path=path)
        heel[side] += 0.001 * rng.standard_normal(heel[side].shape)
    contact = {}
    for side in ("right", "left"):
        # 1000 from the first sample at or after a heel strike until the sample before toe-off
        k = np.searchsorted(ev[side]["hs"], t, side="right") - 1
        on = (k >= 0) & (t < ev[side]["to"][np.clip(k, 0, None)])
        contact[side] = np.where(on, 1000, 0).astype(np.int16)
    cols.update(gaitprint_columns(crop=crop, dev=dev, extra=extra, contact=contact, heel=heel))

    # --- truth: complete right-leg cycles inside the file, times on the file's time base
    t0 = t[crop][0]
    t_end = t[crop][-1]
    e = ev["right"]
    inside = (e["hs"] >= t0) & (e["hs"] <= t_end)
    hs = e["hs"][inside] - t0
    to = e["to"][inside] - t0
    psi_hs = np.interp(hs + t0, t, tr.psi)
    n = hs.size - 1
    heading_change = np.rad2deg(psi_hs[1:] - psi_hs[:-1]) if n > 0 else np.zeros(0)
    cycles = {
        "cycle": np.arange(max(n, 0)),
        "t_hs_s": hs[:-1],
        "t_next_hs_s": hs[1:],
        "t_toe_off_s": to[:-1],
        "heading_deg": np.rad2deg(psi_hs[:-1]),
        "heading_change_deg": heading_change,
        "turning": np.abs(heading_change) >= tc.num("turning_truth_deg", lo=0),
    }
    out = GaitPrintTrial(columns=cols, cycles=cycles)
    if keep_truth:
        th = truths["right"]
        out.truth_right = ThighTruth(**{k: getattr(th, k)[crop] for k in th.__dataclass_fields__})
        out.time_s = tt
    return out


def _distractors(*, rng, t, tr, part: HealthyParticipant, truths, phis, errors, dt) -> dict[str, np.ndarray]:
    """Other segments' signals (deg, deg/s, m/s²): plausible, consistent with the thigh, not validated."""
    out: dict[str, np.ndarray] = {}
    z = np.zeros_like(t)
    for side in ("right", "left"):
        th = truths[side]
        knee = fourier_eval(coefs=part.knee_coefs[side], tau=phis[side]) * DEG_TO_RAD
        dknee = fourier_eval(coefs=part.knee_coefs[side], tau=phis[side], deriv=1) * DEG_TO_RAD * tr.phi_dot
        shank = th.pitch - knee
        r_s, w_s = kin.thigh_orientation(pitch=shank, abd=z, rot=z, psi=tr.psi, pitch_rate=th.pitch_rate - dknee,
                                         abd_rate=z, rot_rate=z, psi_rate=tr.psi_rate, left=side == "left")
        knee_w = th.p_hip_w + np.einsum("nij,j->ni", th.r_wc, np.array([-part.body.thigh_m, 0.0, 0.0]))
        lat = 0.05 if side == "right" else -0.05
        p_s = knee_w + np.einsum("nij,j->ni", r_s, np.array([-0.15, lat, 0.0]))
        out[f"knee_{side}"] = knee
        out[f"shank_pitch_{side}"] = shank + rng.normal(0, 0.15 * DEG_TO_RAD, t.size)
        if side == "right":
            f_s = kin.specific_force_numeric(r_wc=r_s, p_sensor_w=p_s, dt=dt)
            ro = _sensor.readout(rng=rng, t=t, f_c=f_s, omega_c=kin.body_rates(r_wc=r_s, omega_w=w_s), pitch=shank,
                                 hs_s=np.zeros(0), r_sc=np.eye(3), errors=errors, art=None, bias=part.bias["shank_r"])
            out["shank_acc_right"], out["shank_gyr_right"] = ro.acc_m_s2, ro.gyr_rad_s
            ankle = fourier_eval(coefs=ANKLE_DORSIFLEXION_COEFS, tau=phis[side]) * DEG_TO_RAD
            foot = shank + ankle
            r_f, w_f = kin.thigh_orientation(pitch=foot, abd=z, rot=z, psi=tr.psi, pitch_rate=z, abd_rate=z,
                                             rot_rate=z, psi_rate=tr.psi_rate, left=False)
            ankle_w = knee_w + np.einsum("nij,j->ni", r_s, np.array([-part.body.shank_m, 0.0, 0.0]))
            p_f = ankle_w + np.einsum("nij,j->ni", r_f, np.array([-0.04, 0.03, 0.08]))
            f_f = kin.specific_force_numeric(r_wc=r_f, p_sensor_w=p_f, dt=dt)
            ro = _sensor.readout(rng=rng, t=t, f_c=f_f, omega_c=np.zeros_like(f_f), pitch=foot, hs_s=np.zeros(0),
                                 r_sc=np.eye(3), errors=errors, art=None, bias=part.bias["foot"])
            out["foot_acc_right"], out["foot_pitch_right"] = ro.acc_m_s2, ro.pitch_rad
    # pelvis: heading + rotation, obliquity and tilt oscillations; sensor on the sacrum (x up, y left, z back)
    phi = tr.phi
    tilt = DEG_TO_RAD * (1.5 * np.cos(4 * np.pi * (phi - 0.1)) + 8.0)
    obl = DEG_TO_RAD * 3.0 * np.sin(2 * np.pi * (phi - 0.05))
    prot = DEG_TO_RAD * 4.0 * np.cos(2 * np.pi * (phi - 0.0))
    r_p = kin.rot_z(tr.psi + prot) @ kin.rot_x(obl) @ kin.rot_y(tilt) @ np.array(
        [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    f_p = kin.specific_force_numeric(r_wc=r_p, p_sensor_w=tr.center_w, dt=dt)
    ro = _sensor.readout(rng=rng, t=t, f_c=f_p, omega_c=kin.numeric_body_rates(r_wc=r_p, dt=dt), pitch=tilt,
                         hs_s=np.zeros(0), r_sc=np.eye(3), errors=errors, art=None, bias=part.bias["pelvis"])
    out["pelvis_acc"], out["pelvis_gyr"], out["pelvis_tilt"] = ro.acc_m_s2, ro.gyr_rad_s, tilt
    return out
