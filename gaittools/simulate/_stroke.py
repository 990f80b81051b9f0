"""Stroke survivors walking in the knee exoskeleton: the paper's five participants, 100 Hz logs.

Per participant: the paper's demographics and affected side (the exoskeleton, its thigh IMU and
the heel FSR are on that side), a slower and more variable gait (cycle mean re-centred on the
cohort's 1.45 s), reduced terminal-stance extension and swing flexion, a timing warp, circumduction
and hip hiking, a flexed posture; per condition (NA/PD/AIF) a participant-specific change of
duration, range, timing, shape, stance and circumduction; a slow drift over the session's trials
(fatigue). Each trial: quiet standing, gait initiation (slower, shorter, smaller first cycles),
steady walking along a 7 m walkway, termination, quiet standing. A static standing trial too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaittools.conventions import CONDITIONS, DEG_TO_RAD, EXO_RATE_HZ
from gaittools.simulate import _fsr, _kinematics as kin, _sensor
from gaittools.simulate._config import Section
from gaittools.simulate._healthy import artifacts, draw_body, imu_errors
from gaittools.simulate._pattern import LegPattern, walking_envelope
from gaittools.simulate._profile import THIGH_PITCH_COEFS, perturb_coefs, sinusoid_coefs
from gaittools.simulate._random import rng_for, uniform_in
from gaittools.simulate._timing import Phase, ar1, cycle_durations, smooth_process
from gaittools.simulate._track import straight_path
from gaittools.simulate._trial import HipMotion, ThighTruth, thigh_truth, trajectory

PAPER_PARTICIPANTS: dict[str, dict] = {
    "S01": dict(sex="M", age_yr=52, height_cm=172, weight_kg=94, years_since_stroke=4, affected_side="left",
                stroke_type="ischemic", fac=3, condition_order=("NA", "PD", "AIF")),
    "S02": dict(sex="M", age_yr=59, height_cm=160, weight_kg=65, years_since_stroke=38, affected_side="right",
                stroke_type="ischemic", fac=4, condition_order=("NA", "AIF", "PD")),
    "S03": dict(sex="M", age_yr=44, height_cm=167, weight_kg=84, years_since_stroke=21, affected_side="left",
                stroke_type="ischemic", fac=4, condition_order=("AIF", "NA", "PD")),
    "S04": dict(sex="M", age_yr=35, height_cm=179, weight_kg=84, years_since_stroke=17, affected_side="left",
                stroke_type="ischemic", fac=4, condition_order=("PD", "AIF", "NA")),
    "S05": dict(sex="M", age_yr=45, height_cm=170, weight_kg=87, years_since_stroke=30, affected_side="left",
                stroke_type="ischemic", fac=4, condition_order=("PD", "AIF", "NA")),
}
"""The paper's participant table (demographics, affected side, condition order)."""

PAD_S: float = 1.0
EXO_CONVENTION_RIGHT: np.ndarray = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Exoskeleton IMU axes on a right thigh (rows, in canonical coordinates): x anterior, y superior,
z lateral (out of the board, facing away from the leg)."""
EXO_CONVENTION_LEFT: np.ndarray = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""The same device on a left thigh, still facing laterally: a half-turn about the superior axis
(x posterior, y superior, z lateral = toward the participant's left)."""


@dataclass
class ConditionEffect:
    duration: float
    range: float
    warp: float
    shape: np.ndarray
    stance: float
    circumduction: float
    offset_deg: float


@dataclass
class StrokeParticipant:
    pid: str
    meta: dict
    side: str
    cycle_s: float
    stance: float
    heel_off: float
    stride_m: float
    scale: float
    offset_deg: float
    pattern: LegPattern
    conditions: dict[str, ConditionEffect]
    hip: HipMotion
    sensor_c: np.ndarray
    mounting: np.ndarray
    bias: dict[str, np.ndarray]
    fsr: _fsr.FsrModel
    fsr_peak: float
    standing_load: float


