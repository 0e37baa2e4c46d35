"""The role policy: which setpoint a vehicle asks for this tick. Pure, state in and state out.

``decide(policy, situation, state) -> (setpoint, state)``; the flight loop (flight.py) gathers the
situation (mode, own position and velocity, the leader's reference, the follower law's output),
passes the result through the safety envelope and then ``after_envelope`` (anti-windup).

- WAIT_START: a leader with a start position goes there (PX4's position+velocity setpoint within
  ``position_range_m`` if the vehicle supports it, else ``leader_kp * (start - p)``); everyone
  else holds where the handshake left it.
- A leader on PX4's position hold adds ``state.p_int`` to the velocity feed-forward: the integral
  of ``leader_ki`` times its horizontal position error, within ``LEADER_INTEGRAL_MAX_MPS``, while
  its reference is at rest (``LEADER_INTEGRAL_AT_REST_MPS``), reset whenever it leaves the
  position hold or the reference moves. PX4's position loop is proportional only, and its EKF's
  velocity drifts from its position's rate by ~0.5 m/s for seconds, which PX4 follows: its hold
  stays 0.3-0.9 m off the setpoint in its own estimate (docs/px4-sitl.md, "Leader hold").
- A leader's velocity law (far from its reference, or ``leader_setpoint: velocity``) is ramped:
  the command moves from the last one (when the law takes over: the velocity command sent last,
  a hold's or the handshake's, else the measured velocity) by at
  most the envelope's ``max_accel`` / ``max_vertical_accel`` times dt, so a leader that rejoins
  far from its reference (a restarted daemon, a long hold) does not step to the saturated speed.
- HOLD_BEARINGS: hold the hold point.
- FLYING, leader: p_ref(t) + v0(t) as a position+velocity setpoint within ``position_range_m``,
  else the velocity law ``v0 + leader_kp * (p_ref - p)``.
- FLYING, follower: the law's acceleration (``setpoint: acceleration``), its velocity command,
  or (bearing_pd) the acceleration integrated into a velocity command (``state.v_cmd``).
Frames: local NED, m, m/s, m/s^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.setpoint import Setpoint
from ..safety import Envelope, Mode, saturate

LEADER_POSITION_RANGE_M = 2.0  # leaders use PX4's position hold only this close to their reference
LEADER_INTEGRAL_MAX_MPS = 0.6  # the leader hold's integral velocity, horizontal norm
LEADER_INTEGRAL_AT_REST_MPS = 0.05  # the integral acts only while the reference is at rest (|v0| below)


@dataclass(frozen=True)
class Policy:
    """What a vehicle's role and configuration fix for the whole flight."""

    is_leader: bool
    envelope: Envelope
    leader_kp: float = 1.0  # 1/s
    leader_ki: float = 0.0  # 1/s^2: integral of the horizontal error in PX4's position hold
    leader_setpoint: str = "position"  # "position": pos_vel near the reference; "velocity": never
    follower_setpoint: str = "velocity"  # or "acceleration"
    position_setpoints: bool = True  # the vehicle's capability (MAVSDK: False)
    start_position: np.ndarray | None = None  # leader's WAIT_START target, (3,) NED
    position_range_m: float = LEADER_POSITION_RANGE_M

    def _near(self, target, p) -> bool:
        return (self.leader_setpoint == "position" and self.position_setpoints and bool(np.all(np.isfinite(p)))
                and float(np.linalg.norm(target - p)) < self.position_range_m)


@dataclass(frozen=True)
class Situation:
    """One tick's inputs. ``p``/``v`` (3,) (NaN when unknown); ``hold`` the hold point or None;
    leaders in FLYING: ``p_ref``, ``v0`` (3,); followers in FLYING: ``u`` (3,) the law's
    acceleration and ``velocity_command`` (3,) or None; ``dt`` s since the last tick."""

    mode: Mode
    p: np.ndarray
    v: np.ndarray
    dt: float = 0.0
    hold: np.ndarray | None = None
    p_ref: np.ndarray | None = None
    v0: np.ndarray | None = None
    u: np.ndarray | None = None
    velocity_command: np.ndarray | None = None
    v_last: np.ndarray | None = None  # the velocity command sent last (a hold's, the handshake's), if any


