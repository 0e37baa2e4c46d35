"""The one setpoint type: what the control side asks the autopilot for. Pure, no I/O.

Vectors are local NED (m, m/s, m/s^2), ``(3,)`` float arrays or None where unused; ``yaw`` rad,
``yaw_rate`` rad/s. Building one never raises (the safety envelope takes a non-finite setpoint
and replaces it by a hold); ``check()`` raises ``SetpointError`` for one that must not be sent,
and every sender calls it before anything reaches a wire. SET_POSITION_TARGET_LOCAL_NED's
type-mask bits live here, for both sides of the wire: the daemon's masks and encoding
(``offboard/mavlink/setpoints.py``) and ``decode``, PX4's reading of a received mask (the simulator's
commander). The simulator flies this same type (its commander, delay line and physics read
``kind``/``loop`` and the ``position``/``velocity``/``acceleration`` fields; NaN axes in a vector
are not controlled there, as in PX4's trajectory_setpoint).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

KINDS = ("velocity", "acceleration", "position", "position_velocity")
# the primary loop PX4 runs for each kind (the others given are feed-forward); the simulator's
# physics keys its integer codes on these (sim_bridge.dynamics.SetpointKind)
LOOPS = ("position", "velocity", "acceleration")
LOOP_OF = {"velocity": "velocity", "acceleration": "acceleration", "position": "position",
           "position_velocity": "position"}
FRAMES = ("local_ned", "body_ned")
_NEEDS = {"velocity": ("velocity",), "acceleration": ("acceleration",), "position": ("position",),
          "position_velocity": ("position", "velocity")}


# SET_POSITION_TARGET_LOCAL_NED type_mask ignore bits, and the two frames PX4 takes (MAV_FRAME)
IGNORE_X, IGNORE_Y, IGNORE_Z = 1, 2, 4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 8, 16, 32
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 64, 128, 256
FORCE = 512
IGNORE_YAW, IGNORE_YAW_RATE = 1024, 2048
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = 7, 56, 448  # a whole group
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED = 1, 8


class SetpointError(ValueError):
    """A setpoint that must not be sent (non-finite value, bad frame or combination)."""


def vec3(name: str, v) -> np.ndarray:
    """``v`` as a finite (3,) float array; SetpointError naming ``name`` otherwise."""
    try:
        x = np.array([float(c) for c in v], float)
    except (TypeError, ValueError):
        raise SetpointError(f"setpoint {name}: expected 3 numbers, got {v!r}") from None
    if x.shape != (3,):
        raise SetpointError(f"setpoint {name}: expected 3 components, got {x.size}")
    if not np.all(np.isfinite(x)):
        raise SetpointError(f"setpoint {name}: non-finite value {tuple(x.tolist())}")
    return x


def _scalar(name: str, v) -> None:
    if v is not None and not math.isfinite(float(v)):
        raise SetpointError(f"setpoint {name}: non-finite value {float(v)}")


def _arr(v) -> np.ndarray:
    return np.asarray(v, float).reshape(3)


@dataclass(frozen=True)
class Setpoint:
    """One setpoint: ``kind`` in KINDS; build with ``vel``/``acc``/``pos``/``pos_vel``."""

    kind: str
    position: np.ndarray | None = None
    velocity: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    yaw: float | None = None
    yaw_rate: float | None = None
    frame: str = "local_ned"

    @staticmethod
    def vel(v, **kw) -> Setpoint:
        return Setpoint("velocity", velocity=_arr(v), **kw)

    @staticmethod
    def acc(a, **kw) -> Setpoint:
        return Setpoint("acceleration", acceleration=_arr(a), **kw)

    @staticmethod
    def pos(p, **kw) -> Setpoint:
        return Setpoint("position", position=_arr(p), **kw)

    @staticmethod
    def pos_vel(p, v, **kw) -> Setpoint:
        return Setpoint("position_velocity", position=_arr(p), velocity=_arr(v), **kw)

    def vector(self) -> np.ndarray:
        """The setpoint's main vector (what the flight log records)."""
        if self.kind == "velocity":
            return self.velocity
        if self.kind == "acceleration":
            return self.acceleration
        return self.position

    def finite(self) -> bool:
        vs = [x for x in (self.position, self.velocity, self.acceleration) if x is not None]
        return bool(vs) and all(np.asarray(x).shape == (3,) and np.all(np.isfinite(x)) for x in vs)

    @property
    def loop(self) -> str:
        """The primary loop (one of LOOPS): ``position_velocity`` flies the position loop; an
        unknown kind is returned as it is."""
        return LOOP_OF.get(self.kind, self.kind)

    @property
    def yaw_usage(self) -> str | None:
        return "yaw" if self.yaw is not None else "yaw_rate" if self.yaw_rate is not None else None

    def check(self) -> Setpoint:
        """Raise SetpointError unless the kind is known, its vectors are given and every value
        is finite, at most one of yaw/yaw_rate is set and the frame is known; returns self."""
        if self.kind not in KINDS:
            raise SetpointError(f"setpoint kind {self.kind!r}: not one of {', '.join(KINDS)}")
        for name in _NEEDS[self.kind]:
            if getattr(self, name) is None:
                raise SetpointError(f"setpoint {self.kind}: {name} missing")
        for name in ("position", "velocity", "acceleration"):
            if getattr(self, name) is not None:
                vec3(name, getattr(self, name))
        _scalar("yaw", self.yaw)
        _scalar("yaw_rate", self.yaw_rate)
        if self.yaw is not None and self.yaw_rate is not None:
            raise SetpointError("setpoint: give yaw or yaw_rate, not both")
        if self.frame not in FRAMES:
            raise SetpointError(f"setpoint frame {self.frame!r}: PX4 takes only {', '.join(FRAMES)}")
        return self