def draw_participant(*, seed: int, pid: str, cfg: Section, cycle_shift_s: float = 0.0) -> StrokeParticipant:
    """All per-participant draws (depend only on seed and id; the cycle mean is shifted by the cohort)."""
    if pid not in PAPER_PARTICIPANTS:
        raise ValueError(f"params: simulate.stroke.participants: unknown participant {pid!r}; "
                         f"the paper's table has {sorted(PAPER_PARTICIPANTS)}")
    sc, fc = cfg.sub("stroke"), cfg.sub("fsr")
    meta = PAPER_PARTICIPANTS[pid]
    rng = rng_for(seed, "stroke", pid)
    cycle = raw_cycle_mean(seed=seed, pid=pid, cfg=cfg) + cycle_shift_s
    side = meta["affected_side"]
    coefs = perturb_coefs(rng=rng, coefs=THIGH_PITCH_COEFS, sd_deg=sc.num("harmonic_sd_deg", lo=0))
    abd = sinusoid_coefs(mean=float(rng.normal(0.0, 1.0)),
                         amplitude=float(uniform_in(rng, sc.range("abduction_amp_deg", lo=0, hi=20))),
                         peak_at=float(rng.normal(0.75, 0.04)), second=float(rng.uniform(0.0, 1.0)),
                         second_peak_at=float(rng.uniform(0, 1)))
    rot = sinusoid_coefs(mean=float(rng.normal(0.0, 3.0)),
                         amplitude=float(uniform_in(rng, sc.range("rotation_amp_deg", lo=0, hi=20))),
                         peak_at=float(rng.normal(0.15, 0.08)), second=float(rng.uniform(0.0, 1.5)),
                         second_peak_at=float(rng.uniform(0, 1)))
    pattern = LegPattern(
        pitch_coefs=coefs, abd_coefs=abd, rot_coefs=rot,
        stand_pitch_deg=float(uniform_in(rng, sc.range("stand_pitch_deg", lo=-20, hi=30))),
        ext_reduction=float(uniform_in(rng, sc.range("ext_reduction", lo=0, hi=1))),
        flex_reduction=float(uniform_in(rng, sc.range("flex_reduction", lo=0, hi=1))),
        warp_beta=float(uniform_in(rng, sc.range("warp_beta", lo=-0.9, hi=0.9))),
        circumduction_deg=float(uniform_in(rng, sc.range("circumduction_deg", lo=0, hi=30))),
    )
    cc = sc.sub("condition")
    conditions = {}
    for cond in CONDITIONS:
        r = rng_for(seed, "stroke", pid, "condition", cond)
        conditions[cond] = ConditionEffect(
            duration=float(np.exp(r.normal(0, cc.num("duration_sd", lo=0)))),
            range=float(np.exp(r.normal(0, cc.num("range_sd", lo=0)))),
            warp=float(r.normal(0, cc.num("warp_sd", lo=0))),
            shape=perturb_coefs(rng=r, coefs=np.zeros_like(coefs), sd_deg=cc.num("shape_sd_deg", lo=0)),
            stance=float(r.normal(0, cc.num("stance_sd", lo=0))),
            circumduction=float(np.exp(r.normal(0, cc.num("circumduction_sd", lo=0)))),
            offset_deg=float(r.normal(0, cc.num("offset_sd_deg", lo=0))),
        )
    body = draw_body(rng=rng, body=cfg.sub("body"), height_cm=float(meta["height_cm"]))
    hip = HipMotion(hip_height_m=body.hip_height_m, hip_half_width_m=body.hip_half_width_m,
                    bounce_m=float(uniform_in(rng, sc.range("bounce_m", lo=0, hi=0.1))),
                    sway_m=float(uniform_in(rng, sc.range("sway_m", lo=0, hi=0.1))),
                    speed_fluctuation=float(uniform_in(rng, sc.range("speed_fluctuation", lo=0, hi=0.3))),
                    hike_m=float(uniform_in(rng, sc.range("hip_hike_m", lo=0, hi=0.1))))
    imu = cfg.sub("exo_imu")
    convention = EXO_CONVENTION_LEFT if side == "left" else EXO_CONVENTION_RIGHT
    mounting = kin.random_rotation(rng=rng, max_deg=imu.num("mount_max_deg", lo=0, hi=45)) @ convention
    bias = _sensor.draw_bias(rng=rng, errors=imu_errors(imu))
    weak = pid in set(fc.list("weak_heel"))
    gain = uniform_in(rng, fc.range("weak_gain" if weak else "gain", lo=0.05, hi=20))
    fsr = _fsr.FsrModel(baseline=float(uniform_in(rng, fc.range("baseline", lo=0, hi=2000))), gain=float(gain),
                        noise_sd=fc.num("noise_sd", lo=0, hi=500), rise_s=fc.num("rise_s", lo=1e-4, hi=0.2),
                        fall_s=fc.num("fall_s", lo=1e-3, hi=0.3), asymptote=fc.num("asymptote", lo=1.0, hi=3.0))
    return StrokeParticipant(
        pid=pid, meta=meta, side=side, cycle_s=cycle,
        stance=float(uniform_in(rng, sc.range("stance_fraction", lo=0.4, hi=0.8))),
        heel_off=float(uniform_in(rng, sc.range("heel_off_fraction", lo=0.1, hi=0.6))),
        stride_m=float(uniform_in(rng, sc.range("stride_length_m", lo=0.2, hi=2.0))),
        scale=float(np.exp(rng.normal(0.0, sc.num("pitch_scale_sd", lo=0)))),
        offset_deg=float(uniform_in(rng, sc.range("pitch_offset_deg", lo=-20, hi=30))),
        pattern=pattern, conditions=conditions, hip=hip,
        sensor_c=body.sensor_c_left if side == "left" else body.sensor_c_right,
        mounting=mounting, bias=bias, fsr=fsr,
        fsr_peak=float(uniform_in(rng, fc.range("loading_peak", lo=0, hi=1))),
        standing_load=float(uniform_in(rng, fc.range("standing_load", lo=0.1, hi=1.5))),
    )


