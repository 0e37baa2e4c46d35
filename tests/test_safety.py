"""Safety envelope and supervisor: saturation, geofence, NaN never passes (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.safety import Envelope, Geofence, Limits, Mode, Setpoint, Supervisor, saturate

LIM = Limits(max_speed=3.0, max_accel=2.5, max_vertical_speed=1.0, max_vertical_accel=1.5)
FENCE = Geofence(min=(-10.0, -10.0, -20.0), max=(10.0, 10.0, 0.0), margin=1.0, return_speed=1.0)
ENV = Envelope(LIM, FENCE)

anyfloat = st.floats(allow_nan=True, allow_infinity=True, width=64)
big = st.floats(-1e6, 1e6, allow_nan=False)
vec_any = st.lists(anyfloat, min_size=3, max_size=3).map(np.array)
vec_big = st.lists(big, min_size=3, max_size=3).map(np.array)
inside = st.tuples(st.floats(-9, 9), st.floats(-9, 9), st.floats(-19, -1)).map(np.array)


def check_limits(sp: Setpoint) -> None:
    assert sp.finite()
    if sp.velocity is not None:
        assert np.linalg.norm(sp.velocity) <= LIM.max_speed * (1 + 1e-9)
        assert abs(sp.velocity[2]) <= LIM.max_vertical_speed * (1 + 1e-9)
    if sp.acceleration is not None:
        assert np.linalg.norm(sp.acceleration) <= LIM.max_accel * (1 + 1e-9)
        assert abs(sp.acceleration[2]) <= LIM.max_vertical_accel * (1 + 1e-9)
    if sp.position is not None:
        assert np.all(sp.position >= FENCE.lo()) and np.all(sp.position <= FENCE.hi())


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(["velocity", "acceleration", "position", "position_velocity"]),
       a=vec_any, b=vec_any, p=vec_any, v=vec_any, hold=st.one_of(st.none(), vec_any))
def test_nothing_non_finite_or_over_the_limits_ever_passes(kind, a, b, p, v, hold):
    sp = Setpoint(kind, position=a if "position" in kind else None,
                  velocity=(b if kind == "position_velocity" else a) if "velocity" in kind else None,
                  acceleration=a if kind == "acceleration" else None)
    out, reasons = ENV.apply(sp, p, v, hold_position=hold)
    check_limits(out)
    if not sp.finite():
        assert "non-finite" in reasons


@settings(max_examples=200, deadline=None)
@given(w=vec_big, p=inside)
def test_velocity_saturation_keeps_direction(w, p):
    out, reasons = ENV.apply(Setpoint.vel(w), p, np.zeros(3))
    check_limits(out)
    far_from_walls = np.all(p - FENCE.lo() >= FENCE.margin) and np.all(FENCE.hi() - p >= FENCE.margin)
    if far_from_walls and np.linalg.norm(w) > 1e-6:
        # only scaled (vertical clip may turn it), never reversed
        assert float(np.dot(out.velocity, w)) >= 0
        if abs(w[2]) <= LIM.max_vertical_speed and np.linalg.norm(w) <= LIM.max_speed:
            assert out.velocity == pytest.approx(w) and not reasons


def test_saturate_examples():
    assert saturate(np.array([6.0, 8.0, 0.0]), 5.0, 1.0) == pytest.approx([3.0, 4.0, 0.0])
    assert saturate(np.array([0.0, 0.0, -4.0]), 5.0, 1.0) == pytest.approx([0.0, 0.0, -1.0])
    assert saturate(np.array([1.0, 0.0, 0.5]), 5.0, 1.0) == pytest.approx([1.0, 0.0, 0.5])


@settings(max_examples=200, deadline=None)
@given(p=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-60, 30)).map(np.array), w=vec_big)
def test_outside_the_fence_commands_back_inside(p, w):
    out, reasons = ENV.apply(Setpoint.vel(w), p, np.zeros(3))
    check_limits(out)
    if not FENCE.contains(p):
        assert "outside-fence" in reasons and out.kind == "velocity"
        target = np.clip(p, FENCE.lo() + FENCE.margin, FENCE.hi() - FENCE.margin)
        # moving along the setpoint brings the vehicle closer to the box
        assert np.linalg.norm(target - (p + 0.01 * out.velocity)) < np.linalg.norm(target - p)
        assert np.linalg.norm(out.velocity) <= FENCE.return_speed + 1e-9


def test_fence_band_slows_outward_velocity_to_zero_at_the_wall():
    wall = np.array([10.0, 0.0, -5.0])
    at_wall, _ = ENV.apply(Setpoint.vel([2.0, 1.0, 0.0]), wall, np.zeros(3))
    assert at_wall.velocity[0] == pytest.approx(0.0) and at_wall.velocity[1] == pytest.approx(1.0)
    half, r = ENV.apply(Setpoint.vel([2.0, 0.0, 0.0]), wall - [0.5, 0, 0], np.zeros(3))
    assert half.velocity[0] == pytest.approx(1.0) and "fence-band" in r
    inward, r = ENV.apply(Setpoint.vel([-2.0, 0.0, 0.0]), wall, np.zeros(3))
    assert inward.velocity[0] == pytest.approx(-2.0) and not r
    # acceleration towards the wall inside the band becomes a brake on the outward velocity
    acc, r = ENV.apply(Setpoint.acc([2.0, 0.0, 0.0]), wall - [0.2, 0, 0], np.array([1.5, 0.0, 0.0]))
    assert acc.acceleration[0] == pytest.approx(-1.5) and "fence-band" in r


def test_position_setpoints_are_clipped_into_the_fence():
    out, r = ENV.apply(Setpoint.pos([50.0, -3.0, -100.0]), np.array([0.0, 0.0, -5.0]), np.zeros(3))
    assert out.position == pytest.approx([10.0, -3.0, -20.0]) and "outside-fence" in r


def test_non_finite_setpoint_becomes_the_hold():
    p = np.array([1.0, 2.0, -5.0])
    out, r = ENV.apply(Setpoint.vel([math.nan, 0.0, 0.0]), p, np.zeros(3), hold_position=[2.0, 2.0, -5.0])
    assert r[0] == "non-finite" and out.kind == "velocity"
    assert out.velocity == pytest.approx([ENV.hold_kp * 1.0, 0.0, 0.0])
    # no position known either: zero velocity
    out, _ = ENV.apply(Setpoint.acc([math.inf, 0, 0]), np.full(3, math.nan), np.zeros(3))
    assert out.kind == "velocity" and np.all(out.velocity == 0)


def test_supervisor_bearing_loss_and_recovery_each_logged_once():
    s = Supervisor(bearing_loss_s=1.0, link_loss_s=3.0, min_neighbours=2, mode=Mode.FLYING)
    assert s.bearings(0.0, 1) is None  # short gap: keep flying
    assert s.bearings(0.9, 1) is None
    tr = s.bearings(1.0, 1)
    assert tr is not None and tr.new == Mode.HOLD_BEARINGS and "cannot be flown" in tr.reason
    assert s.bearings(1.1, 0) is None  # no second transition
    back = s.bearings(2.0, 3)
    assert back.new == Mode.FLYING and "valid neighbour bearings again" in back.reason
    assert s.bearings(3.0, 0) is None
    loss = s.bearings(4.0, 0)
    assert loss.new == Mode.HOLD_BEARINGS and loss.reason.startswith("bearing loss")
    assert [t.new for t in s.transitions] == [Mode.HOLD_BEARINGS, Mode.FLYING, Mode.HOLD_BEARINGS]


def test_supervisor_link_loss():
    s = Supervisor(bearing_loss_s=1.0, link_loss_s=3.0, mode=Mode.FLYING)
    assert s.link(0.0, 1.0) is None
    tr = s.link(1.0, 3.5)
    assert tr.new == Mode.LINK_LOST and "no HEARTBEAT" in tr.reason
    assert s.link(2.0, 10.0) is None  # once
    s2 = Supervisor(bearing_loss_s=1.0, link_loss_s=3.0, mode=Mode.FLYING)
    assert s2.link(0.0, math.nan).new == Mode.LINK_LOST  # never heard: lost


def test_supervisor_offboard_exit_rules():
    """In flight: a mode change right after a gap in our own stream is ours to undo (restart);
    one without such a gap, lasting > max(2 s, 2/3 link_loss_s), is a pilot's (left); a stall restarts."""
    s = Supervisor(bearing_loss_s=1.0, link_loss_s=6.0, mode=Mode.FLYING)
    s.begin_flight(100.0)
    assert s.offboard(0.0, 100.02, "OFFBOARD", False, 0.8) is None
    action, reason, tr = s.offboard(0.7, 100.72, "HOLD", False, 0.8)  # tick 0.7 s late, PX4 in HOLD
    assert action == "restart" and "gap in our own setpoint stream" in reason and tr.new == Mode.HANDSHAKE

    s = Supervisor(bearing_loss_s=1.0, link_loss_s=6.0, mode=Mode.FLYING)
    s.begin_flight(0.0)
    for k in range(1, 400):  # 20 ms ticks, the vehicle taken out of OFFBOARD from t = 1 s
        got = s.offboard(0.02 * k, 0.02 * k, "OFFBOARD" if k < 50 else "POSCTL", False, 0.8)
        if got is not None:
            break
    assert got[0] == "left" and "POSCTL" in got[1] and got[2] is None
    assert 0.02 * k - 1.0 == pytest.approx(4.0, abs=0.03)  # max(2, 2/3 * 6) s out of OFFBOARD
    assert s.mode == Mode.FLYING  # no transition: the stop action decides what to log

    s = Supervisor(bearing_loss_s=1.0, link_loss_s=3.0, mode=Mode.FLYING)
    s.begin_flight(0.0)
    action, reason, tr = s.offboard(0.02, 0.02, "OFFBOARD", True, 0.8)
    assert action == "restart" and "stalled > 0.8 s" in reason and s.mode == Mode.HANDSHAKE


