"""SET_POSITION_TARGET_LOCAL_NED for ``offboard.core.setpoint.Setpoint`` with PX4's type masks,
and the fresh-only sender.

A setpoint is checked finite by the builders here and again when encoded: a NaN never reaches the wire.
``SetpointSender`` sends each fresh setpoint once and never repeats an old one; when the
controller stops producing (``stall_timeout``) it latches ``stalled`` and sends nothing more, so
PX4's own offboard-loss failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT) decides what the vehicle does.
"""

from __future__ import annotations

import asyncio
import logging
import time


import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from ..core.setpoint import Setpoint, SetpointError, vec3  # noqa: F401  (the one Setpoint type)
from .setpoint_frame import PackedSetpoint

log = logging.getLogger(__name__)

from ..core.setpoint import (FORCE, IGNORE_AX, IGNORE_AY, IGNORE_AZ, IGNORE_VX, IGNORE_VY, IGNORE_VZ,  # noqa: F401
                             IGNORE_X, IGNORE_Y, IGNORE_Z, IGNORE_YAW, IGNORE_YAW_RATE,  # the type-mask bits
                             IGNORE_ACC as _ACC, IGNORE_POS as _POS, IGNORE_VEL as _VEL)

MASKS = {  # (kind, yaw usage) -> type_mask; the PX4 facts table plus the position variants
    ("velocity", "yaw"): _POS | _ACC | IGNORE_YAW_RATE,  # 2503
    ("velocity", "yaw_rate"): _POS | _ACC | IGNORE_YAW,  # 1479
    ("velocity", None): _POS | _ACC | IGNORE_YAW | IGNORE_YAW_RATE,  # 3527
    ("acceleration", "yaw_rate"): _POS | _VEL | IGNORE_YAW,  # 1087
    ("acceleration", "yaw"): _POS | _VEL | IGNORE_YAW_RATE,  # 2111
    ("acceleration", None): _POS | _VEL | IGNORE_YAW | IGNORE_YAW_RATE,  # 3135
    ("position", "yaw"): _VEL | _ACC | IGNORE_YAW_RATE,  # 2552
    ("position", None): _VEL | _ACC | IGNORE_YAW | IGNORE_YAW_RATE,  # 3576
    ("position_velocity", "yaw"): _ACC | IGNORE_YAW_RATE,  # 2496
    ("position_velocity", None): _ACC | IGNORE_YAW | IGNORE_YAW_RATE,  # 3520
}
FRAMES = {"local_ned": mavlink2.MAV_FRAME_LOCAL_NED, "body_ned": mavlink2.MAV_FRAME_BODY_NED}


def type_mask(sp: Setpoint) -> int:
    """PX4's type_mask for ``sp``; SetpointError for a combination PX4 has no mask for."""
    mask = MASKS.get((sp.kind, sp.yaw_usage))
    if mask is None:
        raise SetpointError(f"setpoint: no PX4 mask for {sp.kind} with {sp.yaw_usage}")
    return mask


def _validated(sp: Setpoint) -> tuple[tuple | None, int]:
    """(the nine vector components or None for an unusual but valid ``sp``, its PX4 type mask);
    SetpointError if ``sp`` may not be sent (non-finite, unknown frame, no PX4 mask)."""
    vec = _plainly_sendable(sp)
    if vec is None:
        sp.check()  # names the problem (or passes an unusual but valid one)
    return vec, type_mask(sp)


def checked(sp: Setpoint) -> Setpoint:
    """``sp`` if it may be sent (finite, known frame, a PX4 mask exists); SetpointError otherwise."""
    _validated(sp)
    return sp


_VECTORS = {"velocity": (False, True, False), "acceleration": (False, False, True), "position": (True, False, False),
            "position_velocity": (True, True, False)}  # kind -> (position, velocity, acceleration) needed


def _plainly_sendable(sp: Setpoint) -> tuple | None:
    """The nine vector components (zeros where unused) when ``sp`` is plainly what ``check()``
    passes (the common case, in plain floats: each vector a finite float (3,) array, yaw and
    yaw_rate None or a finite float, not both, a known frame); None sends it to ``check()``."""
    need = _VECTORS.get(sp.kind)
    if need is None or sp.frame not in FRAMES or (sp.yaw is not None and sp.yaw_rate is not None):
        return None
    for a in (sp.yaw, sp.yaw_rate):
        if a is not None and not (type(a) is float and a - a == 0.0):
            return None
    out: list = []
    for x, needed in zip((sp.position, sp.velocity, sp.acceleration), need):
        if x is None:
            if needed:
                return None
            out += _ZERO3
            continue
        if type(x) is not np.ndarray or x.dtype != np.float64 or x.shape != (3,):
            return None
        a, b, c = x.tolist()
        if not (a - a == 0.0 and b - b == 0.0 and c - c == 0.0):  # NaN or inf
            return None
        out += (a, b, c)
    return tuple(out)


_ZERO3 = (0.0, 0.0, 0.0)


def encode(sp: Setpoint, mav: mavlink2.MAVLink, target_system: int, target_component: int = 1,
           time_boot_ms: int = 0) -> mavlink2.MAVLink_set_position_target_local_ned_message:
    """SET_POSITION_TARGET_LOCAL_NED for ``sp`` (checked here again: nothing non-finite is encoded)."""
    checked(sp)
    zero = (0.0, 0.0, 0.0)
    vecs = [zero if x is None else tuple(float(c) for c in x) for x in (sp.position, sp.velocity, sp.acceleration)]
    return mav.set_position_target_local_ned_encode(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component, FRAMES[sp.frame], type_mask(sp),
        *vecs[0], *vecs[1], *vecs[2], sp.yaw or 0.0, sp.yaw_rate or 0.0)