def raw_cycle_mean(*, seed: int, pid: str, cfg: Section) -> float:
    """The participant's drawn mean cycle duration (s), before the cohort re-centring."""
    sc = cfg.sub("stroke")
    lo, hi = sc.range("cycle_s_range", lo=0.5, hi=4.0)
    r = rng_for(seed, "stroke", pid, "cycle")
    return float(np.clip(r.normal(sc.num("cycle_s_mean", lo=0.5, hi=4.0), sc.num("cycle_s_between_sd", lo=0)), lo, hi))


def session_trials(*, part: StrokeParticipant, cfg: Section) -> list[tuple[str, int, str]]:
    """Recorded walking trials in order: (condition, k, trial id) — including missing ones."""
    n = cfg.sub("stroke").int("trials_per_condition", lo=1, hi=50)
    return [(c, k, f"{c}_T{k}") for c in part.meta["condition_order"] for k in range(1, n + 1)]


@dataclass
class ExoTrial:
    columns: dict[str, np.ndarray]
    cycles: dict[str, np.ndarray]
    truth: ThighTruth | None = None
    time_s: np.ndarray | None = None


def _exo_columns(*, ro: _sensor.Readout, fsr: np.ndarray, t_out: np.ndarray, crop: slice) -> dict[str, np.ndarray]:
    from gaittools.conventions import RAD_TO_DEG, STANDARD_GRAVITY_M_S2

    cols: dict[str, np.ndarray] = {"t_ms": np.round(t_out * 1000.0).astype(np.int64)}
    for i, ax in enumerate("xyz"):
        cols[f"acc_{ax}_g"] = np.round(ro.acc_m_s2[crop, i] / STANDARD_GRAVITY_M_S2, 4)
    for i, ax in enumerate("xyz"):
        cols[f"gyr_{ax}_dps"] = np.round(ro.gyr_rad_s[crop, i] * RAD_TO_DEG, 2)
    cols["pitch_deg"] = np.round(ro.pitch_rad[crop] * RAD_TO_DEG, 2)
    cols["fsr_heel"] = fsr[crop]
    return cols


