"""Getting a PX4 vehicle into OFFBOARD, armed and (optionally) airborne.

    1. wait for the autopilot's HEARTBEAT (sysid checked)
    2. stream setpoint_fn() at rate_hz for proof_of_life_s (PX4 wants > 1 s at >= 2 Hz)
    3. DO_SET_MODE OFFBOARD, confirmed from HEARTBEAT (an ACK alone proves nothing)
    4. arm if disarmed, confirmed from HEARTBEAT
    5. if climb_to is given and the vehicle is below it: stream a climb until within tolerance
Each step that fails logs the refusal in words and the whole sequence is retried after
``backoff * 2**attempt`` seconds; the stream keeps running through the pause so that PX4 never
sees a gap. The stream stops when this returns: the caller's control loop must take over
within COM_OF_LOSS_T (1 s).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable

from ..tasks import beside
from .px4 import MavlinkVehicle, SysidMismatch
from .setpoints import Setpoint, SetpointError, send_setpoint, velocity

_log = logging.getLogger(__name__)
CLIMB_XY_KP = 1.0  # 1/s: the climb's horizontal position hold
CLIMB_XY_MAX_MPS = 0.5
CLIMB_ACCEL_MPS2 = 1.0  # the climb's velocity command changes no faster (from the hold before it)
CLIMB_FIRST_STEP_S = 0.05  # the first command's step: one period of the 20 Hz handshake stream


class HandshakeError(RuntimeError):
    """OFFBOARD could not be entered after all retries; the message names the last refusal."""


async def _stream(vehicle: MavlinkVehicle, setpoint_fn: Callable[[], Setpoint | None], rate_hz: float,
                  counts: dict, log: logging.Logger) -> None:
    period = 1.0 / rate_hz
    nxt = time.monotonic()
    while True:
        try:
            sp = setpoint_fn()
        except SetpointError as e:  # never reaches the wire; PX4 just sees a thinner stream
            log.error("sysid %s: handshake setpoint refused: %s", vehicle.target_system, e)
            sp = None
        if sp is not None:
            send_setpoint(vehicle, sp)
            counts["sent"] += 1
        nxt += period
        await asyncio.sleep(max(nxt - time.monotonic(), 0.0))


async def enter_offboard(vehicle: MavlinkVehicle, setpoint_fn: Callable[[], Setpoint | None], *,
                         climb_to: float | None = None, proof_of_life_s: float = 1.2, rate_hz: float = 20,
                         retries: int = 5, backoff: float = 1.0, log: logging.Logger = _log,
                         heartbeat_timeout: float = 5.0, climb_speed: float = 1.0,
                         climb_tolerance: float = 0.3, climb_timeout: float = 30.0,
                         mode_timeout: float = 3.0) -> dict:
    """Bring ``vehicle`` into OFFBOARD, armed; climb to ``climb_to`` m (height above the local
    origin) if given. ``setpoint_fn()`` gives the setpoint to stream (None: nothing this tick).
    Returns {"attempts", "setpoints", "seconds"}; raises HandshakeError after ``retries``."""
    sysid = vehicle.target_system
    t_start = time.monotonic()
    try:
        await vehicle.wait_heartbeat(heartbeat_timeout)
    except (TimeoutError, SysidMismatch) as e:
        raise HandshakeError(str(e)) from e
    counts = {"sent": 0}
    current = {"fn": setpoint_fn}
    died: list[Exception] = []  # setpoint_fn raised something other than SetpointError

    async def stream() -> None:
        try:
            await _stream(vehicle, lambda: current["fn"](), rate_hz, counts, log)
        except Exception as e:
            died.append(e)

    # the stream is a child task: it ends with this call
    return await beside(stream(), lambda _task: _attempts(
        vehicle, setpoint_fn, current, counts, died, climb_to, proof_of_life_s, retries, backoff, log, climb_speed,
        climb_tolerance, climb_timeout, mode_timeout, t_start), f"handshake-stream-{sysid}")


async def _attempts(vehicle, setpoint_fn, current, counts, died, climb_to, proof_of_life_s, retries, backoff,
                    log, climb_speed, climb_tolerance, climb_timeout, mode_timeout, t_start) -> dict:
    sysid = vehicle.target_system
    for attempt in range(retries):
        if attempt:
            pause = backoff * 2 ** (attempt - 1)
            log.warning("sysid %s: offboard attempt %d/%d failed: %s; retrying in %.1f s",
                        sysid, attempt, retries, vehicle.last_error, pause)
            await asyncio.sleep(pause)
        vehicle.last_error = ""
        current["fn"] = setpoint_fn
        sent0 = counts["sent"]
        await asyncio.sleep(proof_of_life_s)
        if died:
            raise HandshakeError(f"sysid {sysid}: setpoint stream died: {died[0]!r}") from died[0]
        no_stream = counts["sent"] == sent0
        if no_stream:
            log.warning("sysid %s: no setpoint streamed for %.1f s before requesting OFFBOARD/arming",
                        sysid, proof_of_life_s)
        if vehicle.state.mode != "OFFBOARD":
            if not await vehicle.set_mode("OFFBOARD", confirm_timeout=mode_timeout):
                log.warning("%s", vehicle.last_error)
                continue
            log.info("sysid %s: OFFBOARD confirmed from HEARTBEAT", sysid)
        if not vehicle.state.armed:
            if not await vehicle.arm():
                if no_stream and vehicle.state.mode == "OFFBOARD":
                    vehicle.last_error += " (OFFBOARD without a setpoint stream?)"
                log.warning("%s", vehicle.last_error)
                continue
            log.info("sysid %s: armed (HEARTBEAT)", sysid)
        if climb_to is not None and not vehicle.state.altitude >= climb_to - climb_tolerance:  # NaN: unknown
            if not await _climb(vehicle, current, climb_to, climb_speed, climb_tolerance, climb_timeout, log):
                continue
        if vehicle.state.mode == "OFFBOARD" and vehicle.state.armed:
            log.info("sysid %s: flying in OFFBOARD after %d attempt(s), %.1f s", sysid, attempt + 1,
                     time.monotonic() - t_start)
            return {"attempts": attempt + 1, "setpoints": counts["sent"],
                    "seconds": time.monotonic() - t_start}
        vehicle.last_error = (f"sysid {sysid}: lost OFFBOARD/arming during the handshake "
                              f"(mode {vehicle.state.mode}, armed {vehicle.state.armed})")
    reason = vehicle.last_error
    await _leave_defined(vehicle, log)
    raise HandshakeError(f"sysid {sysid}: OFFBOARD not entered after {retries} attempts: {reason}")


async def _leave_defined(vehicle: MavlinkVehicle, log: logging.Logger) -> None:
    """After a failed handshake: a disarmed vehicle parked in OFFBOARD goes back to HOLD; an
    armed one is left to PX4's offboard-loss failsafe (the stream stops now)."""
    s = vehicle.state
    if not s.armed and s.mode == "OFFBOARD":
        ok = await vehicle.set_mode("HOLD", confirm_timeout=2.0)
        log.warning("sysid %s: handshake failed: disarmed, %s", vehicle.target_system,
                    "back in HOLD" if ok else f"could not return to HOLD ({vehicle.last_error})")
    elif s.armed:
        log.error("sysid %s: handshake failed while armed in %s: setpoint stream stops, PX4's "
                  "offboard-loss failsafe (COM_OBL_RC_ACT) takes over", vehicle.target_system, s.mode)


