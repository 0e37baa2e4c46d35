"""PX4 commander behaviour of one simulated vehicle: modes, arming, failsafes, commands, and the
offboard setpoints (SET_POSITION_TARGET_LOCAL_NED read by ``offboard.core.setpoint.decode``). No
I/O: the server feeds it messages and sim time.

Every timer runs on the simulator clock (sim seconds), so faster-than-real-time runs keep PX4's
timings in sim time. The vehicle publishes its next wake-up time into a shared ``deadlines`` array so
the server can find due vehicles with one vectorised comparison per physics step.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from offboard.core.setpoint import Setpoint
from sim_bridge.params import ParamTable

log = logging.getLogger("sim_bridge.commander")

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4

# name -> (main_mode, sub_mode, base_mode flags besides CUSTOM_MODE_ENABLED and SAFETY_ARMED)
MODES: dict[str, tuple[int, int, int]] = {
    "POSCTL": (3, 0, 64 + 16 + 8),   # manual input + stabilize + guided -> base 89 / 217
    "TAKEOFF": (4, 2, 16 + 8 + 4),   # stabilize + guided + auto -> 29 / 157
    "HOLD": (4, 3, 16 + 8 + 4),
    "RTL": (4, 5, 16 + 8 + 4),
    "LAND": (4, 6, 16 + 8 + 4),
    "OFFBOARD": (6, 0, 16 + 8 + 4),
}
_BY_MAIN_SUB = {(m, s): name for name, (m, s, _) in MODES.items()}
MODES_PREVENTING_ARMING = ("RTL", "LAND")  # plus OFFBOARD while the setpoint stream is not alive

MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
FORCE_MAGIC = 21196

STREAM_MAX_GAP_S = 0.5      # >= 2 Hz
STREAM_PROOF_S = 1.0        # for more than 1 s before OFFBOARD is entered
LOSS_LATENCY_S = 0.05       # commander flags the loss ~50 ms after COM_OF_LOSS_T (observed 1.05 s)
LAND_DETECT_S = 2.0         # land detector latency; + COM_DISARM_LAND (2 s) = ~4 s after touchdown
NAV_CHECK_S = 0.05          # how often RTL progress is checked


# PX4's multicopter return-altitude cone (navigator/rtl.cpp computeReturnAltitude), defaults read
# from the SIH build (not parameters here): near home RTL does not climb, it returns and lands.
RTL_CONE_ANG_DEG = 45.0
RTL_MIN_DIST_M = 10.0
NAV_ACC_RAD_M = 2.0


def rtl_return_height(rel_ned: np.ndarray, return_alt: float) -> float:
    """PX4's RTL return height above home for a multicopter at ``rel_ned`` (NED, from home):
    2 x the distance inside NAV_ACC_RAD, the 45-degree cone out to RTL_MIN_DIST (at least
    2 x NAV_ACC_RAD), RTL_RETURN_ALT beyond; never below the current height, never above
    RTL_RETURN_ALT unless already higher."""
    dist, height = float(np.hypot(rel_ned[0], rel_ned[1])), float(-rel_ned[2])
    h = return_alt
    if dist <= NAV_ACC_RAD_M:
        h = 2.0 * dist
    else:
        if dist <= RTL_MIN_DIST_M:
            h = min(dist / math.tan(math.radians(RTL_CONE_ANG_DEG)), h)
        h = max(h, 2.0 * NAV_ACC_RAD_M)
    return height if h < height else min(h, return_alt)  # PX4's constrain(h, current, max)


class Commander:
    """Commander state of vehicle ``k``. ``fleet`` is the physics (sim_bridge.dynamics.Fleet);
    ``apply_setpoint(k, sp)`` forwards an OFFBOARD setpoint to the (delayed) physics input;
    ``home`` is the home position in the physics NED frame (metres)."""

    def __init__(self, k: int, fleet, params: ParamTable, home: np.ndarray, deadlines: np.ndarray,
                 apply_setpoint, *, airborne: bool = False, t: float = 0.0, on_leave_offboard=None):
        self.k = k
        self.fleet = fleet
        self.params = params
        self.home = np.asarray(home, dtype=float)
        self._deadlines = deadlines
        self._apply = apply_setpoint
        self._leave_offboard = on_leave_offboard
        self.mode = "HOLD"
        self.last_sp_t = -math.inf
        self.stream_start_t = -math.inf
        self.last_setpoint: Setpoint | None = None
        self.arm_t = -math.inf
        self.touchdown_t: float | None = None
        self.took_off = airborne
        self.rtl_phase: str | None = None
        self.takeoff_alt = 0.0
        self.ignored_setpoints = 0
        self.offboard_losses = 0
        # in PX4's offboard-loss fallback (a mode fallback: the user still intends OFFBOARD, and PX4
        # returns to it as soon as setpoints arrive again, unless a mode command or a disarm came between)
        self.offboard_fallback = False
        self.events: list[tuple[float, str]] = []  # (sim t, what) mode/arming transitions, for tests/logs
        if airborne:
            fleet.arm(k, True)
            fleet.hold(k)
        self._reschedule(t)

    # ---- state ---------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return bool(self.fleet.armed[self.k])

    def custom_mode(self) -> int:
        main, sub, _ = MODES[self.mode]
        return (main << 16) | (sub << 24)

    def base_mode(self) -> int:
        return 1 | MODES[self.mode][2] | (128 if self.armed else 0)

    def system_status(self) -> int:
        return 4 if self.armed else 3

    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 on ground, 2 in air, 3 takeoff, 4 landing."""
        if self.fleet.landed[self.k]:
            return 1
        if self.mode == "TAKEOFF":
            return 3
        if self.mode == "LAND" or self.rtl_phase == "land":
            return 4
        return 2

    def stream_alive(self, t: float) -> bool:
        """PX4's offboard proof of life: setpoints at >= 2 Hz for more than 1 s."""
        return t - self.last_sp_t <= STREAM_MAX_GAP_S and self.last_sp_t - self.stream_start_t >= STREAM_PROOF_S

    def _set_mode(self, t: float, mode: str, why: str) -> None:
        if mode != self.mode:
            if self.mode == "OFFBOARD" and self._leave_offboard is not None:
                self._leave_offboard(self.k)  # a delayed setpoint must not override the new mode
            log.info("vehicle %d: %s -> %s (%s) at t=%.3f", self.k + 1, self.mode, mode, why, t)
            self.events.append((t, f"mode {mode}"))
        self.mode = mode
        self.rtl_phase = None
        if not self.armed:
            return
        if mode in ("HOLD", "POSCTL"):
            self.fleet.hold(self.k)
        elif mode == "LAND":
            self.fleet.land(self.k)
        elif mode == "TAKEOFF":
            self._start_takeoff()
        elif mode == "RTL":
            self._start_rtl()
        elif mode == "OFFBOARD" and self.last_setpoint is not None:
            self._apply(self.k, self.last_setpoint)

    def _arm(self, t: float, armed: bool, why: str) -> None:
        if armed == self.armed:
            return
        self.fleet.arm(self.k, armed)
        self.events.append((t, "armed" if armed else "disarmed"))
        log.info("vehicle %d: %s (%s) at t=%.3f", self.k + 1, "armed" if armed else "disarmed", why, t)
        if armed:
            self.arm_t = t
            self.took_off = not bool(self.fleet.landed[self.k])
            self.touchdown_t = None
            self._set_mode(t, self.mode, "arm")
        else:
            self.touchdown_t = None
            self.rtl_phase = None
            self.offboard_fallback = False
            if self.mode in MODES_PREVENTING_ARMING or self.mode == "TAKEOFF":
                # PX4 resets the user intention to HOLD on disarm in a mode that cannot arm
                self._set_mode(t, "HOLD", "disarmed")

    # ---- navigation modes ------------------------------------------------------------------------
    def _start_takeoff(self) -> None:
        self.takeoff_alt = self.params["MIS_TAKEOFF_ALT"] if self.takeoff_alt <= 0 else self.takeoff_alt
        self.fleet.takeoff(self.k, self.takeoff_alt)

    def _start_rtl(self) -> None:
        self.rtl_phase = "climb"
        pos = self.fleet.pos[self.k]
        z = self.home[2] - rtl_return_height(pos - self.home, self.params["RTL_RETURN_ALT"])
        self._rtl_z = z
        self.fleet.command(self.k, "position", pos=np.array([pos[0], pos[1], z]))

    def _navigate(self, t: float) -> None:
        pos = self.fleet.pos[self.k]
        if self.mode == "RTL" and self.armed:
            if self.rtl_phase == "climb" and abs(pos[2] - self._rtl_z) < 0.5:
                self.rtl_phase = "return"
                self.fleet.command(self.k, "position",
                                   pos=np.array([self.home[0], self.home[1], self._rtl_z]))
            elif self.rtl_phase == "return" and np.hypot(*(pos[:2] - self.home[:2])) < 1.0:
                self.rtl_phase = "land"
                self.fleet.land(self.k)

    # ---- inputs --------------------------------------------------------------------------------
    def on_setpoint(self, t: float, sp: Setpoint, apply: bool = True) -> None:
        if t - self.last_sp_t > STREAM_MAX_GAP_S:
            self.stream_start_t = t
        self.last_sp_t = t
        self.last_setpoint = sp
        if self.offboard_fallback and self.armed:
            self.offboard_fallback = False
            self._set_mode(t, "OFFBOARD", "offboard signal regained")  # applies sp
        elif apply and self.mode == "OFFBOARD" and self.armed:
            self._apply(self.k, sp)
        self._reschedule(t)

    def on_physics_event(self, t: float, what: str) -> None:
        self.events.append((t, what))
        if what == "touchdown":
            self.touchdown_t = t
        elif what == "liftoff":
            self.touchdown_t = None
            self.took_off = True
        elif what == "takeoff_complete" and self.mode == "TAKEOFF":
            self.takeoff_alt = 0.0
            self._set_mode(t, "HOLD", "takeoff complete")
        self._reschedule(t)

    def command(self, t: float, cmd: int, p: list[float]) -> int:
        """COMMAND_LONG/COMMAND_INT for the commander; returns MAV_RESULT."""
        try:
            if cmd == MAV_CMD_COMPONENT_ARM_DISARM:
                return self._cmd_arm(t, p)
            if cmd == MAV_CMD_DO_SET_MODE:
                return self._cmd_set_mode(t, p)
            if cmd in (MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_LAND, MAV_CMD_NAV_RETURN_TO_LAUNCH):
                self.offboard_fallback = False  # the user took over
            if cmd == MAV_CMD_NAV_TAKEOFF:
                alt = p[6]
                self.takeoff_alt = (alt - self._home_amsl) if math.isfinite(alt) and alt != 0 else 0.0
                self._set_mode(t, "TAKEOFF", "NAV_TAKEOFF")
                return ACCEPTED
            if cmd == MAV_CMD_NAV_LAND:
                self._set_mode(t, "LAND", "NAV_LAND")
                return ACCEPTED
            if cmd == MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self._set_mode(t, "RTL", "NAV_RETURN_TO_LAUNCH")
                return ACCEPTED
            return UNSUPPORTED
        finally:
            self._reschedule(t)

    _home_amsl = 0.0  # set by the server: home altitude AMSL (m) for NAV_TAKEOFF's param7

    def _cmd_arm(self, t: float, p: list[float]) -> int:
        force = int(round(p[1])) == FORCE_MAGIC if math.isfinite(p[1]) else False
        if p[0] >= 0.5:
            if self.armed:
                return ACCEPTED
            if not force and (self.mode in MODES_PREVENTING_ARMING
                              or (self.mode == "OFFBOARD" and not self.stream_alive(t))):
                log.info("vehicle %d: arming refused in %s", self.k + 1, self.mode)
                return TEMPORARILY_REJECTED
            self._arm(t, True, "command")
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not force and not self.fleet.landed[self.k]:
            return TEMPORARILY_REJECTED  # PX4: disarming in flight only when forced
        self._arm(t, False, "command")
        return ACCEPTED

    def _cmd_set_mode(self, t: float, p: list[float]) -> int:
        if not all(math.isfinite(x) for x in p[:3]) or not (int(p[0]) & 1):
            return UNSUPPORTED
        name = _BY_MAIN_SUB.get((int(p[1]), int(p[2]) if int(p[1]) == 4 else 0))
        if int(p[1]) == 4 and int(p[2]) == 0:
            name = "HOLD"  # AUTO without sub mode: PX4 picks LOITER
        if name is None:
            return TEMPORARILY_REJECTED  # a mode this simulator does not fly (manual, mission, ...)
        if name != "OFFBOARD":
            self.offboard_fallback = False  # the user took over
        if name == "OFFBOARD" and self.armed and not self.stream_alive(t):
            # PX4 quirk: ACKed ACCEPTED, but the vehicle stays in its old mode
            log.info("vehicle %d: OFFBOARD requested without setpoint stream: staying in %s", self.k + 1, self.mode)
            return ACCEPTED
        self._set_mode(t, name, "DO_SET_MODE")
        return ACCEPTED

    # ---- timers --------------------------------------------------------------------------------
    def _reschedule(self, t: float) -> None:
        d = math.inf
        if self.armed:
            if self.mode == "OFFBOARD":
                d = min(d, self.last_sp_t + self.params["COM_OF_LOSS_T"] + LOSS_LATENCY_S)
            prflt = self.params["COM_DISARM_PRFLT"]
            if not self.took_off and prflt > 0:
                d = min(d, self.arm_t + prflt)
            if self.touchdown_t is not None and self.params["COM_DISARM_LAND"] >= 0:
                d = min(d, self.touchdown_t + LAND_DETECT_S + self.params["COM_DISARM_LAND"])
            if self.rtl_phase in ("climb", "return"):
                d = min(d, t + NAV_CHECK_S)
        self._deadlines[self.k] = d

    def tick(self, t: float) -> None:
        """Called when sim time reached this vehicle's deadline."""
        if self.armed:
            if self.mode == "OFFBOARD" and t >= self.last_sp_t + self.params["COM_OF_LOSS_T"] + LOSS_LATENCY_S:
                self._offboard_lost(t)
            prflt = self.params["COM_DISARM_PRFLT"]
            if self.armed and not self.took_off and prflt > 0 and t >= self.arm_t + prflt:
                self._arm(t, False, "no takeoff within COM_DISARM_PRFLT")
            if (self.armed and self.touchdown_t is not None and self.params["COM_DISARM_LAND"] >= 0
                    and t >= self.touchdown_t + LAND_DETECT_S + self.params["COM_DISARM_LAND"]):
                self._arm(t, False, "landed")
            if self.armed:
                self._navigate(t)
        self._reschedule(t)

    def _offboard_lost(self, t: float) -> None:
        self.offboard_losses += 1
        self.events.append((t, "offboard lost"))
        act = int(self.params["COM_OBL_RC_ACT"])
        log.warning("vehicle %d: offboard setpoints lost at t=%.3f (last %.3f), COM_OBL_RC_ACT=%d",
                    self.k + 1, t, self.last_sp_t, act)
        self.offboard_fallback = True  # ended by setpoints again, a mode command or a disarm (6, 7 below)
        if self.fleet.landed[self.k]:  # still on the ground: no RTL/LAND flight, stay (pre-flight disarm follows)
            self._set_mode(t, "HOLD", "offboard lost on the ground")
        elif act in (0, 1, 2, 3):  # position/altitude/manual need RC; without RC PX4 falls back to Return
            self._set_mode(t, "RTL", "offboard lost")
        elif act == 4:
            self._set_mode(t, "LAND", "offboard lost")
        elif act == 5:
            self._set_mode(t, "HOLD", "offboard lost")
        else:  # 6 terminate, 7 disarm: motors off
            self._set_mode(t, "HOLD", "offboard lost")
            self._arm(t, False, "offboard lost: terminate/disarm")

