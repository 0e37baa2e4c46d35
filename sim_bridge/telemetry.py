"""Telemetry: default stream rates per link, the per-step snapshot they are built from, and one
builder per message. Telemetry reports the *estimate* (EstimateModel); HIL_STATE_QUATERNION is truth.

Each vehicle's local frame is PX4's: NED with its origin at the vehicle's own home (the ground
point below its spawn), so LOCAL_POSITION_NED starts near (0, 0, 0) for every vehicle, as with
several PX4 SITL instances. GLOBAL_POSITION_INT is home lat/lon/alt plus that local offset.
"""

from __future__ import annotations



import math
from functools import cached_property

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from offboard.core.rotation import to_dcm
from offboard.core.geodesy import GeoReference
from sim_bridge.framing import FrameEncoder

HEARTBEAT, SYS_STATUS, ATTITUDE, ATTITUDE_QUATERNION = 0, 1, 30, 31
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, HIL_STATE_QUATERNION = 32, 33, 115
AUTOPILOT_VERSION, HOME_POSITION, EXTENDED_SYS_STATE = 148, 242, 245

# streamable messages, in a fixed column order of the scheduler's arrays
STREAMS = (HEARTBEAT, SYS_STATUS, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
           GLOBAL_POSITION_INT, HIL_STATE_QUATERNION, HOME_POSITION, EXTENDED_SYS_STATE)
COLUMN = {m: i for i, m in enumerate(STREAMS)}
# messages REQUEST_MESSAGE can produce once
REQUESTABLE = set(STREAMS) | {AUTOPILOT_VERSION}

# Default rates (Hz). PX4's "onboard" mode streams more (ATTITUDE 100 Hz, GLOBAL_POSITION_INT 50 Hz);
# these are trimmed to what an offboard client reads so one process can serve 200 vehicles.
ONBOARD_RATES = {HEARTBEAT: 1.0, SYS_STATUS: 2.0, ATTITUDE: 10.0, ATTITUDE_QUATERNION: 30.0,
                 LOCAL_POSITION_NED: 30.0, GLOBAL_POSITION_INT: 10.0, HIL_STATE_QUATERNION: 0.0,
                 HOME_POSITION: 0.5, EXTENDED_SYS_STATE: 2.0}
GCS_RATES = {HEARTBEAT: 1.0, SYS_STATUS: 1.0, ATTITUDE: 0.0, ATTITUDE_QUATERNION: 0.0,
             LOCAL_POSITION_NED: 0.0, GLOBAL_POSITION_INT: 2.0, HIL_STATE_QUATERNION: 0.0,
             HOME_POSITION: 0.5, EXTENDED_SYS_STATE: 1.0}

PX4_FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255  # 1.16.0 official
PX4_CAPABILITIES = (1 | 4 | 8 | 16 | 32 | 64 | 128 | 256 | 8192)  # mission float/int, command_int, bytewise
                                                                 # params, ftp, attitude/local/global targets, mavlink2
SENSORS = (1 | 2 | 4 | 8 | 32 | 1024 | 2048 | 4096 | 8192 | 32768 | 65536 | (1 << 21) | (1 << 25))


