"""Vectorised PX4-like point-mass multicopter dynamics for N vehicles (the Fleet: state, setpoints,
thrust lags, plants, ground contact, yaw, attitude). Pure numpy, no I/O. The position controller is
sim_bridge/position_control.py, the wind sim_bridge/wind.py.

Frame: one world NED frame (metres, m/s, m/s^2) shared by all vehicles; the ground is the plane
z = 0 (every home sits at the same altitude). The server converts each vehicle's LOCAL_NED
(relative to its own home) to and from this frame; ``Fleet`` knows nothing about homes.

Model (docs/simulator.md, "Vehicle model"):
- PX4's multicopter position controller, per axis: position P loop (MPC_XY_P, MPC_Z_P) -> velocity
  setpoint (+ feedforward) -> velocity PID (MPC_*_VEL_{P,I,D}_ACC) with tracking anti-windup ->
  acceleration setpoint (+ feedforward) -> limits (MPC_ACC_*, MPC_TILTMAX_AIR) -> thrust: the
  horizontal part (attitude) through a delay and a lag (``tilt_delay_s``, ``tilt_time_constant``),
  the vertical through ``accel_time_constant`` -> the vehicle. NaN in a setpoint axis = not
  controlled, as in PX4's trajectory_setpoint.
- The loop runs on the *estimated* state when an ``EstimateModel`` is attached (PX4 flies its EKF
  estimate, not the truth), so estimate bias moves the true vehicle.
- The airframe has SIH's linear drag (SIH_KDV / SIH_MASS = 1 /s) relative to the air (wind).
  Drag plus PX4's default velocity gains and the attitude lag give SIH's recorded step responses
  (tests/test_px4_fidelity.py).
- Optional per-vehicle plant terms (offboard.core.plants: ``acceleration(t, p, v, u) -> a``) replace
  the nominal "acceleration = thrust acceleration" of an airborne, armed vehicle.
"""

from __future__ import annotations

import math
from collections import deque
from enum import IntEnum
from typing import Any

import numpy as np

from offboard.core.rotation import to_dcm
from offboard.core.setpoint import LOOP_OF, LOOPS, Setpoint
from sim_bridge.position_control import G, VehicleLimits, PositionControl  # noqa: F401  (G, VehicleLimits re-exported)
from sim_bridge.wind import Wind

PLANT_ACC_MAX = 100.0  # m/s^2 per axis: plant accelerations are clipped (non-finite -> the thrust alone)


# The primary loop as an integer code for the physics arrays (Fleet.kind, the delay line's kinds):
# 0 = no setpoint, then offboard.core.setpoint.LOOPS in order. Setpoints are core Setpoints.
SetpointKind = IntEnum("SetpointKind", [("NONE", 0)] + [(name.upper(), i + 1) for i, name in enumerate(LOOPS)])

# a core Setpoint's kind (or a loop name, or "none") -> its code
KIND_CODES = {"none": SetpointKind.NONE, **{kind: SetpointKind[loop.upper()] for kind, loop in LOOP_OF.items()}}


def as_kind(kind: Any) -> SetpointKind:
    """SetpointKind from a SetpointKind, int or name (a core Setpoint's kind, or "none")."""
    if isinstance(kind, str):
        try:
            return KIND_CODES[kind.lower()]
        except KeyError:
            raise ValueError(f"unknown setpoint kind {kind!r}") from None
    return SetpointKind(int(kind))


_NAMES = tuple(code.name.lower() for code in SetpointKind)


def kind_name(code: int) -> str:
    """The core Setpoint kind of a SetpointKind code: its loop's name ("none" for NONE)."""
    return _NAMES[code]


class Task(IntEnum):
    """What the vehicle's position controller is doing (set by command/hold/land/takeoff)."""
    SETPOINT = 0
    HOLD = 1
    LAND = 2
    TAKEOFF = 3


_SETPOINT, _HOLD, _LAND, _TAKEOFF = (int(t) for t in Task)
_GRAVITY = np.array([0.0, 0.0, G])


def wrap_pi(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _vec3(x, what: str, k: int) -> np.ndarray:
    if x is None:
        return np.full(3, np.nan)
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"vehicle {k}: {what} must have 3 components, got shape {a.shape}")
    if np.any(np.isinf(a)):
        raise ValueError(f"vehicle {k}: {what} is infinite: {a.tolist()}")
    return a