@dataclass(frozen=True)
class State:
    v_cmd: np.ndarray | None = None  # bearing_pd in velocity mode: the integrated command
    p_int: np.ndarray | None = None  # a leader in PX4's position hold: the integral velocity (3,)
    v_lead: np.ndarray | None = None  # a leader on its velocity law: the ramped command (3,)


def _leader_velocity(pol: Policy, v_des: np.ndarray, x: Situation, state: State) -> tuple[Setpoint, State]:
    """The leader's velocity law ``v_des``, reached from its last command (when the law takes over:
    the velocity command sent last, else the measured velocity) at no more than the envelope's
    acceleration limits."""
    last, dt = state.v_lead, x.dt
    if last is None:
        last = next((u for u in (x.v_last, x.v) if u is not None and np.all(np.isfinite(u))), np.zeros(3))
    L = pol.envelope.limits
    v_cmd = last + saturate(v_des - last, L.max_accel * dt, L.max_vertical_accel * dt) if dt > 0 else last.copy()
    return Setpoint.vel(v_cmd), State(state.v_cmd, None, v_cmd)


def _hold_with_integral(pol: Policy, target, v_ff, p, dt: float, state: State) -> tuple[Setpoint, State]:
    """PX4's position hold at ``target`` with ``v_ff`` plus the integral of the horizontal error."""
    # off, or tracking a moving reference (PX4's loop lags it, an integral of the lag overshoots)
    if pol.leader_ki <= 0 or float(np.linalg.norm(v_ff)) > LEADER_INTEGRAL_AT_REST_MPS:
        return Setpoint.pos_vel(target, v_ff), State(state.v_cmd)
    i = np.zeros(3) if state.p_int is None else state.p_int.copy()
    if dt > 0:
        i[:2] += pol.leader_ki * (np.asarray(target, float) - p)[:2] * dt
        norm = float(np.hypot(i[0], i[1]))
        if norm > LEADER_INTEGRAL_MAX_MPS:
            i[:2] *= LEADER_INTEGRAL_MAX_MPS / norm
    return Setpoint.pos_vel(target, np.asarray(v_ff, float) + i), State(state.v_cmd, i)


def decide(pol: Policy, x: Situation, state: State) -> tuple[Setpoint, State]:
    p, v = x.p, x.v
    if x.mode == Mode.WAIT_START:
        if pol.is_leader and pol.start_position is not None:
            target = np.asarray(pol.start_position, float)
            if pol._near(target, p):  # PX4's position loop holds the start
                return _hold_with_integral(pol, target, np.zeros(3), p, x.dt, state)
            return _leader_velocity(pol, pol.leader_kp * (target - p), x, state)
        return pol.envelope.hold(x.hold if x.hold is not None else p, p), State(state.v_cmd)
    if x.mode != Mode.FLYING:
        return pol.envelope.hold(x.hold if x.hold is not None else p, p), State(state.v_cmd)
    if pol.is_leader:
        if pol._near(x.p_ref, p):
            return _hold_with_integral(pol, x.p_ref, x.v0, p, x.dt, state)
        # far from the reference (or asked): the saturated velocity law brings it back
        return _leader_velocity(pol, x.v0 + pol.leader_kp * (x.p_ref - np.asarray(p, float)), x, state)
    if pol.follower_setpoint == "acceleration":
        return Setpoint.acc(x.u), state
    if x.velocity_command is not None:  # ndo_backstepping (v0 + alpha), ndo_px4, bearing_plain
        return Setpoint.vel(x.velocity_command), state
    # bearing_pd has no virtual velocity: integrate its acceleration into a command
    v_cmd = state.v_cmd
    if v_cmd is None:
        v_cmd = v.copy() if np.all(np.isfinite(v)) else np.zeros(3)
    v_cmd = v_cmd + x.u * x.dt
    return Setpoint.vel(v_cmd), State(v_cmd)


def after_envelope(state: State, safe: Setpoint) -> State:
    """Anti-windup: the integrated command and the leader's ramp follow what the envelope let through."""
    if safe.velocity is None or (state.v_cmd is None and state.v_lead is None):
        return state
    return State(None if state.v_cmd is None else safe.velocity.copy(), state.p_int,
                 None if state.v_lead is None else safe.velocity.copy())
