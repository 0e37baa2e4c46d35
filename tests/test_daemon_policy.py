"""The role policy (offboard/daemon/policy.py) as a pure function: which setpoint each role asks
for in each mode, the 2 m position-hold range, the vehicle capability, bearing_pd's integrator."""

import numpy as np
import pytest

from offboard.daemon.policy import LEADER_POSITION_RANGE_M, Policy, Situation, State, after_envelope, decide
from offboard.safety import Envelope, Mode

ENV = Envelope(hold_kp=0.5)
P = np.array([1.0, 1.0, -5.0])
V = np.array([0.2, 0.0, 0.0])
LONG_DT = 10.0  # a tick long enough for the leader's ramp to reach its law's command at once


def leader(**kw) -> Policy:
    return Policy(is_leader=True, envelope=ENV, leader_kp=0.8, start_position=np.array([0.0, 0.0, -5.0]), **kw)


def follower(**kw) -> Policy:
    return Policy(is_leader=False, envelope=ENV, **kw)


def test_leader_waits_at_its_start_with_px4_position_hold_when_near():
    sp, st = decide(leader(), Situation(Mode.WAIT_START, P, V), State())
    assert np.linalg.norm(P - [0, 0, -5]) < LEADER_POSITION_RANGE_M
    assert sp.kind == "position_velocity" and np.allclose(sp.position, [0, 0, -5]) and np.all(sp.velocity == 0)
    far = np.array([5.0, 0.0, -5.0])
    sp, _ = decide(leader(), Situation(Mode.WAIT_START, far, V, LONG_DT), st)
    assert sp.kind == "velocity" and np.allclose(sp.velocity, 0.8 * (np.array([0, 0, -5.0]) - far))


@pytest.mark.parametrize("pol", [leader(position_setpoints=False), leader(leader_setpoint="velocity")])
def test_velocity_only_vehicles_and_the_velocity_option_never_get_position_setpoints(pol):
    for mode in (Mode.WAIT_START, Mode.FLYING):
        sp, _ = decide(pol, Situation(mode, P, V, p_ref=P + 0.1, v0=np.array([1.0, 0, 0])), State())
        assert sp.kind == "velocity"
    sp, _ = decide(pol, Situation(Mode.FLYING, P, V, LONG_DT, p_ref=P + [0.5, 0, 0], v0=np.array([1.0, 0, 0])), State())
    assert np.allclose(sp.velocity, [1.0 + 0.8 * 0.5, 0, 0])


def test_flying_leader_tracks_p_ref_with_position_and_velocity_within_range():
    v0 = np.array([0.5, 0.0, 0.0])
    sp, _ = decide(leader(), Situation(Mode.FLYING, P, V, p_ref=P + [1.9, 0, 0], v0=v0), State())
    assert sp.kind == "position_velocity" and np.allclose(sp.position, P + [1.9, 0, 0]) and np.allclose(sp.velocity, v0)
    sp, _ = decide(leader(), Situation(Mode.FLYING, P, V, LONG_DT, p_ref=P + [2.1, 0, 0], v0=v0), State())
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


def _px4_hold(pol: Policy, bias: np.ndarray, seconds: float, dt: float = 0.02, kp_px4: float = 0.95):
    """A leader on PX4's proportional position hold (MPC_XY_P) whose EKF velocity is off its
    position's rate by ``bias``: PX4 makes its velocity *estimate* follow the command, so the
    estimated position moves at command - bias. Returns the estimated positions and the last state."""
    p, st, ps = np.array([0.0, 0.0, -5.0]), State(), []
    target = np.array([0.0, 0.0, -5.0])
    for _ in range(int(seconds / dt)):
        sp, st = decide(pol, Situation(Mode.FLYING, p, np.zeros(3), dt, p_ref=target, v0=np.zeros(3)), st)
        v_cmd = kp_px4 * (sp.position - p) + sp.velocity
        p = p + (v_cmd - bias) * dt
        ps.append(p.copy())
    return np.array(ps), st


