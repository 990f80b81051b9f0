"""Functional IMU alignment: basis properties, recovery of known rotations, the sign rule."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from gaittools.align import (
    AlignmentError,
    FunctionalBasis,
    _basis_from_vectors,
    _pitch_corrected_gravity,
    _pitch_rate,
    apply_alignment,
    participant_rotations,
    reference_basis,
    rotation_error_deg,
    rotation_to_reference,
)
from gaittools.conventions import ACC_CHANNELS, CHANNELS, GYR_CHANNELS, STANDARD_GRAVITY_M_S2, STATIC_TRIAL

HALF_TURN_ABOUT_SUPERIOR = np.diag([1.0, -1.0, -1.0])
"""A left-side device relative to a right-side one: rotated by pi about the canonical x axis."""
ALIGN_PARAMS = {
    "nominal_flexion_axis": {"nonan": [0.0, 1.0, 0.0], "exo": [0.0, 1.0, 0.0]},
    "min_pitch_corr": 0.5,
    "on_sign_disagreement": "error",
    "reference": {"g_source": "pitch_corrected_cycles", "pitch_max_deg": 5.0, "gyro_max_rad_s": 2.5,
                  "min_samples": 20},
}


def _walk(rng, *, n=1500, side="right", cycle_s=1.1, coupling=0.0):
    """A thigh walking trial in the canonical frame: pitch (rad), gyro (rad/s), specific force.

    Flexion is about +y for both legs; the frontal (about z) and transverse (about x) rotations of
    a left leg are mirrored. ``coupling`` (rad/s) adds frontal/transverse rotation in phase with
    the flexion rate, which tilts the principal axis away from the flexion axis. Noise on every channel.
    """
    t = np.arange(n) * 0.01
    ph = 2 * np.pi * t / cycle_s
    pitch = 0.05 + 0.35 * np.sin(ph) + 0.06 * np.sin(2 * ph + 0.7)
    w_y = np.gradient(pitch, 0.01)
    w_x = 0.5 * np.sin(ph) + 0.5 * coupling * np.cos(ph)  # internal/external rotation
    w_z = 0.6 * np.sin(ph) - coupling * np.cos(ph)  # ab/adduction
    if side == "left":
        w_x, w_z = -w_x, -w_z
    gyr = np.column_stack([w_x, w_y, w_z]) + rng.normal(scale=0.05, size=(n, 3))
    # "up" seen by a thigh flexed by pitch (rotated by +pitch about +y): turned by -pitch about y
    acc = STANDARD_GRAVITY_M_S2 * np.column_stack([np.cos(pitch), np.zeros(n), np.sin(pitch)])
    acc += rng.normal(scale=0.3, size=(n, 3))
    return pitch + rng.normal(scale=0.005, size=n), gyr, acc


def _static(rng, n=300):
    acc = np.tile([STANDARD_GRAVITY_M_S2, 0.0, 0.0], (n, 1)) + rng.normal(scale=0.05, size=(n, 3))
    return acc


def _fit(static_acc, gyr, pitch, side, **kw):
    return FunctionalBasis(**kw).fit(static_acc=static_acc, walk_gyr=gyr, side=side,
                                     walk_pitch_rate=None if pitch is None else _pitch_rate(pitch=pitch))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_basis_and_rotation_are_orthonormal_with_det_plus_one(seed):
    rng = np.random.default_rng(seed)
    g = rng.normal(size=3)
    p = rng.normal(size=3)
    if np.linalg.norm(np.cross(g / np.linalg.norm(g), p / np.linalg.norm(p))) < 0.6:
        p = np.cross(g, rng.normal(size=3))
    b = _basis_from_vectors(g=g, p=p)
    np.testing.assert_allclose(b.T @ b, np.eye(3), atol=1e-12)
    assert np.linalg.det(b) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(b[:, 0], g / np.linalg.norm(g), atol=1e-12)
    assert np.dot(b[:, 1], p) > 0  # e_y is p made orthogonal to g, same sense
    b2 = _basis_from_vectors(g=rng.normal(size=3) + 5 * np.array([1, 0, 0]), p=[0.0, 1.0, 0.0])
    r = rotation_to_reference(b2, b)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


def test_canonical_right_thigh_has_identity_basis():
    rng = np.random.default_rng(1)
    pitch, gyr, _ = _walk(rng)
    fb = _fit(_static(rng), gyr, pitch, "right")
    assert rotation_error_deg(fb.basis_, np.eye(3)) < 2.0
    assert fb.signs_agree_ is True and fb.pitch_corr_ > 0.9


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("seed", [2, 3, 4, 5])
def test_known_random_rotation_is_undone_within_2_deg(side, seed):
    """A reference trial (realistic frontal/flexion coupling), rotated by a known random mounting,
    and for a left-side device also by the half-turn about the superior axis."""
    rng = np.random.default_rng(seed)
    pitch_r, gyr_r, _ = _walk(rng, coupling=0.3)
    static_r = _static(rng)
    ref = _fit(static_r, gyr_r, pitch_r, "right")
    mount = Rotation.random(random_state=seed).as_matrix()  # device-from-canonical, right side
    nominal = mount @ np.array([0.0, 1.0, 0.0])  # where canonical +y lands for a right-side device
    if side == "left":
        mount = mount @ HALF_TURN_ABOUT_SUPERIOR
    tgt = _fit(static_r @ mount.T, gyr_r @ mount.T, pitch_r, side, nominal_flexion_axis=nominal)
    rot = rotation_to_reference(ref.basis_, tgt.basis_)
    assert rotation_error_deg(rot, mount.T) < 2.0
    assert tgt.signs_agree_ is True
    # applied to the device signals, R recovers the reference-frame signals
    aligned = (gyr_r @ mount.T) @ rot.T
    np.testing.assert_allclose(aligned, gyr_r, atol=1e-6)
    # a fresh trial of the same gait (other noise) through a rotated device: still < 2 deg
    pitch_t, gyr_t, _ = _walk(rng, coupling=0.3)
    tgt2 = _fit(_static(rng) @ mount.T, gyr_t @ mount.T, pitch_t, side, nominal_flexion_axis=nominal)
    assert rotation_error_deg(rotation_to_reference(ref.basis_, tgt2.basis_), mount.T) < 2.0


def test_mirrored_frontal_motion_of_the_other_leg_is_not_undone():
    """Frame recovery is exact, but a left leg's mirrored frontal/transverse motion tilts its principal
    axis the other way: the residual is gait, not sensor frame, and alignment cannot remove it."""
    rng = np.random.default_rng(13)
    pitch_r, gyr_r, _ = _walk(rng, coupling=0.4)
    ref = _fit(_static(rng), gyr_r, pitch_r, "right")
    left_device = HALF_TURN_ABOUT_SUPERIOR
    pitch_l, gyr_l, _ = _walk(rng, side="left", coupling=0.4)
    tgt = _fit(_static(rng) @ left_device.T, gyr_l @ left_device.T, pitch_l, "left")
    err = rotation_error_deg(rotation_to_reference(ref.basis_, tgt.basis_), left_device.T)
    tilt = np.degrees(np.arccos(abs(ref.p_[1])))  # the reference axis' tilt away from +y
    assert tilt > 2.0
    assert err == pytest.approx(2 * tilt, rel=0.25)
    # without coupling (frontal motion uncorrelated with flexion) the mirrored leg aligns exactly
    pitch_l, gyr_l, _ = _walk(rng, side="left")
    tgt = _fit(_static(rng) @ left_device.T, gyr_l @ left_device.T, pitch_l, "left")
    pitch_r0, gyr_r0, _ = _walk(rng)
    ref0 = _fit(_static(rng), gyr_r0, pitch_r0, "right")
    assert rotation_error_deg(rotation_to_reference(ref0.basis_, tgt.basis_), left_device.T) < 2.0


def test_wrong_side_is_caught_by_the_pitch_check():
    rng = np.random.default_rng(6)
    pitch, gyr, _ = _walk(rng, side="left")
    left_device = HALF_TURN_ABOUT_SUPERIOR
    static = _static(rng) @ left_device.T
    with pytest.raises(AlignmentError, match="disagree"):
        _fit(static, gyr @ left_device.T, pitch, "right")  # table says right, device is on the left
    with pytest.warns(UserWarning, match="keeping the side rule"):
        fb = _fit(static, gyr @ left_device.T, pitch, "right", on_sign_disagreement="warn")
    assert fb.signs_agree_ is False and fb.sign_by_pitch_ == -fb.sign_by_side_
    fb = _fit(static, gyr @ left_device.T, pitch, "left")
    assert fb.signs_agree_ is True


def test_missing_or_unusable_pitch_is_inconclusive_not_an_error():
    rng = np.random.default_rng(7)
    pitch, gyr, _ = _walk(rng)
    fb = _fit(_static(rng), gyr, None, "right")
    assert fb.pitch_corr_ is None and fb.signs_agree_ is None
    fb = _fit(_static(rng), gyr, rng.normal(size=pitch.size), "right")  # gimbal-locked noise
    assert fb.sign_by_pitch_ is None and fb.signs_agree_ is None


def test_bad_inputs_raise_clear_errors():
    rng = np.random.default_rng(8)
    pitch, gyr, _ = _walk(rng)
    with pytest.raises(AlignmentError, match="nominal flexion axis"):
        _fit(_static(rng), gyr, pitch, "right", nominal_flexion_axis=[0.0, 0.0, 1.0])
    with pytest.raises(AlignmentError, match="side"):
        _fit(_static(rng), gyr, pitch, "middle")
    with pytest.raises(AlignmentError, match="NaN"):
        _fit(np.full((10, 3), np.nan), gyr, pitch, "right")
    # a "static" trial whose gravity lies along the rotation axis
    with pytest.raises(AlignmentError, match="from the gravity direction"):
        _fit(np.tile([0.0, 9.8, 0.0], (50, 1)), gyr, pitch, "right")
    with pytest.raises(AlignmentError, match="on_sign_disagreement"):
        _fit(_static(rng), gyr, pitch, "right", on_sign_disagreement="ignore")


def _table(rng, *, participant, trials, side="right", mount=np.eye(3), split="train", static=False):
    frames = []
    if static:
        acc = _static(rng) @ mount.T
        df = pd.DataFrame(acc, columns=list(ACC_CHANNELS))
        df[list(GYR_CHANNELS)] = rng.normal(scale=0.01, size=(len(df), 3))
        df["pitch"] = 0.0
        df["trial"], df["trial_index"], df["retained"] = STATIC_TRIAL, 0, False
        frames.append(df)
    for k in range(trials):
        pitch, gyr, acc = _walk(rng, side=side)
        df = pd.DataFrame(acc @ mount.T, columns=list(ACC_CHANNELS))
        df[list(GYR_CHANNELS)] = gyr @ mount.T
        df["pitch"] = pitch
        df["trial"], df["trial_index"], df["retained"] = f"T{k + 1}", k + 1, True
        frames.append(df)
    out = pd.concat(frames, ignore_index=True)
    out["participant"], out["side"], out["split"] = participant, side, split
    out["time_s"] = out.groupby("trial").cumcount() * 0.01
    return out[["participant", "trial", "trial_index", "split", "side", "time_s", *CHANNELS, "retained"]]


def test_reference_basis_and_cohort_rotations():
    rng = np.random.default_rng(9)
    nonan = pd.concat([_table(rng, participant=f"S00{i}", trials=2) for i in range(1, 4)]
                      + [_table(rng, participant="S009", trials=1, split="val",
                                mount=Rotation.from_euler("z", 40, degrees=True).as_matrix())],
                      ignore_index=True)
    basis, diag = reference_basis(nonan, ALIGN_PARAMS)
    assert diag["participants"] == ["S001", "S002", "S003"]  # the val participant is not used
    assert diag["g_source"] == "pitch_corrected_cycles"
    assert rotation_error_deg(basis, np.eye(3)) < 2.0
    # the uncorrected whole-cycle mean is tilted by the mean pitch (here 0.05 rad = 2.9 deg)
    assert diag["angle_to_chosen_g_deg"]["whole_cycles"] == pytest.approx(np.degrees(0.05), abs=0.7)
    for source in ("whole_cycles", "quasi_static"):
        params = {**ALIGN_PARAMS, "reference": {**ALIGN_PARAMS["reference"], "g_source": source}}
        b, d = reference_basis(nonan, params)
        assert d["g"] == d["g_candidates_mean"][source]
    with pytest.raises(AlignmentError, match="g_source"):
        reference_basis(nonan, {**ALIGN_PARAMS, "reference": {**ALIGN_PARAMS["reference"], "g_source": "x"}})

    # one device type (nominal flexion axis = where canonical +y lands on a right-side device),
    # worn on the left by S01 (half-turn about superior, plus its own strap offset) and the right by S02
    device = Rotation.random(random_state=12).as_matrix()
    strap = Rotation.from_euler("xyz", [8, -5, 12], degrees=True).as_matrix()
    mounts = {"S01": (device @ HALF_TURN_ABOUT_SUPERIOR @ strap, "left"), "S02": (device, "right")}
    params = {**ALIGN_PARAMS, "nominal_flexion_axis": {"nonan": [0, 1, 0], "exo": (device @ [0, 1, 0]).tolist()}}
    exo = pd.concat([_table(rng, participant=p, trials=3, side=s, mount=m, split="stroke", static=True)
                     for p, (m, s) in mounts.items()], ignore_index=True)
    rots = participant_rotations(exo, basis, params)
    for pid, (mount, _side) in mounts.items():
        assert rots[pid]["walk_trial"] == "T1"
        assert rotation_error_deg(np.asarray(rots[pid]["R"]), mount.T) < 2.0
        assert rots[pid]["signs_agree"] is True
    aligned = apply_alignment(exo, {p: r["R"] for p, r in rots.items()})
    assert aligned["pitch"].equals(exo["pitch"])
    s01 = aligned["participant"] == "S01"
    # aligned static trial of a left-side device reads +g on the canonical superior axis
    st_rows = s01 & (aligned["trial"] == STATIC_TRIAL)
    assert aligned.loc[st_rows, "acc_x"].mean() == pytest.approx(STANDARD_GRAVITY_M_S2, rel=0.01)
    with pytest.raises(KeyError, match="S02"):
        apply_alignment(exo, {"S01": rots["S01"]["R"]})


def test_pitch_correction_recovers_the_vertical_thigh_reading():
    rng = np.random.default_rng(14)
    mount = Rotation.random(random_state=14).as_matrix()
    pitch = 0.15 + 0.35 * np.sin(np.linspace(0, 40 * np.pi, 4000))  # mean flexion 8.6 deg
    up = STANDARD_GRAVITY_M_S2 * np.column_stack([np.cos(pitch), np.zeros_like(pitch), np.sin(pitch)])
    acc = (up + rng.normal(scale=0.5, size=up.shape)) @ mount.T
    g = _pitch_corrected_gravity(acc=acc, pitch=pitch, p=mount[:, 1])
    angle = np.degrees(np.arccos(np.clip(g @ mount[:, 0], -1, 1)))
    assert angle < 0.5
    raw = acc.mean(axis=0) / np.linalg.norm(acc.mean(axis=0))
    assert np.degrees(np.arccos(raw @ mount[:, 0])) > 5.0


def test_only_the_first_walking_trial_and_the_static_trial_determine_r():
    rng = np.random.default_rng(10)
    exo = _table(rng, participant="S01", trials=3, split="stroke", static=True)
    base = participant_rotations(exo, np.eye(3), ALIGN_PARAMS)["S01"]["R"]
    later = exo["trial_index"] > 1
    changed = exo.copy()
    changed.loc[later, list(GYR_CHANNELS)] = rng.normal(size=(int(later.sum()), 3))
    assert participant_rotations(changed, np.eye(3), ALIGN_PARAMS)["S01"]["R"] == base