def velocity(v, yaw: float | None = None, yaw_rate: float | None = None, frame: str = "local_ned") -> Setpoint:
    """Velocity setpoint (m/s): mask 2503 with yaw, 1479 with yaw rate, 3527 with neither."""
    return checked(Setpoint("velocity", velocity=vec3("velocity", v), yaw=yaw, yaw_rate=yaw_rate, frame=frame))


def acceleration(a, yaw: float | None = None, yaw_rate: float | None = None,
                 frame: str = "local_ned") -> Setpoint:
    """Acceleration setpoint (m/s^2): mask 2111 with yaw, 1087 with yaw rate, 3135 with neither."""
    return checked(Setpoint("acceleration", acceleration=vec3("acceleration", a), yaw=yaw, yaw_rate=yaw_rate,
                             frame=frame))


def position(p, yaw: float | None = None) -> Setpoint:
    """Position setpoint (m, LOCAL_NED): mask 2552 with yaw, 3576 without."""
    return checked(Setpoint("position", position=vec3("position", p), yaw=yaw))


def position_velocity(p, v, yaw: float | None = None) -> Setpoint:
    """Position with velocity feed-forward: mask 2496 with yaw, 3520 without."""
    return checked(Setpoint("position_velocity", position=vec3("position", p), velocity=vec3("velocity", v), yaw=yaw))


def send_setpoint(vehicle, sp: Setpoint) -> None:
    """Encode ``sp`` for ``vehicle`` (a MavlinkVehicle) and send it once (checked here again:
    nothing non-finite is encoded; packed from the precompiled layout, ``setpoint_frame``)."""
    vec, mask = _validated(sp)
    if vec is None:  # valid but unusual (e.g. a list for a vector): pymavlink's encoder
        vehicle.send(encode(sp, vehicle.link.mav, vehicle.target_system, vehicle.target_component,
                            vehicle.time_boot_ms()))
        return
    vehicle.send(PackedSetpoint(vehicle.time_boot_ms() & 0xFFFFFFFF, vehicle.target_system, vehicle.target_component,
                                FRAMES[sp.frame], mask, *vec, sp.yaw or 0.0, sp.yaw_rate or 0.0))


class SetpointSender:
    """Streams fresh setpoints to one vehicle; stops for good when the controller stalls.

    ``send(sp, now)``: ``now`` is when the controller computed ``sp`` (``clock`` seconds,
    monotonic by default). Sent immediately if it is newer than the last one sent and not older
    than ``stall_timeout``; never re-sent. ``watch()`` (a task) flags ``stalled`` once no fresh
    setpoint came for ``stall_timeout`` and then every later ``send`` is refused until
    ``reset()``: the stream stops, and PX4 leaves OFFBOARD by its own failsafe ~1 s later.
    """

    def __init__(self, vehicle, stall_timeout: float = 0.3, clock=time.monotonic) -> None:
        if not stall_timeout > 0:
            raise ValueError(f"SetpointSender: stall_timeout must be > 0, got {stall_timeout}")
        self.vehicle = vehicle
        self.stall_timeout = stall_timeout
        self.clock = clock
        self.last_time: float | None = None  # `now` of the last setpoint sent
        self.last: Setpoint | None = None
        self.stalled = False
        self.stopped = False
        self.stalled_event = asyncio.Event()
        self.counts = dict(sent=0, stale=0, refused=0, invalid=0)

    def send(self, sp: Setpoint, now: float | None = None) -> bool:
        """Send ``sp`` now if fresh; False (and nothing sent) otherwise. SetpointError if invalid."""
        t = self.clock() if now is None else now
        if self.stalled or self.stopped:
            self.counts["refused"] += 1
            return False
        if (self.last_time is not None and t <= self.last_time) or self.clock() - t > self.stall_timeout:
            self.counts["stale"] += 1
            return False
        try:
            self._deliver(sp)  # validates it (send_setpoint; the MAVSDK backend: checked)
        except SetpointError:
            self.counts["invalid"] += 1
            raise
        self.last, self.last_time = sp, t
        self.counts["sent"] += 1
        return True

    def _deliver(self, sp: Setpoint) -> None:
        """Validate a fresh setpoint and put it on the wire (the MAVSDK backend overrides this)."""
        send_setpoint(self.vehicle, sp)

    def send_velocity(self, v, yaw: float | None = None, now: float | None = None) -> bool:
        """Same interface as the MAVSDK backend's ``send_velocity``."""
        return self.send(velocity(v, yaw=yaw), now)

    async def watch(self) -> bool:
        """Run until the stream stalls (returns True) or ``stop()`` (returns False)."""
        period = self.stall_timeout / 5
        while not self.stopped:
            now = self.clock()
            if self.last_time is not None and now - self.last_time > self.stall_timeout:
                self.stalled = True
                self.stalled_event.set()
                log.warning("sysid %s: no fresh setpoint for %.2f s (> %.2f s): stopped streaming, "
                            "PX4 offboard-loss failsafe takes over", self.vehicle.target_system,
                            now - self.last_time, self.stall_timeout)
                return True
            await asyncio.sleep(period)
        return False

    def reset(self) -> None:
        """Clear a stall (for a new offboard entry); the next fresh setpoint is sent again."""
        self.stalled = False
        self.stalled_event.clear()
        self.last_time = None

    def stop(self) -> None:
        """Send nothing more; ``watch()`` returns."""
        self.stopped = True
        self.stalled_event.set()