class Snapshot:
    """Everything telemetry needs at one sim instant, computed lazily and vectorised over vehicles."""

    def __init__(self, t: float, fleet, est_pos, est_vel, origin, home_lla):
        self.t = t
        self.fleet = fleet
        self.est_pos = est_pos
        self.est_vel = est_vel
        self.origin = origin
        self.home_lla = home_lla  # (n, 3): lat deg, lon deg, alt m AMSL

    @cached_property
    def time_boot_ms(self) -> int:
        return int(self.t * 1000.0) & 0xFFFFFFFF

    @cached_property
    def attitude(self):
        q, euler = self.fleet.attitude()
        return np.asarray(q, float), np.asarray(euler, float)

    @cached_property
    def local_array(self) -> np.ndarray:
        """(n, 6) x, y, z, vx, vy, vz of the estimate in each vehicle's own local frame."""
        return np.hstack([self.est_pos - self.origin, self.est_vel])

    @cached_property
    def local(self) -> list:
        return self.local_array.tolist()

    def _global(self, pos_local, vel):
        lat, lon, alt = GeoReference(*self.home_lla.T).to_geodetic(pos_local)  # per-vehicle homes
        return np.column_stack([
            np.round(lat * 1e7), np.round(lon * 1e7), np.round(alt * 1000), np.round(-pos_local[:, 2] * 1000),
            np.clip(np.round(vel * 100), -32768, 32767)[:, 0], np.clip(np.round(vel * 100), -32768, 32767)[:, 1],
            np.clip(np.round(vel * 100), -32768, 32767)[:, 2]]).astype(np.int64)

    @cached_property
    def global_est_array(self) -> np.ndarray:
        """(n, 7) int64: lat, lon (degE7), alt, relative_alt (mm), vx, vy, vz (cm/s) of the estimate."""
        return self._global(self.est_pos - self.origin, self.est_vel)

    @cached_property
    def global_est(self) -> list:
        return self.global_est_array.tolist()

    @cached_property
    def global_truth_array(self) -> np.ndarray:
        return self._global(np.asarray(self.fleet.pos, float) - self.origin, np.asarray(self.fleet.vel, float))

    @cached_property
    def global_truth(self) -> list:
        return self.global_truth_array.tolist()

    @cached_property
    def heading_array(self) -> np.ndarray:
        return (np.round(np.degrees(np.mod(np.asarray(self.fleet.yaw, float), 2 * np.pi)) * 100) % 36000).astype(int)

    @cached_property
    def heading_cdeg(self) -> list:
        return self.heading_array.tolist()

    @cached_property
    def rates(self) -> list:
        yr = np.asarray(self.fleet.yaw_rate, float)
        return np.column_stack([np.zeros_like(yr), np.zeros_like(yr), yr]).tolist()

    @cached_property
    def accel_mg_array(self) -> np.ndarray:
        """Specific force in body axes, milli-g (HIL_STATE_QUATERNION)."""
        q, _ = self.attitude
        f = np.asarray(self.fleet.acc, float) - np.array([0.0, 0.0, 9.80665])
        body = np.einsum("nji,nj->ni", to_dcm(q), f)
        return np.clip(np.round(body / 9.80665 * 1000), -32768, 32767).astype(int)

    @cached_property
    def accel_mg(self) -> list:
        return self.accel_mg_array.tolist()


def send(mav, msg_id: int, k: int, snap: Snapshot, vehicle, errors: int = 0) -> bool:
    """Build and send message ``msg_id`` for vehicle ``k`` on link ``mav``; False if not buildable."""
    if msg_id == HEARTBEAT:
        mav.heartbeat_send(2, 12, vehicle.base_mode(), vehicle.custom_mode(), vehicle.system_status(), 3)
    elif msg_id == LOCAL_POSITION_NED:
        x, y, z, vx, vy, vz = snap.local[k]
        mav.local_position_ned_send(snap.time_boot_ms, x, y, z, vx, vy, vz)
    elif msg_id == ATTITUDE_QUATERNION:
        q = snap.attitude[0][k]
        r = snap.rates[k]
        mav.attitude_quaternion_send(snap.time_boot_ms, q[0], q[1], q[2], q[3], r[0], r[1], r[2])
    elif msg_id == ATTITUDE:
        e = snap.attitude[1][k]
        r = snap.rates[k]
        mav.attitude_send(snap.time_boot_ms, e[0], e[1], e[2], r[0], r[1], r[2])
    elif msg_id == GLOBAL_POSITION_INT:
        lat, lon, alt, rel, vx, vy, vz = snap.global_est[k]
        mav.global_position_int_send(snap.time_boot_ms, lat, lon, alt, rel, vx, vy, vz, snap.heading_cdeg[k])
    elif msg_id == HIL_STATE_QUATERNION:
        lat, lon, alt, _, vx, vy, vz = snap.global_truth[k]
        q = snap.attitude[0][k].tolist()
        r = snap.rates[k]
        a = snap.accel_mg[k]
        tas = int(min(65535, math.hypot(vx, vy, vz)))
        mav.hil_state_quaternion_send(int(snap.t * 1e6), q, r[0], r[1], r[2], lat, lon, alt, vx, vy, vz,
                                      tas, tas, a[0], a[1], a[2])
    elif msg_id == SYS_STATUS:
        mav.sys_status_send(SENSORS, SENSORS, SENSORS, 150, 16200, 500, 100, 0, min(errors, 65535), 0, 0, 0, 0)
    elif msg_id == EXTENDED_SYS_STATE:
        mav.extended_sys_state_send(0, vehicle.landed_state())
    elif msg_id == HOME_POSITION:
        lat, lon, alt = snap.home_lla[k]
        mav.home_position_send(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                               0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(snap.t * 1e6))
    elif msg_id == AUTOPILOT_VERSION:
        mav.autopilot_version_send(PX4_CAPABILITIES, PX4_FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                   0, 0, 0x5349_4D00 + k + 1)
    else:
        return False
    return True