def decode(frame: int, mask: int, xyz, vxyz, axyz, yaw: float, yaw_rate: float,
           body_to_ned: np.ndarray | None) -> Setpoint | str:
    """SET_POSITION_TARGET_LOCAL_NED's fields read with PX4's type_mask rules: the Setpoint in
    LOCAL NED (``kind`` the primary loop: "position", "velocity" or "acceleration"; the other
    vectors given are feed-forward, None where ignored), or a one-line reason why PX4 ignores the
    message.

    Supported: per group (position, velocity, acceleration) all three axes given or all ignored;
    at least one group; no FORCE flag; LOCAL_NED (1), or BODY_NED (8) for velocity/acceleration
    only, rotated by the full attitude ``body_to_ned`` (3x3). Values must be finite where used;
    yaw wins when both yaw and yaw rate are given.
    """
    if frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED):
        return f"frame {frame} not supported"
    if mask & FORCE:
        return "force setpoints not supported"
    groups = []
    for bits, vals in ((IGNORE_POS, xyz), (IGNORE_VEL, vxyz), (IGNORE_ACC, axyz)):
        g = mask & bits
        if g == bits:
            groups.append(None)
        elif g == 0:
            x, y, z = (float(v) for v in vals)
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                return "non-finite setpoint value"
            groups.append(np.array((x, y, z)))
        else:
            return f"type_mask {mask}: partial axes not supported"
    pos, vel, acc = groups
    if pos is None and vel is None and acc is None:
        return f"type_mask {mask}: no position, velocity or acceleration"
    if frame == MAV_FRAME_BODY_NED:
        if pos is not None:
            return "position in BODY_NED not supported"
        if body_to_ned is None:
            return "no attitude for BODY_NED"
        vel = body_to_ned @ vel if vel is not None else None
        acc = body_to_ned @ acc if acc is not None else None
    y = None if mask & IGNORE_YAW else float(yaw)
    yr = None if mask & IGNORE_YAW_RATE else float(yaw_rate)
    if (y is not None and not math.isfinite(y)) or (yr is not None and not math.isfinite(yr)):
        return "non-finite yaw or yaw rate"
    if y is not None:
        yr = None  # PX4: yaw wins when both are given
    kind = "position" if pos is not None else ("velocity" if vel is not None else "acceleration")
    return Setpoint(kind, pos, vel, acc, y, yr)