def test_leader_hold_integral_removes_px4s_offset_from_its_velocity_estimate_drift():
    bias = np.array([0.0, -0.45, 0.0])  # as on PX4 SIH after the climb (docs/px4-sitl.md, "Leader hold")
    ps0, st0 = _px4_hold(leader(leader_ki=0.0), bias, 15.0)
    ps1, st1 = _px4_hold(leader(leader_ki=0.3), bias, 15.0)
    assert abs(ps0[-1, 1] + bias[1] / 0.95) < 0.01 and st0.p_int is None  # off: no integral state
    assert np.max(np.abs(ps1[-50:, 1])) < 0.05  # the integral has taken the drift over
    assert np.allclose(st1.p_int, bias, atol=0.02)
    assert np.max(np.abs(ps1[:, 1])) < 0.5  # and the transient stays within PX4's own offset
    # saturated: a drift beyond LEADER_INTEGRAL_MAX_MPS is only partly taken over, never wound up
    _, st2 = _px4_hold(leader(leader_ki=0.3), np.array([0.0, 2.0, 0.0]), 30.0)
    assert np.linalg.norm(st2.p_int[:2]) == pytest.approx(0.6)


def test_leader_hold_integral_resets_when_it_leaves_the_position_hold():
    pol = leader(leader_ki=0.3)
    st = State(p_int=np.array([0.2, -0.1, 0.0]))
    sp, st1 = decide(pol, Situation(Mode.FLYING, P, V, 0.02, p_ref=P + [0.5, 0, 0], v0=np.zeros(3)), st)
    assert sp.kind == "position_velocity" and np.allclose(sp.velocity, [0.2 + 0.3 * 0.5 * 0.02, -0.1, 0.0])
    far = P + [3.0, 0, 0]
    sp, st2 = decide(pol, Situation(Mode.FLYING, P, V, 0.02, p_ref=far, v0=np.zeros(3)), st1)
    assert sp.kind == "velocity" and st2.p_int is None
    _, st3 = decide(pol, Situation(Mode.HOLD_BEARINGS, P, V, 0.02, hold=P), st1)
    assert st3.p_int is None
    # a moving reference: PX4's loop lags it and an integral of the lag would overshoot (the
    # sinusoid of tests/test_daemon_modes.py), so only v0 is fed forward
    v0 = np.array([0.3, 0.1, 0.0])
    sp, st4 = decide(pol, Situation(Mode.FLYING, P, V, 0.02, p_ref=P + [0.5, 0, 0], v0=v0), st1)
    assert sp.kind == "position_velocity" and np.allclose(sp.velocity, v0) and st4.p_int is None


def test_a_far_leader_ramps_onto_its_velocity_law_from_its_velocity_at_the_envelopes_acceleration():
    """A leader rejoining 3.5 m from its reference (a restarted daemon): no step to the saturated
    speed; the command starts at the measured velocity and changes by at most max_accel * dt."""
    pol, dt, v = leader(), 0.02, np.array([0.1, 0.0, 0.0])
    p_ref, st, cmds = P + [3.5, 0, 0], State(), []
    for _ in range(100):
        sp, st = decide(pol, Situation(Mode.FLYING, P, v, dt, p_ref=p_ref, v0=np.zeros(3)), st)
        st = after_envelope(st, ENV.apply(sp, P, v)[0])
        cmds.append(sp.velocity)
    cmds = np.array(cmds)
    steps = np.linalg.norm(np.diff(np.vstack([v, cmds]), axis=0), axis=1)
    assert steps.max() <= ENV.limits.max_accel * dt + 1e-9
    assert np.allclose(cmds[-1], [0.8 * 3.5, 0, 0])  # the law's command after ~1 s
    # near again: PX4's position hold, and the ramp starts afresh the next time
    sp, st = decide(pol, Situation(Mode.FLYING, P, v, dt, p_ref=P + [0.5, 0, 0], v0=np.zeros(3)), st)
    assert sp.kind == "position_velocity" and st.v_lead is None


def test_the_leaders_ramp_takes_over_from_the_velocity_command_sent_last():
    """After the handshake's hold streamed 2 m/s (its estimate wandered from the hold point), the
    law goes on from that command, not from the measured velocity: no step on the wire."""
    pol, sent = leader(), np.array([0.0, 2.0, 0.0])
    x = Situation(Mode.FLYING, P, np.array([0.0, 0.5, 0.0]), 0.02, p_ref=P + [0.0, 3.0, 0.0], v0=np.zeros(3), v_last=sent)
    sp, st = decide(pol, x, State())
    assert np.linalg.norm(sp.velocity - sent) <= ENV.limits.max_accel * 0.02 + 1e-9
    sp, _ = decide(pol, Situation(Mode.FLYING, P, x.v, 0.02, p_ref=x.p_ref, v0=np.zeros(3)), State())
    assert np.linalg.norm(sp.velocity - x.v) <= ENV.limits.max_accel * 0.02 + 1e-9  # nothing sent: from the measured velocity