# ------------------------------------------------------------------ batched encoding (the hot path)

_CLASSES = {HEARTBEAT: mavlink2.MAVLink_heartbeat_message, SYS_STATUS: mavlink2.MAVLink_sys_status_message,
            ATTITUDE: mavlink2.MAVLink_attitude_message,
            ATTITUDE_QUATERNION: mavlink2.MAVLink_attitude_quaternion_message,
            LOCAL_POSITION_NED: mavlink2.MAVLink_local_position_ned_message,
            GLOBAL_POSITION_INT: mavlink2.MAVLink_global_position_int_message,
            HIL_STATE_QUATERNION: mavlink2.MAVLink_hil_state_quaternion_message,
            HOME_POSITION: mavlink2.MAVLink_home_position_message,
            EXTENDED_SYS_STATE: mavlink2.MAVLink_extended_sys_state_message}
ENCODERS = {m: FrameEncoder(c) for m, c in _CLASSES.items()}  # every stream in STREAMS


def fill(msg_id: int, rec: np.ndarray, snap: Snapshot, ks: np.ndarray, vehicles, errors: np.ndarray) -> np.ndarray:
    """The payload records of stream ``msg_id`` for vehicles ``ks`` (one row each): the values
    ``send`` gives pymavlink, vectorised. ``errors`` (len(ks),) is SYS_STATUS errors_comm."""
    if msg_id == LOCAL_POSITION_NED:
        loc = snap.local_array[ks]
        rec["time_boot_ms"] = snap.time_boot_ms
        for i, f in enumerate(("x", "y", "z", "vx", "vy", "vz")):
            rec[f] = loc[:, i]
    elif msg_id == ATTITUDE_QUATERNION:
        q = snap.attitude[0][ks]
        rec["time_boot_ms"] = snap.time_boot_ms
        for i, f in enumerate(("q1", "q2", "q3", "q4")):
            rec[f] = q[:, i]
        rec["yawspeed"] = np.asarray(snap.fleet.yaw_rate, float)[ks]
    elif msg_id == ATTITUDE:
        e = snap.attitude[1][ks]
        rec["time_boot_ms"] = snap.time_boot_ms
        rec["roll"], rec["pitch"], rec["yaw"] = e[:, 0], e[:, 1], e[:, 2]
        rec["yawspeed"] = np.asarray(snap.fleet.yaw_rate, float)[ks]
    elif msg_id == GLOBAL_POSITION_INT:
        g = snap.global_est_array[ks]
        rec["time_boot_ms"] = snap.time_boot_ms
        for i, f in enumerate(("lat", "lon", "alt", "relative_alt", "vx", "vy", "vz")):
            rec[f] = g[:, i]
        rec["hdg"] = snap.heading_array[ks]
    elif msg_id == HEARTBEAT:
        vs = [vehicles[k] for k in ks.tolist()]
        rec["type"], rec["autopilot"], rec["mavlink_version"] = 2, 12, 3
        rec["base_mode"] = [v.base_mode() for v in vs]
        rec["custom_mode"] = [v.custom_mode() for v in vs]
        rec["system_status"] = [v.system_status() for v in vs]
    elif msg_id == SYS_STATUS:
        for f in ("onboard_control_sensors_present", "onboard_control_sensors_enabled",
                  "onboard_control_sensors_health"):
            rec[f] = SENSORS
        rec["load"], rec["voltage_battery"], rec["current_battery"], rec["battery_remaining"] = 150, 16200, 500, 100
        rec["errors_comm"] = np.minimum(errors, 65535)
    elif msg_id == EXTENDED_SYS_STATE:
        rec["landed_state"] = [vehicles[k].landed_state() for k in ks.tolist()]
    elif msg_id == HOME_POSITION:
        h = snap.home_lla[ks]
        rec["latitude"] = np.round(h[:, 0] * 1e7)
        rec["longitude"] = np.round(h[:, 1] * 1e7)
        rec["altitude"] = np.round(h[:, 2] * 1000)
        rec["q"][:, 0] = 1.0
        rec["time_usec"] = int(snap.t * 1e6)
    elif msg_id == HIL_STATE_QUATERNION:
        g = snap.global_truth_array[ks]
        rec["time_usec"] = int(snap.t * 1e6)
        rec["attitude_quaternion"] = snap.attitude[0][ks]
        rec["yawspeed"] = np.asarray(snap.fleet.yaw_rate, float)[ks]
        rec["lat"], rec["lon"], rec["alt"] = g[:, 0], g[:, 1], g[:, 2]
        rec["vx"], rec["vy"], rec["vz"] = g[:, 4], g[:, 5], g[:, 6]
        # as send(): int(min(65535, hypot)); a sqrt of an integer sum truncates as hypot does
        tas = np.minimum(65535, np.floor(np.sqrt(np.sum(g[:, 4:7].astype(float) ** 2, axis=1))))
        rec["ind_airspeed"] = rec["true_airspeed"] = tas
        a = snap.accel_mg_array[ks]
        rec["xacc"], rec["yacc"], rec["zacc"] = a[:, 0], a[:, 1], a[:, 2]
    else:
        raise KeyError(f"no batched encoder for message {msg_id}")
    return rec