def test_supervisor_undoes_the_failsafe_after_a_short_link_outage():
    """A link silent > 0.5 s (shorter than link_loss_s) starves PX4 too: an OFFBOARD exit within
    5 s after it is PX4's offboard-loss failsafe, re-entered; the same exit 6 s later is not."""
    s = Supervisor(bearing_loss_s=1.0, link_loss_s=3.0, mode=Mode.FLYING)
    s.begin_flight(0.0)
    assert s.offboard(0.02, 0.02, "OFFBOARD", False, 0.8, link_age=1.2) is None  # silent, still OFFBOARD
    action, reason, tr = s.offboard(0.04, 0.04, "RTL", False, 0.8, link_age=0.01)
    assert action == "restart" and "link outage" in reason and tr.new == Mode.HANDSHAKE
    s = Supervisor(bearing_loss_s=1.0, link_loss_s=3.0, mode=Mode.FLYING)
    s.begin_flight(0.0)
    assert s.offboard(0.02, 0.02, "OFFBOARD", False, 0.8, link_age=1.2) is None
    t = 0.02
    while t < 6.0:  # healthy 20 ms ticks for 6 s
        t += 0.02
        assert s.offboard(t, t, "OFFBOARD", False, 0.8, link_age=0.01) is None
    assert s.offboard(t + 0.02, t + 0.02, "POSCTL", False, 0.8, link_age=0.01) is None  # a pilot: counted, not undone