def _scalar(x, what: str, k: int) -> float:
    if x is None:
        return math.nan
    v = float(x)
    if math.isinf(v):
        raise ValueError(f"vehicle {k}: {what} is infinite")
    return v


class Fleet:
    """N vehicles' truth state and PX4-like position/velocity/acceleration control.

    Truth arrays (world NED): ``pos`` (n,3), ``vel`` (n,3), ``acc`` (n,3), ``yaw`` (n,) rad,
    ``yaw_rate`` (n,) rad/s, ``armed`` (n,) bool, ``landed`` (n,) bool, ``t`` sim seconds.

    ``estimator`` (sim_bridge.estimator.EstimateModel, optional): the controllers fly its biased
    estimate, and ``step`` advances it (do not call its ``update`` yourself as well).
    ``wind`` (Wind, optional) is advanced by ``step`` too.

    A vehicle spawned ``airborne`` starts armed, spooled up, holding its spawn position.
    """

    def __init__(self, n: int, limits: VehicleLimits, positions: np.ndarray, airborne: np.ndarray,
                 yaw: np.ndarray | None = None, plants: list | None = None, *,
                 estimator=None, wind: Wind | None = None):
        self.n = int(n)
        self.limits = limits
        self.pos = np.array(positions, dtype=float).reshape(self.n, 3)
        if not np.all(np.isfinite(self.pos)):
            raise ValueError("Fleet: positions must be finite")
        air = np.broadcast_to(np.asarray(airborne, dtype=bool), (self.n,)).copy()
        self.pos[~air, 2] = 0.0
        if np.any(self.pos[air, 2] >= 0):
            bad = int(np.flatnonzero(air & (self.pos[:, 2] >= 0))[0])
            raise ValueError(f"Fleet: vehicle {bad} is airborne but at or below the ground (z = {self.pos[bad, 2]} >= 0 NED)")
        self.vel = np.zeros((self.n, 3))
        self.acc = np.zeros((self.n, 3))
        self.yaw = np.zeros(self.n) if yaw is None else wrap_pi(np.array(yaw, dtype=float).reshape(self.n))
        self.yaw_rate = np.zeros(self.n)
        self.armed = air.copy()
        self.landed = ~air
        self.t = 0.0
        self.plants = list(plants) if plants is not None else [None] * self.n
        if len(self.plants) != self.n:
            raise ValueError(f"Fleet: {len(self.plants)} plants for {self.n} vehicles")
        # vehicles sharing one plant object are evaluated in one vectorised call
        groups: dict[int, list[int]] = {}
        for k, p in enumerate(self.plants):
            if p is not None:
                groups.setdefault(id(p), []).append(k)
        self._plant_groups = [(self.plants[ks[0]], np.array(ks)) for ks in groups.values()]
        self.estimator = estimator
        self.wind = wind
        self.plant_faults = 0  # plant evaluations that returned non-finite accelerations
        # setpoint state (world NED, NaN = not controlled)
        self.kind = np.full(self.n, int(SetpointKind.NONE))
        self.task = np.full(self.n, int(Task.HOLD))
        self.pos_sp = np.full((self.n, 3), np.nan)
        self.vel_sp = np.full((self.n, 3), np.nan)
        self.acc_sp = np.full((self.n, 3), np.nan)
        self.yaw_sp = self.yaw.copy()
        self.yaw_rate_sp = np.full(self.n, np.nan)
        self._vz_up = np.full(self.n, limits.mpc_z_vel_max_up)
        # controller state
        self.position_control = PositionControl(self.n, limits)
        self._a_thr = np.zeros((self.n, 3))  # achieved thrust acceleration incl. gravity (net, no drag)
        self._a_thr[~air] = (0.0, 0.0, 0.0)
        self._tilt_buf = deque([(-math.inf, np.zeros((self.n, 2)))])  # (t, horizontal thrust setpoint)
        self.armed_time = np.where(air, limits.spool_up_s, 0.0)
        self._set_gains()
        self._dirty = True
        for k in np.flatnonzero(air):
            self.hold(int(k))

    def set_limits(self, limits: VehicleLimits) -> None:
        """Replace the limits/gains (e.g. after a PARAM_SET of an MPC_* parameter)."""
        self.limits = limits
        self._set_gains()
        self._vz_up = np.where(self.task == _TAKEOFF, min(limits.takeoff_speed, limits.mpc_z_vel_max_up),
                               limits.mpc_z_vel_max_up)

    def _set_gains(self) -> None:
        """Gains from ``self.limits`` (after it was replaced)."""
        self.position_control.set_limits(self.limits)
        self._yaw_rate_max = math.radians(self.limits.mpc_yawrauto_max_deg)

    # ------------------------------------------------------------------ feedback (what PX4 sees)
    def feedback(self) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity the controllers use: truth + the estimator's bias (no white noise)."""
        if self.estimator is None:
            return self.pos, self.vel
        bp, bv = self.estimator.bias()
        return self.pos + bp, self.vel + bv

    # ------------------------------------------------------------------ inputs
    def command(self, k: int, kind, pos=None, vel=None, acc=None, yaw=None, yaw_rate=None) -> None:
        """Offboard setpoint for vehicle k (world NED). ``kind`` selects the primary loop: POSITION uses
        pos (+ vel, acc feedforward), VELOCITY uses vel (+ acc), ACCELERATION uses acc only; NaN/None
        axes are not controlled. yaw wins over yaw_rate; neither given = keep the current heading.
        Raises ValueError for infinite values or wrong shapes (the server validates first)."""
        kind = as_kind(kind)
        p, v, a = _vec3(pos, "pos", k), _vec3(vel, "vel", k), _vec3(acc, "acc", k)
        y, yr = _scalar(yaw, "yaw", k), _scalar(yaw_rate, "yaw_rate", k)
        if kind == SetpointKind.VELOCITY:
            p[:] = np.nan
        elif kind == SetpointKind.ACCELERATION:
            p[:] = np.nan
            v[:] = np.nan
        elif kind == SetpointKind.NONE:
            self.hold(k)
            self.task[k] = Task.SETPOINT
            self._dirty = True
            return
        self.kind[k] = kind
        self.task[k] = Task.SETPOINT
        self.pos_sp[k], self.vel_sp[k], self.acc_sp[k] = p, v, a
        self._vz_up[k] = self.limits.mpc_z_vel_max_up
        self._set_yaw(k, y, yr)

    def command_setpoint(self, k: int, sp: Setpoint) -> None:
        """``command`` from a core Setpoint (world NED; its loop from ``kind``)."""
        self.command(k, sp.kind, sp.position, sp.velocity, sp.acceleration, sp.yaw, sp.yaw_rate)

    def command_rows(self, ks: np.ndarray, kinds: np.ndarray, rows: np.ndarray) -> None:
        """``command`` for many vehicles at once: ``ks`` (m,) distinct vehicle indices, ``kinds`` (m,)
        SetpointKind ints, ``rows`` (m, 11) world NED px py pz vx vy vz ax ay az yaw yaw_rate (NaN =
        not controlled; the DelayLine's ``due_arrays`` output). Same rules as ``command``."""
        ks = np.asarray(ks, dtype=np.int64)
        kinds = np.asarray(kinds)
        rows = np.asarray(rows, dtype=float)
        if np.isinf(rows).any():
            bad = int(ks[np.flatnonzero(np.isinf(rows).any(axis=1))[0]])
            raise ValueError(f"vehicle {bad}: setpoint is infinite")
        none = kinds == int(SetpointKind.NONE)
        for k in ks[none].tolist():  # "no setpoint": hold, as command() (rare)
            self.command(k, SetpointKind.NONE)
        if none.any():
            ks, kinds, rows = ks[~none], kinds[~none], rows[~none]
        if not ks.size:
            return
        p, v, a = rows[:, 0:3].copy(), rows[:, 3:6].copy(), rows[:, 6:9]
        p[(kinds == int(SetpointKind.VELOCITY)) | (kinds == int(SetpointKind.ACCELERATION))] = np.nan
        v[kinds == int(SetpointKind.ACCELERATION)] = np.nan
        self.kind[ks] = kinds
        self.task[ks] = int(Task.SETPOINT)
        self.pos_sp[ks], self.vel_sp[ks], self.acc_sp[ks] = p, v, a
        self._vz_up[ks] = self.limits.mpc_z_vel_max_up
        y, yr = rows[:, 9], rows[:, 10]
        has_y = np.isfinite(y)
        has_yr = ~has_y & np.isfinite(yr)
        self.yaw_sp[ks] = np.where(has_y, wrap_pi(np.where(has_y, y, 0.0)), np.where(has_yr, np.nan, self.yaw[ks]))
        self.yaw_rate_sp[ks] = np.where(has_yr, yr, np.nan)
        self._dirty = True

    def _set_yaw(self, k: int, y: float, yr: float) -> None:
        self._dirty = True
        if math.isfinite(y):
            self.yaw_sp[k], self.yaw_rate_sp[k] = wrap_pi(y), math.nan
        elif math.isfinite(yr):
            self.yaw_sp[k], self.yaw_rate_sp[k] = math.nan, yr
        else:
            self.yaw_sp[k], self.yaw_rate_sp[k] = self.yaw[k], math.nan

    def hold(self, k: int) -> None:
        """PX4 HOLD: brake (at MPC_ACC_HOR_MAX / MPC_ACC_*_MAX) and hold there, keeping the heading."""
        p, v = self.feedback()
        p, v = p[k], v[k]
        L = self.limits
        stop = p.copy()
        stop[:2] += v[:2] * np.linalg.norm(v[:2]) / (2 * max(L.mpc_acc_hor_max, 1e-3))
        stop[2] += v[2] * abs(v[2]) / (2 * max(L.mpc_acc_down_max if v[2] > 0 else L.mpc_acc_up_max, 1e-3))
        if self.landed[k]:
            stop[2] = p[2]
        self.task[k] = Task.HOLD
        self.kind[k] = SetpointKind.POSITION
        self.pos_sp[k], self.vel_sp[k], self.acc_sp[k] = stop, np.nan, np.nan
        self._vz_up[k] = L.mpc_z_vel_max_up
        self._set_yaw(k, math.nan, math.nan)

    def land(self, k: int) -> None:
        """Descend at land_speed over the current horizontal position; touchdown -> landed."""
        p, _ = self.feedback()
        self.task[k] = Task.LAND
        self.kind[k] = SetpointKind.POSITION
        self.pos_sp[k] = (p[k, 0], p[k, 1], np.nan)
        self.vel_sp[k] = (np.nan, np.nan, self.limits.land_speed)
        self.acc_sp[k] = np.nan
        self._set_yaw(k, math.nan, math.nan)

    def takeoff(self, k: int, altitude_m: float) -> None:
        """Climb at takeoff_speed to ``altitude_m`` above the ground (home altitude), then hold."""
        altitude_m = float(altitude_m)
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise ValueError(f"vehicle {k}: takeoff altitude must be > 0 m, got {altitude_m}")
        p, _ = self.feedback()
        self.task[k] = Task.TAKEOFF
        self.kind[k] = SetpointKind.POSITION
        self.pos_sp[k] = (p[k, 0], p[k, 1], -altitude_m)
        self.vel_sp[k] = np.nan
        self.acc_sp[k] = np.nan
        self._vz_up[k] = min(self.limits.takeoff_speed, self.limits.mpc_z_vel_max_up)
        self._set_yaw(k, math.nan, math.nan)

    def arm(self, k: int, armed: bool) -> None:
        """Arm (motors spool up for spool_up_s before a liftoff is possible) or disarm (motors off:
        an airborne vehicle falls)."""
        armed = bool(armed)
        if armed and not self.armed[k]:
            self.armed_time[k] = 0.0
            self.position_control.vel_int[k] = 0.0
        if not armed:
            self.armed_time[k] = 0.0
        self.armed[k] = armed

    # ------------------------------------------------------------------ dynamics
    def _cache(self) -> None:
        """Masks and NaN-free copies of the setpoints; recomputed only after a setpoint changed."""
        self._has_p = np.isfinite(self.pos_sp)
        self._pos_sp0 = np.where(self._has_p, self.pos_sp, 0.0)
        self._vel_ff0 = np.where(np.isfinite(self.vel_sp), self.vel_sp, 0.0)
        self._has_vff = np.isfinite(self.vel_sp)
        self._acc_ff0 = np.where(np.isfinite(self.acc_sp), self.acc_sp, 0.0)
        self._has_yaw = np.isfinite(self.yaw_sp)
        self._yaw_sp0 = np.where(self._has_yaw, self.yaw_sp, 0.0)
        self._yaw_rate0 = np.where(np.isfinite(self.yaw_rate_sp), self.yaw_rate_sp, 0.0)
        self._may_lift_task = (self.task == _SETPOINT) | (self.task == _TAKEOFF)
        self._dirty = False

    def step(self, dt: float) -> list[tuple[int, str]]:
        """Advance every vehicle by dt seconds. Returns events (k, "liftoff" | "touchdown" |
        "takeoff_complete") in vehicle order."""
        L = self.limits
        dt = float(dt)
        if self._dirty:
            self._cache()
        if self.estimator is not None:
            self.estimator.update(dt)
        wind = self.wind.update(dt) if self.wind is not None else None
        p_fb, v_fb = self.feedback()
        drag = -L.drag_per_s * (self.vel - wind if wind is not None else self.vel)
        u = self.position_control(self._has_p, self._pos_sp0, self._vel_ff0, self._has_vff, self._acc_ff0,
                                  self._vz_up, p_fb, v_fb, self.acc, drag, dt)
        self.armed_time += np.where(self.armed, dt, 0.0)
        flying = self.armed & ~self.landed
        may_lift = (self.landed & self.armed & (self.armed_time >= L.spool_up_s)
                    & self._may_lift_task & (u[:, 2] < -0.05))
        airborne = flying | may_lift | ~(self.armed | self.landed)
        # thrust: first-order lag toward the setpoint; motors off -> gravity only
        target = np.where(self.armed[:, None], u, _GRAVITY)
        if L.tilt_delay_s > 0:  # the attitude loop answers the horizontal part late
            buf = self._tilt_buf
            buf.append((self.t, target[:, :2].copy()))
            due = self.t - L.tilt_delay_s + 1e-9
            while len(buf) > 1 and buf[1][0] <= due:
                buf.popleft()
            target[:, :2] = buf[0][1]
        a_xy = 1.0 - math.exp(-dt / L.tilt_time_constant)
        a_z = 1.0 - math.exp(-dt / L.accel_time_constant)
        self._a_thr += np.array([a_xy, a_xy, a_z]) * (target - self._a_thr)
        a = self._a_thr.copy()
        for plant, ks in self._plant_groups:
            on = flying[ks]
            if on.any():
                ks = ks[on]
                pa = np.asarray(plant.acceleration(self.t, self.pos[ks], self.vel[ks], self._a_thr[ks]), dtype=float)
                # a plant that blows up (the paper's f grows with |p|) must not poison the state
                bad = ~np.isfinite(pa)
                if bad.any():
                    self.plant_faults += int(bad.any(axis=-1).sum())
                    pa = np.where(bad, self._a_thr[ks], pa)
                a[ks] = np.clip(pa, -PLANT_ACC_MAX, PLANT_ACC_MAX)
        a += drag
        # integrate the airborne ones (semi-implicit Euler); the ones on the ground stay put
        air = airborne[:, None]
        self.acc = np.where(air, a, 0.0)
        self.vel = np.where(air, self.vel + a * dt, 0.0)
        self.pos = np.where(air, self.pos + self.vel * dt, self.pos)
        # ground contact
        lifted = may_lift
        touch = airborne & (self.pos[:, 2] >= 0.0)
        down = touch & (self.vel[:, 2] >= 0.0)
        if touch.any():
            self.pos[touch, 2] = 0.0
            self.vel[down] = 0.0
            self.acc[down] = 0.0
        landed_now = (self.landed & ~lifted) | down
        if landed_now.any():
            self.position_control.vel_int[landed_now] = 0.0  # PX4 resets the integrators while landed
            self._a_thr[landed_now] = 0.0    # "hover-equivalent" thrust at the next liftoff
        self.landed = landed_now
        # yaw: setpoint through a P loop or a rate setpoint, rate-limited, first-order rate lag
        yaw_err = wrap_pi(self._yaw_sp0 - self.yaw)
        rate_cmd = np.where(self._has_yaw, L.mc_yaw_p * yaw_err, self._yaw_rate0)
        rate_cmd = np.minimum(np.maximum(rate_cmd, -self._yaw_rate_max), self._yaw_rate_max)
        beta = 1.0 - math.exp(-dt / max(L.yaw_rate_time_constant, 1e-6))
        self.yaw_rate = np.where(flying | lifted, self.yaw_rate + beta * (rate_cmd - self.yaw_rate), 0.0)
        self.yaw = wrap_pi(self.yaw + self.yaw_rate * dt)
        # takeoff complete -> hold at the takeoff target
        done = (self.task == _TAKEOFF) & ~self.landed & (np.abs(p_fb[:, 2] - self._pos_sp0[:, 2]) < 0.1)
        self.t += dt
        events: list[tuple[int, str]] = []
        if done.any():
            self.task[done] = _HOLD
            self._vz_up[done] = L.mpc_z_vel_max_up
            self._dirty = True
        if lifted.any() or down.any() or done.any():
            for k in np.flatnonzero(lifted | down | done):
                if lifted[k]:
                    events.append((int(k), "liftoff"))
                if down[k]:
                    events.append((int(k), "touchdown"))
                if done[k]:
                    events.append((int(k), "takeoff_complete"))
        return events

    # ------------------------------------------------------------------ attitude
    def thrust_specific_force(self) -> np.ndarray:
        """Specific force of the thrust (n, 3) NED, m/s^2: points up (negative z) in hover."""
        f = self._a_thr - np.array([0.0, 0.0, G])
        f[self.landed | ~self.armed] = (0.0, 0.0, -G)
        return f

    def attitude(self) -> tuple[np.ndarray, np.ndarray]:
        """Quaternions (n, 4) wxyz body FRD -> NED and Euler (n, 3) roll, pitch, yaw: body z along
        minus the thrust's specific force (PX4's bodyzToAttitude), heading = yaw."""
        R = attitude_matrix(self.thrust_specific_force(), self.yaw)
        return rotation_to_quaternion(R), rotation_to_euler(R)