class StreamSchedule:
    """Next-due times for every (link, stream), vectorised. Rates are in sim time."""

    def __init__(self, n_links: int, default_rates: list[dict[int, float]], t0: float = 0.0,
                 rng: np.random.Generator | None = None):
        rng = rng or np.random.default_rng(0)
        self.default = np.array([[r.get(m, 0.0) for m in STREAMS] for r in default_rates], dtype=float)
        with np.errstate(divide="ignore"):
            self.interval = np.where(self.default > 0, 1.0 / np.maximum(self.default, 1e-12), np.inf)
        # one random phase per link spreads the load of many vehicles over each period; the streams
        # of one link share it, so messages due together leave in one datagram (as PX4 batches)
        phase = rng.random((self.interval.shape[0], 1))
        self.next_due = t0 + np.where(np.isfinite(self.interval), phase * np.minimum(self.interval, 1.0), np.inf)

    def due(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        links, cols = np.nonzero(self.next_due <= t)
        if len(links):
            nxt = self.next_due[links, cols] + self.interval[links, cols]
            # fell behind by more than a period: do not burst, restart from now
            self.next_due[links, cols] = np.where(nxt <= t, t + self.interval[links, cols], nxt)
        return links, cols

    def set_interval(self, link: int, msg_id: int, interval_us: float, t: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, > 0 microseconds."""
        if msg_id not in COLUMN:
            return False
        c = COLUMN[msg_id]
        if interval_us == 0:
            iv = 1.0 / self.default[link, c] if self.default[link, c] > 0 else np.inf
        elif interval_us < 0:
            iv = np.inf
        else:
            iv = max(interval_us * 1e-6, 1e-3)
        self.interval[link, c] = iv
        self.next_due[link, c] = t if np.isfinite(iv) else np.inf
        return True
