"""The role policy (offboard/daemon/policy.py) as a pure function: which setpoint each role asks
for in each mode, the 2 m position-hold range, the vehicle capability, bearing_pd's integrator."""

import numpy as np
import pytest

from offboard.daemon.policy import LEADER_POSITION_RANGE_M, Policy, Situation, State, after_envelope, decide
from offboard.safety import Envelope, Mode

ENV = Envelope(hold_kp=0.5)
P = np.array([1.0, 1.0, -5.0])
V = np.array([0.2, 0.0, 0.0])


def leader(**kw) -> Policy:
    return Policy(is_leader=True, envelope=ENV, leader_kp=0.8, start_position=np.array([0.0, 0.0, -5.0]), **kw)


def follower(**kw) -> Policy:
    return Policy(is_leader=False, envelope=ENV, **kw)


def test_leader_waits_at_its_start_with_px4_position_hold_when_near():
    sp, st = decide(leader(), Situation(Mode.WAIT_START, P, V), State())
    assert np.linalg.norm(P - [0, 0, -5]) < LEADER_POSITION_RANGE_M
    assert sp.kind == "position_velocity" and np.allclose(sp.position, [0, 0, -5]) and np.all(sp.velocity == 0)
    far = np.array([5.0, 0.0, -5.0])
    sp, _ = decide(leader(), Situation(Mode.WAIT_START, far, V), st)
    assert sp.kind == "velocity" and np.allclose(sp.velocity, 0.8 * (np.array([0, 0, -5.0]) - far))


@pytest.mark.parametrize("pol", [leader(position_setpoints=False), leader(leader_setpoint="velocity")])
def test_velocity_only_vehicles_and_the_velocity_option_never_get_position_setpoints(pol):
    for mode in (Mode.WAIT_START, Mode.FLYING):
        sp, _ = decide(pol, Situation(mode, P, V, p_ref=P + 0.1, v0=np.array([1.0, 0, 0])), State())
        assert sp.kind == "velocity"
    sp, _ = decide(pol, Situation(Mode.FLYING, P, V, p_ref=P + [0.5, 0, 0], v0=np.array([1.0, 0, 0])), State())
    assert np.allclose(sp.velocity, [1.0 + 0.8 * 0.5, 0, 0])


def test_flying_leader_tracks_p_ref_with_position_and_velocity_within_range():
    v0 = np.array([0.5, 0.0, 0.0])
    sp, _ = decide(leader(), Situation(Mode.FLYING, P, V, p_ref=P + [1.9, 0, 0], v0=v0), State())
    assert sp.kind == "position_velocity" and np.allclose(sp.position, P + [1.9, 0, 0]) and np.allclose(sp.velocity, v0)
    sp, _ = decide(leader(), Situation(Mode.FLYING, P, V, p_ref=P + [2.1, 0, 0], v0=v0), State())
    assert sp.kind == "velocity" and np.allclose(sp.velocity, v0 + 0.8 * np.array([2.1, 0, 0]))
    nan = np.full(3, np.nan)  # unknown own position: never a position setpoint
    sp, _ = decide(leader(), Situation(Mode.FLYING, nan, V, p_ref=P, v0=v0), State())
    assert sp.kind == "velocity"


def test_holds_go_to_the_hold_point_through_the_envelope_hold():
    hold = P + [1.0, 0, 0]
    for pol in (follower(), leader()):
        sp, _ = decide(pol, Situation(Mode.HOLD_BEARINGS, P, V, hold=hold), State())
        assert sp.kind == "velocity" and np.allclose(sp.velocity, [0.5, 0, 0])
    sp, _ = decide(follower(), Situation(Mode.WAIT_START, P, V, hold=None), State())
    assert np.allclose(sp.velocity, 0)  # no hold point yet: hold where it is


def test_follower_setpoint_kinds():
    u, vc = np.array([0.3, 0.0, -0.1]), np.array([1.0, 1.0, 0.0])
    sp, _ = decide(follower(follower_setpoint="acceleration"), Situation(Mode.FLYING, P, V, 0.02, u=u, velocity_command=vc), State())
    assert sp.kind == "acceleration" and np.allclose(sp.acceleration, u)
    sp, st = decide(follower(), Situation(Mode.FLYING, P, V, 0.02, u=u, velocity_command=vc), State())
    assert sp.kind == "velocity" and np.allclose(sp.velocity, vc) and st.v_cmd is None


def test_bearing_pd_integrates_its_acceleration_and_winds_back_to_what_was_sent():
    u = np.array([1.0, 0.0, 0.0])
    pol, st = follower(), State()
    for _ in range(3):
        sp, st = decide(pol, Situation(Mode.FLYING, P, V, 0.1, u=u), st)
    assert np.allclose(st.v_cmd, V + 3 * 0.1 * u) and np.allclose(sp.velocity, st.v_cmd)
    safe, _ = ENV.apply(sp.__class__.vel([9.0, 0, 0]), P, V)  # saturated by the envelope
    st = after_envelope(st, safe)
    assert np.allclose(st.v_cmd, safe.velocity) and np.linalg.norm(st.v_cmd) <= ENV.limits.max_speed + 1e-9
    sp, st2 = decide(pol, Situation(Mode.FLYING, np.full(3, np.nan), np.full(3, np.nan), 0.1, u=u), State())
    assert np.allclose(st2.v_cmd, 0.1 * u)  # unknown velocity: the integrator starts from zero
    assert after_envelope(State(), safe).v_cmd is None  # nothing to wind back without an integrator
