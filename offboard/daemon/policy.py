"""The role policy: which setpoint a vehicle asks for this tick. Pure, state in and state out.

``decide(policy, situation, state) -> (setpoint, state)``; the flight loop (flight.py) gathers the
situation (mode, own position and velocity, the leader's reference, the follower law's output),
passes the result through the safety envelope and then ``after_envelope`` (anti-windup).

- WAIT_START: a leader with a start position goes there (PX4's position+velocity setpoint within
  ``position_range_m`` if the vehicle supports it, else ``leader_kp * (start - p)``); everyone
  else holds where the handshake left it.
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
from ..safety import Envelope, Mode

LEADER_POSITION_RANGE_M = 2.0  # leaders use PX4's position hold only this close to their reference


@dataclass(frozen=True)
class Policy:
    """What a vehicle's role and configuration fix for the whole flight."""

    is_leader: bool
    envelope: Envelope
    leader_kp: float = 1.0  # 1/s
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


@dataclass(frozen=True)
class State:
    v_cmd: np.ndarray | None = None  # bearing_pd in velocity mode: the integrated command


def decide(pol: Policy, x: Situation, state: State) -> tuple[Setpoint, State]:
    p, v = x.p, x.v
    if x.mode == Mode.WAIT_START:
        if pol.is_leader and pol.start_position is not None:
            target = np.asarray(pol.start_position, float)
            if pol._near(target, p):
                return Setpoint.pos_vel(target, np.zeros(3)), state  # PX4's position loop holds the start
            return Setpoint.vel(pol.leader_kp * (target - p)), state
        return pol.envelope.hold(x.hold if x.hold is not None else p, p), state
    if x.mode != Mode.FLYING:
        return pol.envelope.hold(x.hold if x.hold is not None else p, p), state
    if pol.is_leader:
        if pol._near(x.p_ref, p):
            return Setpoint.pos_vel(x.p_ref, x.v0), state
        # far from the reference (or asked): the saturated velocity law brings it back
        return Setpoint.vel(x.v0 + pol.leader_kp * (x.p_ref - np.asarray(p, float))), state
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
    """Anti-windup: the integrated command follows what the envelope let through."""
    if state.v_cmd is not None and safe.velocity is not None:
        return State(safe.velocity.copy())
    return state
