"""The conventions module: phase encoding, wrap-around, targets, the canonical frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaittools import conventions as C


def test_channel_and_target_order():
    assert C.CHANNELS == ("acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z", "pitch")
    assert C.TARGETS == ("sin", "cos", "tau_dot")
    assert C.WINDOW_SAMPLES == 120 and C.SAMPLING_RATE_HZ == 100.0
    assert set(C.CHANNEL_UNITS) == set(C.CHANNELS)


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-50, max_value=50, allow_nan=False))
def test_decode_inverts_encode_modulo_one(tau):
    s, c = C.encode_phase(np.array([tau]))
    back = C.decode_phase(s, c)[0]
    assert 0.0 <= back < 1.0
    d = abs(back - (tau % 1.0))
    assert min(d, 1 - d) < 1e-9


def test_decode_wraps_at_the_cycle_boundary():
    s, c = C.encode_phase(np.array([0.0, 0.25, 0.5, 0.75, 0.99, 1.0, -0.01]))
    tau = C.decode_phase(s, c)
    np.testing.assert_allclose(tau[:5], [0.0, 0.25, 0.5, 0.75, 0.99], atol=1e-12)
    assert tau[5] == pytest.approx(0.0, abs=1e-12)  # a full cycle is phase 0, never 1.0
    assert tau[6] == pytest.approx(0.99, abs=1e-12)
    # sin leads: at a quarter cycle sin = 1, cos = 0 (the [sin, cos] order, not [cos, sin])
    assert s[1] == pytest.approx(1.0) and c[1] == pytest.approx(0.0, abs=1e-12)


def test_phase_targets_from_heel_strikes():
    t = np.arange(0, 3.0, 0.01)
    hs = np.array([0.5, 1.5, 2.5])
    out = C.phase_targets(t, hs)
    inside = (t >= 0.5 - 1e-12) & (t < 2.5 - 1e-9)
    assert np.all(out["cycle"][~inside] == -1)
    assert np.all(np.isnan(out["tau"][~inside]))
    assert set(out["cycle"][inside]) == {0, 1}
    i = np.searchsorted(t, 1.25 - 1e-9)
    assert out["tau"][i] == pytest.approx(0.75)
    assert out["tau_dot"][i] == pytest.approx(1.0)
    np.testing.assert_allclose(out["sin"][inside] ** 2 + out["cos"][inside] ** 2, 1.0)


def test_phase_targets_rejects_unsorted_heel_strikes():
    with pytest.raises(ValueError, match="strictly increasing"):
        C.phase_targets(np.arange(10) * 0.01, np.array([0.05, 0.02]))


def test_canonical_frame_is_right_handed_and_flexion_is_positive_about_y():
    axes = C.CANONICAL_AXES_IN_WORLD
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    # flexion moves the knee (below the hip, world -Z) forward (+X): a positive rotation about the
    # canonical y axis (expressed in world coordinates) must do exactly that.
    y_world = axes[1]
    knee = np.array([0.0, 0.0, -1.0])
    small = 1e-3
    moved = knee + small * np.cross(y_world, knee)
    assert moved[0] > 0