def simulate_walk(*, seed: int, part: StrokeParticipant, condition: str, k: int, session_index: int,
                  n_session: int, cfg: Section, keep_truth: bool = False) -> ExoTrial:
    """One walking trial (``condition``, repetition ``k``) at 100 Hz; ``session_index`` is its place
    (0-based) among the session's ``n_session`` recorded walking trials (for the fatigue drift)."""
    sc = cfg.sub("stroke")
    trc = sc.sub("transient")
    rng = rng_for(seed, "stroke", part.pid, "trial", condition, k)
    dt = 1.0 / EXO_RATE_HZ
    ce = part.conditions[condition]
    fat = sc.sub("fatigue_per_trial")
    drift = session_index - 0.5 * (n_session - 1)
    t_mean = part.cycle_s * ce.duration * (1.0 + fat.num("duration", lo=-0.1, hi=0.1) * drift)
    range_f = part.scale * ce.range * (1.0 + fat.num("range", lo=-0.1, hi=0.1) * drift)
    stance = part.stance + ce.stance

    # --- how many heel strikes fit on the walkway
    phi_a = float(uniform_in(rng, trc.range("start_phase", lo=0.0, hi=0.95)))
    stop = float(uniform_in(rng, trc.range("stop_phase", lo=0.05, hi=0.95)))
    fs0, fs1 = trc.pair("duration_factors_start", lo=0.5, hi=3.0)
    fe0, fe1 = trc.pair("duration_factors_stop", lo=0.5, hi=3.0)
    ss0, ss1 = trc.pair("stride_factors_start", lo=0.1, hi=1.5)
    se0, se1 = trc.pair("stride_factors_stop", lo=0.1, hi=1.5)
    walkway = sc.num("walkway_m", lo=1.0, hi=100.0)
    stride_nom = part.stride_m * np.sqrt(ce.duration)
    rest = (1.0 - phi_a) * ss0 + ss1 + se0 + stop * se1
    n_hs = max(4, 3 + int(round(walkway / stride_nom - rest)))   # heel strikes 1..n_hs

    # --- timing knots: standing, partial first cycle, cycles 1..n_hs-1, partial last, standing
    stand0, stand1 = uniform_in(rng, sc.range("standing_s", lo=0.2, hi=10.0), size=2)
    durs = cycle_durations(rng=rng, n=n_hs + 1, mean_s=t_mean, cv=sc.num("cycle_cv", lo=0, hi=0.5),
                           rho=sc.num("cycle_rho", lo=0, hi=0.99))
    factors = np.ones(n_hs + 1)
    factors[0], factors[1], factors[n_hs - 1], factors[n_hs] = fs0, fs1, fe0, fe1
    seg = durs * factors
    seg[0] *= 1.0 - phi_a
    seg[n_hs] *= stop
    t_walk0 = stand0
    knot_t = np.concatenate([[-PAD_S, t_walk0], t_walk0 + np.cumsum(seg)])
    knot_phi = np.concatenate([[phi_a, phi_a], np.arange(1, n_hs + 1, dtype=float), [n_hs + stop]])
    t_walk1 = knot_t[-1]
    total = t_walk1 + stand1
    knot_t = np.concatenate([knot_t, [total + PAD_S]])
    knot_phi = np.concatenate([knot_phi, [n_hs + stop]])
    phase = Phase(knot_t, knot_phi)
    n_out = int(np.floor(total / dt)) + 1
    n_pad = int(round(PAD_S / dt))
    t = (np.arange(n_out + 2 * n_pad) - n_pad) * dt

    ramp = trc.num("ramp_cycles", lo=0.1, hi=5.0)
    env = walking_envelope(phi_start=phi_a, ramp_in=ramp, phi_stop=n_hs + stop, ramp_out=ramp)
    stride_vals = np.full(n_hs + 1, 1.0)
    stride_vals[0], stride_vals[1], stride_vals[n_hs - 1], stride_vals[n_hs] = ss0, ss1, se0, se1
    stride_vals *= np.exp(ar1(rng=rng, n=n_hs + 1, sd=sc.num("stride_cv", lo=0, hi=0.5),
                               rho=sc.num("cycle_process_rho", lo=0, hi=0.99)))
    knots_c = np.arange(n_hs + 1) + 0.5
    path = straight_path(distance_m=3.0 * walkway + 5.0, heading_rad=float(rng.uniform(-np.pi, np.pi)))
    probe = trajectory(t=t, phase=phase, path=path, hip=part.hip,
                       stride=smooth_process(knots_phi=knots_c, values=stride_vals), envelope=env, start_arc_m=1.0)
    walked = probe.arc_m[-1] - probe.arc_m[0]
    stride = smooth_process(knots_phi=knots_c, values=stride_vals * walkway / walked)
    tr = trajectory(t=t, phase=phase, path=path, hip=part.hip, stride=stride, envelope=env, start_arc_m=1.0)

    pat = part.pattern
    pattern = LegPattern(
        pitch_coefs=pat.pitch_coefs + ce.shape, abd_coefs=pat.abd_coefs, rot_coefs=pat.rot_coefs,
        stand_pitch_deg=pat.stand_pitch_deg, ext_reduction=pat.ext_reduction, flex_reduction=pat.flex_reduction,
        bump_kappa=pat.bump_kappa, warp_beta=float(np.clip(pat.warp_beta + ce.warp, -0.8, 0.8)),
        warp_center=pat.warp_center, circumduction_deg=pat.circumduction_deg * ce.circumduction,
    )
    s_vals = range_f * np.exp(ar1(rng=rng, n=n_hs + 1, sd=sc.num("cycle_scale_sd", lo=0),
                                  rho=sc.num("cycle_process_rho", lo=0, hi=0.99)))
    o_vals = part.offset_deg + ce.offset_deg + ar1(rng=rng, n=n_hs + 1, sd=sc.num("cycle_offset_sd_deg", lo=0),
                                                   rho=sc.num("cycle_process_rho", lo=0, hi=0.99))
    truth = thigh_truth(tr, pattern=pattern, phi_leg=tr.phi, scale=smooth_process(knots_phi=knots_c, values=s_vals),
                        offset=smooth_process(knots_phi=knots_c, values=o_vals), envelope=env, hip=part.hip,
                        left=part.side == "left", sensor_c=part.sensor_c)

    # --- events: heel strikes 1..n_hs, heel-offs and toe-offs
    hs_levels = np.arange(1, n_hs + 1, dtype=float)
    hs = knot_t[2:2 + n_hs].copy()
    ho_levels = np.concatenate([[max(part.heel_off, phi_a + 0.03)], hs_levels[:-1] + part.heel_off])
    ho = phase.crossing_times(ho_levels)
    to = phase.crossing_times(hs_levels[:-1] + stance)

    # --- FSR: loaded while standing (until the first heel-off), from each strike to its heel-off,
    #     and from the last strike to the end
    on = np.concatenate([[t[0] - 1.0], hs])
    off = np.concatenate([ho, [t[-1] + 10.0]])
    rises = np.concatenate([[False], np.ones(n_hs, bool)])
    mask = _fsr.loading_mask(t=t, on_s=on, off_s=off, rises=rises, rise_s=part.fsr.rise_s, fall_s=part.fsr.fall_s)
    tau = tr.phi - np.floor(tr.phi)
    level = tr.envelope * _fsr.stance_level(tau=tau, peak=part.fsr_peak) + (1.0 - tr.envelope) * part.standing_load
    fsr = _fsr.counts(rng=rng, load=mask * level, model=part.fsr)

    imu = cfg.sub("exo_imu")
    ro = _sensor.readout(rng=rng, t=t, f_c=truth.f_c, omega_c=truth.omega_c, pitch=truth.pitch, hs_s=hs,
                         r_sc=part.mounting, errors=imu_errors(imu), art=artifacts(cfg.sub("artifacts")),
                         bias=part.bias, activity=tr.envelope)
    crop = slice(n_pad, n_pad + n_out)
    t_out = t[crop] - t[crop][0]
    cols = _exo_columns(ro=ro, fsr=fsr, t_out=t_out, crop=crop)
    cycles = {
        "cycle": np.arange(n_hs - 1),
        "t_hs_s": hs[:-1],
        "t_next_hs_s": hs[1:],
        "t_toe_off_s": to,
    }
    out = ExoTrial(columns=cols, cycles=cycles)
    if keep_truth:
        out.truth = ThighTruth(**{f: getattr(truth, f)[crop] for f in truth.__dataclass_fields__})
        out.time_s = t_out
    return out


