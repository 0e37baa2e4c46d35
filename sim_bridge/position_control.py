"""PX4's multicopter position controller for N vehicles, vectorised, and the vehicle limits it
obeys (PX4 parameter names). Pure numpy, no I/O.

Per axis: position P loop (MPC_XY_P, MPC_Z_P) -> velocity setpoint (+ feedforward) -> velocity PID
(MPC_*_VEL_{P,I,D}_ACC) with tracking anti-windup -> acceleration setpoint (+ feedforward) ->
limits (MPC_ACC_*, MPC_TILTMAX_AIR). The thrust lags and the vehicle are sim_bridge/dynamics.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

G = 9.80665  # m/s^2, +z (down) in NED


@dataclass(frozen=True)
class VehicleLimits:
    """PX4-like defaults; names follow PX4 parameters (lower case) where one exists."""

    mpc_xy_vel_max: float = 12.0      # m/s
    mpc_z_vel_max_up: float = 3.0     # m/s
    mpc_z_vel_max_dn: float = 1.5     # m/s
    mpc_acc_hor_max: float = 5.0      # m/s^2
    mpc_acc_up_max: float = 4.0       # m/s^2
    mpc_acc_down_max: float = 3.0     # m/s^2
    mpc_tiltmax_air_deg: float = 45.0
    mpc_yawrauto_max_deg: float = 45.0  # deg/s
    mpc_xy_p: float = 0.95            # 1/s
    mpc_z_p: float = 1.0              # 1/s
    mpc_xy_vel_p_acc: float = 1.8     # 1/s
    mpc_xy_vel_i_acc: float = 0.4     # 1/s^2
    mpc_xy_vel_d_acc: float = 0.2     # s
    mpc_z_vel_p_acc: float = 4.0
    mpc_z_vel_i_acc: float = 2.0
    mpc_z_vel_d_acc: float = 0.0
    mc_yaw_p: float = 2.8             # 1/s, yaw error -> yaw rate
    yaw_rate_time_constant: float = 0.1  # s
    drag_per_s: float = 1.0           # SIH_KDV / SIH_MASS (SIH defaults): linear drag toward the air
    # Kept for a simpler model: 0 = use the PX4 PID loop above (default). > 0 = a first-order
    # velocity loop with this time constant instead (no integrator, no drag compensation).
    vel_time_constant: float = 0.0
    accel_time_constant: float = 0.05  # s, vertical (collective) thrust lag: SIH_T_TAU
    # horizontal thrust = attitude: a pure delay, then a first-order lag (fitted to SIH's attitude steps)
    tilt_delay_s: float = 0.09
    tilt_time_constant: float = 0.14
    land_speed: float = 0.7           # MPC_LAND_SPEED
    takeoff_speed: float = 1.5        # MPC_TKO_SPEED
    spool_up_s: float = 3.0           # armed -> first possible liftoff

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"VehicleLimits.{name}: must be a finite number >= 0, got {value!r}")
        if not 0 < self.mpc_tiltmax_air_deg < 90:
            raise ValueError(f"VehicleLimits.mpc_tiltmax_air_deg: must be in (0, 90), got {self.mpc_tiltmax_air_deg}")
        if self.accel_time_constant <= 0 or self.tilt_time_constant <= 0:
            raise ValueError("VehicleLimits.accel_time_constant and tilt_time_constant: must be > 0")


class PositionControl:
    """Gains from VehicleLimits and the velocity integrator ``vel_int`` (n, 3) of n vehicles."""

    def __init__(self, n: int, limits: VehicleLimits):
        self.vel_int = np.zeros((n, 3))
        self.set_limits(limits)

    def set_limits(self, limits: VehicleLimits) -> None:
        self.limits = L = limits
        self.kp_pos = np.array([L.mpc_xy_p, L.mpc_xy_p, L.mpc_z_p])
        self.kp_vel = np.array([L.mpc_xy_vel_p_acc, L.mpc_xy_vel_p_acc, L.mpc_z_vel_p_acc])
        self.ki_vel = np.array([L.mpc_xy_vel_i_acc, L.mpc_xy_vel_i_acc, L.mpc_z_vel_i_acc])
        self.kd_vel = np.array([L.mpc_xy_vel_d_acc, L.mpc_xy_vel_d_acc, L.mpc_z_vel_d_acc])
        self.tan_tilt = math.tan(math.radians(L.mpc_tiltmax_air_deg))
        if L.vel_time_constant > 0:  # first-order velocity loop: u = (v_sp - v) / tau, no I, no D
            self.kp_vel = np.full(3, 1.0 / L.vel_time_constant)
            self.ki_vel = np.zeros(3)
            self.kd_vel = np.zeros(3)
        with np.errstate(divide="ignore"):
            self.arw = np.where(self.kp_vel > 0, 2.0 / self.kp_vel, 0.0)

    def __call__(self, has_p: np.ndarray, pos_sp0: np.ndarray, vel_ff0: np.ndarray, has_vff: np.ndarray,
                 acc_ff0: np.ndarray, vz_up: np.ndarray, p_fb: np.ndarray, v_fb: np.ndarray, acc: np.ndarray,
                 drag: np.ndarray, dt: float) -> np.ndarray:
        """PX4 position -> velocity -> acceleration loop for all vehicles: returns the saturated
        thrust acceleration setpoint (n, 3), net of gravity. The setpoint arrays (n, 3) are NaN-free
        with masks: ``has_p`` position given, ``pos_sp0``, ``vel_ff0`` (+ ``has_vff``), ``acc_ff0``;
        ``vz_up`` (n,) the climb-rate limit; ``p_fb``, ``v_fb`` the flown (estimated) state, ``acc``
        the vehicle's acceleration (D term). ``drag`` (n, 3) is the drag
        acceleration now: MPC_ACC_* bound the vehicle's acceleration (thrust + drag), the tilt
        limit bounds the thrust."""
        L = self.limits
        v_sp = np.where(has_p, self.kp_pos * (pos_sp0 - p_fb) + vel_ff0, vel_ff0)
        has_v = has_p | has_vff
        # velocity limits: horizontal norm, vertical up/down
        nh = np.hypot(v_sp[:, 0], v_sp[:, 1])
        v_sp[:, :2] *= np.minimum(1.0, L.mpc_xy_vel_max / np.maximum(nh, 1e-9))[:, None]
        v_sp[:, 2] = np.minimum(np.maximum(v_sp[:, 2], -vz_up), L.mpc_z_vel_max_dn)
        err = np.where(has_v, v_sp - v_fb, 0.0)
        u = np.where(has_v, self.kp_vel * err + self.vel_int - self.kd_vel * acc, 0.0) + acc_ff0
        # acceleration limits on what the vehicle does (thrust + drag), horizontal norm, vertical
        k = u + drag
        kz = np.minimum(np.maximum(k[:, 2], -L.mpc_acc_up_max), L.mpc_acc_down_max)
        kh = np.hypot(k[:, 0], k[:, 1])
        s = np.minimum(1.0, L.mpc_acc_hor_max / np.maximum(kh, 1e-9))
        u_sat = np.empty_like(u)
        u_sat[:, 0] = k[:, 0] * s - drag[:, 0]
        u_sat[:, 1] = k[:, 1] * s - drag[:, 1]
        u_sat[:, 2] = kz - drag[:, 2]
        # tilt limit on the thrust; vertical thrust priority as in PX4
        h_max = self.tan_tilt * np.maximum(G - u_sat[:, 2], 0.0)
        uh = np.hypot(u_sat[:, 0], u_sat[:, 1])
        u_sat[:, :2] *= np.minimum(1.0, h_max / np.maximum(uh, 1e-9))[:, None]
        # integrator with PX4's tracking anti-windup (Rundqwist): unwind while saturated
        self.vel_int += np.where(has_v, self.ki_vel * dt * (err - self.arw * (u - u_sat)), 0.0)
        np.clip(self.vel_int[:, 2], -G, G, out=self.vel_int[:, 2])
        return u_sat