class ClimbState:
    """The climb's memory: where it began horizontally (``xy0``, once known), its last velocity
    command ``v`` (start: the command streamed before the climb, so it continues from it) and when
    it was made (the command changes at no more than ``CLIMB_ACCEL_MPS2``)."""

    def __init__(self, v_before=None) -> None:
        self.xy0: tuple[float, float] | None = None
        v = (0.0, 0.0, 0.0) if v_before is None else tuple(float(c) for c in v_before)
        self.v = v if all(map(math.isfinite, v)) else (0.0, 0.0, 0.0)
        self.t: float | None = None


def xy_hold(state, cs: ClimbState) -> tuple[float, float]:
    """Horizontal velocity back to where the climb began (``CLIMB_XY_KP``, at most
    ``CLIMB_XY_MAX_MPS``); zero while the position is unknown."""
    x, y = float(state.position[0]), float(state.position[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        return 0.0, 0.0
    if cs.xy0 is None:
        cs.xy0 = (x, y)
    vx, vy = CLIMB_XY_KP * (cs.xy0[0] - x), CLIMB_XY_KP * (cs.xy0[1] - y)
    n = math.hypot(vx, vy)
    return (vx, vy) if n <= CLIMB_XY_MAX_MPS else (vx * CLIMB_XY_MAX_MPS / n, vy * CLIMB_XY_MAX_MPS / n)


def climb_velocity(state, climb_to: float, speed: float, cs: ClimbState,
                   now: float | None = None) -> tuple[float, float, float]:
    """The climb's velocity (NED): up at ``speed``, slowing to 0.2 ``speed`` near ``climb_to`` (m
    above home; slowly while the height is unknown), holding the horizontal position where it began
    (``xy_hold``), reached from the last command at no more than ``CLIMB_ACCEL_MPS2`` (no step from
    the hold streamed before it). Used by both backends' handshakes."""
    now = time.monotonic() if now is None else now
    err = climb_to - state.altitude
    vz = -0.2 * speed if math.isnan(err) else (-max(min(speed, err), 0.2 * speed) if err > 0 else 0.0)
    want = (*xy_hold(state, cs), vz)
    dv_max = CLIMB_ACCEL_MPS2 * (CLIMB_FIRST_STEP_S if cs.t is None else max(now - cs.t, 0.0))
    d = [w - v for w, v in zip(want, cs.v)]
    n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    k = 1.0 if n <= dv_max else dv_max / n
    cs.v, cs.t = tuple(v + k * e for v, e in zip(cs.v, d)), now
    return cs.v


async def _climb(vehicle: MavlinkVehicle, current: dict, climb_to: float, speed: float, tol: float,
                 timeout: float, log: logging.Logger) -> bool:
    """Stream a vertical climb (vz = -speed, slowing near the target) until within ``tol``, holding
    the horizontal position where the climb began (``CLIMB_XY_KP``, at most ``CLIMB_XY_MAX_MPS``):
    zero horizontal velocity would let the vehicle drift with PX4's velocity-estimate error (on
    PX4 SIH up to ~1 m during a 5 m climb)."""
    sysid = vehicle.target_system
    before = current["fn"]() if current.get("fn") is not None else None
    cs = ClimbState(before.velocity if before is not None and before.kind == "velocity" else None)

    def climb_sp() -> Setpoint:
        return velocity(climb_velocity(vehicle.state, climb_to, speed, cs))

    current["fn"] = climb_sp
    log.info("sysid %s: climbing to %.1f m (now %.1f m)", sysid, climb_to, vehicle.state.altitude)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = vehicle.state
        if s.mode != "OFFBOARD" or not s.armed:
            vehicle.last_error = (f"sysid {sysid}: left OFFBOARD during the climb (mode {s.mode}, "
                                  f"armed {s.armed}; auto-disarm after COM_DISARM_PRFLT?)")
            return False
        if s.altitude >= climb_to - tol:
            current["fn"] = lambda: velocity((*xy_hold(vehicle.state, cs), 0.0))  # until the caller's loop takes over
            log.info("sysid %s: reached %.2f m", sysid, s.altitude)
            return True
        await asyncio.sleep(0.05)
    vehicle.last_error = f"sysid {sysid}: climb to {climb_to} m timed out at {vehicle.state.altitude:.2f} m"
    return False
