"""The trustworthy sagittal angle: consistency check and the causal complementary filter."""

from __future__ import annotations

import numpy as np
import pytest

from gaittools.conventions import STANDARD_GRAVITY_M_S2 as G
from gaittools.pitch import (
    ComplementaryPitch,
    complementary_pitch,
    pitch_consistency,
    trustworthy_pitch,
)


def _walk(n=3000, dt=0.01, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    theta = 0.1 + 0.4 * np.sin(2 * np.pi * t / 1.1) + 0.1 * np.sin(4 * np.pi * t / 1.1 + 1.0)
    dtheta = np.gradient(theta, dt)
    gyr = np.column_stack([0.3 * rng.standard_normal(n), dtheta, 0.3 * rng.standard_normal(n)])
    gyr[:, 1] += 0.01 * rng.standard_normal(n) + 0.02  # noise and a gyro bias (rad/s)
    acc = G * np.column_stack([np.cos(theta), np.zeros(n), np.sin(theta)])
    acc += 2.0 * rng.standard_normal((n, 3))  # linear acceleration of walking, as noise
    return t, theta, acc, gyr


def test_complementary_filter_tracks_the_true_angle():
    _, theta, acc, gyr = _walk()
    est = complementary_pitch(acc, gyr)
    err = np.degrees(est[500:] - theta[500:])
    assert np.sqrt(np.mean(err**2)) < 3.0
    # the accelerometer tilt alone is far noisier: the filter is doing the work
    tilt = np.arctan2(acc[:, 2], acc[:, 0])
    assert np.sqrt(np.mean(np.degrees(tilt[500:] - theta[500:]) ** 2)) > 2 * np.sqrt(np.mean(err**2))


def test_complementary_filter_is_causal_and_matches_streaming():
    _, _, acc, gyr = _walk(n=600)
    full = complementary_pitch(acc, gyr)
    part = complementary_pitch(acc[:300], gyr[:300])
    np.testing.assert_array_equal(full[:300], part)  # the future changes nothing in the past
    stream = ComplementaryPitch()
    online = np.array([stream.step(a, w) for a, w in zip(acc, gyr)])
    np.testing.assert_allclose(online, full, atol=1e-10)


def test_consistency_check_accepts_a_good_pitch_and_rejects_a_broken_one():
    _, theta, acc, gyr = _walk()
    good = theta + np.radians(5.0) + np.radians(0.2) * np.random.default_rng(1).standard_normal(theta.size)
    assert pitch_consistency(good, gyr[:, 1]).passed
    locked = np.radians(88.0) + np.radians(2.0) * np.sin(np.linspace(0, 40, theta.size) ** 1.3)
    assert not pitch_consistency(locked, gyr[:, 1]).passed
    assert not pitch_consistency(-theta, gyr[:, 1]).passed  # flipped sign
    frozen = np.full_like(theta, 0.3)
    check = pitch_consistency(frozen, gyr[:, 1])
    assert not check.passed and np.isnan(check.correlation)


def test_trustworthy_pitch_takes_both_paths():
    _, theta, acc, gyr = _walk()
    kept, rep = trustworthy_pitch(acc, gyr, theta)
    assert rep["source"] == "logged" and kept is not None
    np.testing.assert_array_equal(kept, theta)
    noise = np.random.default_rng(2).uniform(-1, 1, theta.size)
    fixed, rep = trustworthy_pitch(acc, gyr, noise)
    assert rep["source"] == "complementary" and "failed" in rep["reason"]
    assert np.sqrt(np.mean(np.degrees(fixed[500:] - theta[500:]) ** 2)) < 3.0
    absent, rep = trustworthy_pitch(acc, gyr, None)
    assert rep["source"] == "complementary" and "no pitch" in rep["reason"]


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        complementary_pitch(np.zeros((10, 2)), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="samples"):
        complementary_pitch(np.ones((10, 3)), np.zeros((9, 3)))
    with pytest.raises(ValueError, match="time_constant_s"):
        complementary_pitch(np.ones((10, 3)), np.zeros((10, 3)), time_constant_s=0)