def simulate_static(*, seed: int, part: StrokeParticipant, cfg: Section, keep_truth: bool = False) -> ExoTrial:
    """The static standing trial: thigh near vertical with slow postural sway, heel loaded."""
    sc = cfg.sub("stroke")
    rng = rng_for(seed, "stroke", part.pid, "static")
    dt = 1.0 / EXO_RATE_HZ
    n = int(round(sc.num("static_s", lo=2.0, hi=120.0) / dt))
    t = np.arange(n) * dt
    f_sway = rng.uniform(0.15, 0.5, size=3)
    ph = rng.uniform(0, 2 * np.pi, size=3)
    amp = DEG_TO_RAD * sc.num("static_sway_deg", lo=0, hi=5) * np.array([1.0, 0.75, 0.75])
    ang = amp[:, None] * np.sin(2 * np.pi * f_sway[:, None] * t + ph[:, None])
    rate = amp[:, None] * 2 * np.pi * f_sway[:, None] * np.cos(2 * np.pi * f_sway[:, None] * t + ph[:, None])
    pitch = DEG_TO_RAD * part.pattern.stand_pitch_deg + ang[0]
    abd = DEG_TO_RAD * float(part.pattern.abd_coefs[0]) + ang[1]
    rot = DEG_TO_RAD * float(part.pattern.rot_coefs[0]) + ang[2]
    z = np.zeros(n)
    r_wc, w_w = kin.thigh_orientation(pitch=pitch, abd=abd, rot=rot, psi=z, pitch_rate=rate[0], abd_rate=rate[1],
                                      rot_rate=rate[2], psi_rate=z, left=part.side == "left")
    alpha = np.gradient(w_w, dt, axis=0)
    f_c = kin.specific_force_rigid(r_wc=r_wc, omega_w=w_w, alpha_w=alpha, a_hip_w=np.zeros((n, 3)),
                                   r_c=part.sensor_c)
    ro = _sensor.readout(rng=rng, t=t, f_c=f_c, omega_c=kin.body_rates(r_wc=r_wc, omega_w=w_w), pitch=pitch,
                         hs_s=np.zeros(0), r_sc=part.mounting, errors=imu_errors(cfg.sub("exo_imu")), art=None,
                         bias=part.bias)
    fsr = _fsr.counts(rng=rng, load=np.full(n, part.standing_load), model=part.fsr)
    cols = _exo_columns(ro=ro, fsr=fsr, t_out=t, crop=slice(0, n))
    return ExoTrial(columns=cols, cycles={})