# ---------------------------------------------------------------------- rotations (vectorised)

def attitude_matrix(thrust_force: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) body FRD -> NED whose -z axis is along ``thrust_force`` (n, 3)
    and whose heading is ``yaw`` (n,) (PX4's bodyzToAttitude; cross products written out)."""
    f = np.asarray(thrust_force, dtype=float)
    nf = np.sqrt(np.einsum("ij,ij->i", f, f))
    ok = nf > 1e-6
    zb = np.where(ok[:, None], -f / np.where(ok, nf, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
    sy, cy = np.sin(yaw), np.cos(yaw)
    z0, z1, z2 = zb[:, 0], zb[:, 1], zb[:, 2]
    R = np.empty((len(f), 3, 3))
    x = R[:, :, 0]
    x[:, 0], x[:, 1], x[:, 2] = cy * z2, sy * z2, -sy * z1 - cy * z0   # x_b = y_c x z_b
    x /= np.sqrt(np.einsum("ij,ij->i", x, x))[:, None]
    R[:, 0, 1] = z1 * x[:, 2] - z2 * x[:, 1]                              # y_b = z_b x x_b
    R[:, 1, 1] = z2 * x[:, 0] - z0 * x[:, 2]
    R[:, 2, 1] = z0 * x[:, 1] - z1 * x[:, 0]
    R[:, :, 2] = zb
    return R


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(n, 3, 3) -> (n, 4) wxyz with w >= 0 (branch-free: magnitudes from the diagonal, signs from
    the off-diagonal differences)."""
    R = np.asarray(R, dtype=float)
    r00, r11, r22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    q = np.empty((R.shape[0], 4))
    q[:, 0] = np.sqrt(np.maximum(0.0, 1.0 + r00 + r11 + r22))
    q[:, 1] = np.copysign(np.sqrt(np.maximum(0.0, 1.0 + r00 - r11 - r22)), R[:, 2, 1] - R[:, 1, 2])
    q[:, 2] = np.copysign(np.sqrt(np.maximum(0.0, 1.0 - r00 + r11 - r22)), R[:, 0, 2] - R[:, 2, 0])
    q[:, 3] = np.copysign(np.sqrt(np.maximum(0.0, 1.0 - r00 - r11 + r22)), R[:, 1, 0] - R[:, 0, 1])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """(n, 4) wxyz -> (n, 3, 3) rotation matrices (normalises q; offboard.core.rotation.to_dcm)."""
    q = np.asarray(q, dtype=float)
    return to_dcm(q / np.linalg.norm(q, axis=-1, keepdims=True))


def rotation_to_euler(R: np.ndarray) -> np.ndarray:
    """(n, 3, 3) body -> NED to (n, 3) roll, pitch, yaw (ZYX, rad)."""
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.stack([roll, pitch, yaw], axis=1)
