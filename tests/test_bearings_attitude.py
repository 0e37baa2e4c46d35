"""Quaternion utilities (wxyz, body FRD -> NED) and the attitude ring buffer."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.core import rotation as att
from offboard.core.rotation import AttitudeHistory


def test_yaw_90_maps_body_forward_to_east():
    q = att.from_yaw(np.pi / 2)
    np.testing.assert_allclose(att.rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(att.rotate(q, [0.0, 1.0, 0.0]), [-1.0, 0.0, 0.0], atol=1e-12)  # right -> south
    np.testing.assert_allclose(att.rotate_inverse(q, [0.0, 1.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-12)


def test_pitch_up_points_forward_axis_up():
    q = att.from_euler(0.0, np.pi / 2, 0.0)
    np.testing.assert_allclose(att.rotate(q, [1.0, 0.0, 0.0]), [0.0, 0.0, -1.0], atol=1e-12)  # up is -z in NED


@settings(max_examples=50, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_round_trip_and_dcm_is_rotation(roll, pitch, yaw):
    q = att.from_euler(roll, pitch, yaw)
    np.testing.assert_allclose(att.to_euler(q), [roll, pitch, yaw], atol=1e-9)
    R = att.to_dcm(q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # R equals Rz(yaw) Ry(pitch) Rx(roll), the aerospace ZYX convention
    cz, sz, cy, sy, cx, sx = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    np.testing.assert_allclose(R, Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(att.to_dcm(att.multiply(q, att.conjugate(q))), np.eye(3), atol=1e-12)


def test_slerp_midpoint_and_shorter_arc():
    q0, q1 = att.from_yaw(0.0), att.from_yaw(np.pi / 2)
    np.testing.assert_allclose(att.to_euler(att.slerp(q0, q1, 0.5))[2], np.pi / 4, atol=1e-12)
    # -q1 is the same rotation: the interpolation must not take the long way round
    np.testing.assert_allclose(att.to_euler(att.slerp(q0, -q1, 0.5))[2], np.pi / 4, atol=1e-12)
    np.testing.assert_allclose(att.slerp(q0, q0, 0.3), q0, atol=1e-12)


def test_history_interpolates_and_refuses_outside_span():
    h = AttitudeHistory(maxlen=8, tolerance_s=0.05)
    assert h.at(0.0) is None
    for k in range(5):
        assert h.add(10.0 + k, att.from_yaw(0.1 * k))
    assert att.to_euler(h.at(11.5))[2] == pytest.approx(0.15)
    assert att.to_euler(h.at(10.0))[2] == pytest.approx(0.0, abs=1e-12)
    assert att.to_euler(h.at(14.04))[2] == pytest.approx(0.4)  # held within the tolerance
    assert att.to_euler(h.at(9.96))[2] == pytest.approx(0.0, abs=1e-12)
    assert h.at(14.06) is None and h.at(9.9) is None and h.at(float("nan")) is None
    q, ok = h.at_many([9.0, 12.25, 20.0])
    assert ok.tolist() == [False, True, False]
    assert att.to_euler(q[1])[2] == pytest.approx(0.225)


def test_history_ring_wraps_and_rejects_bad_samples():
    h = AttitudeHistory(maxlen=4)
    for k in range(10):
        h.add(float(k), att.from_yaw(0.01 * k))
    assert len(h) == 4 and h.span == (6.0, 9.0)
    assert h.at(5.0) is None
    assert not h.add(8.5, att.IDENTITY)  # older than the newest sample
    assert not h.add(11.0, [0.0, 0.0, 0.0, 0.0])
    assert not h.add(11.0, [np.nan, 0.0, 0.0, 1.0])
    assert h.rejected == 3 and h.latest()[0] == 9.0
    assert h.add(12.0, [2.0, 0.0, 0.0, 0.0])  # normalised on the way in
    np.testing.assert_allclose(h.latest()[1], att.IDENTITY)


def test_enu_to_ned_swaps_and_flips_and_is_its_own_inverse():
    v = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, -6.0]])
    ned = att.enu_to_ned(v)
    assert ned.tolist() == [[2.0, 1.0, -3.0], [0.5, -4.0, 6.0]]
    assert np.array_equal(att.ned_to_enu(ned), v)
    assert np.array_equal(att.ENU_TO_NED @ v.T, ned.T)
