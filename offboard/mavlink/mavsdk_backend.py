"""Velocity setpoints through MAVSDK 4 (``mavsdk.asyncio``, in-process, no mavsdk_server).

An alternative to the pymavlink path for users who already run MAVSDK. Limits (docs/mavlink.md):
MAVSDK re-sends the last setpoint every 50 ms on its own, so a hung controller never trips PX4's
offboard-loss failsafe (our ``SetpointSender`` stops instead); its acceleration setpoint carries
no yaw or yaw rate; it has no MAVLink 2 signing; velocity always carries a yaw (degrees).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time

import numpy as np

from .setpoints import SetpointError, _vec3

log = logging.getLogger(__name__)


class MavsdkBackendError(RuntimeError):
    pass


class MavsdkBackend:
    """``b = await MavsdkBackend.connect("udpin://0.0.0.0:14540", target_system=1)``, then
    ``await b.start_offboard()``, ``await b.arm()``, ``await b.send_velocity(v)`` ..., ``await b.close()``."""

    def __init__(self, mavsdk, system, target_system: int) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self._mavsdk = mavsdk
        self.system = system
        self.target_system = target_system
        self.offboard = OffboardAsync(system)
        self.action = ActionAsync(system)
        self.telemetry = TelemetryAsync(system)
        self.yaw_deg = 0.0  # the yaw sent with every velocity (MAVSDK's velocity always has one)
        self.last_time: float | None = None
        self.counts = dict(sent=0, stale=0)
        self._closed = False

    @classmethod
    async def connect(cls, url: str, target_system: int | None = None, timeout: float = 10.0) -> MavsdkBackend:
        """Connect (MAVSDK URL, e.g. ``udpin://0.0.0.0:14540``) and wait for the first autopilot;
        MavsdkBackendError if none appears or its sysid is not ``target_system``."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        md = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            await md.add_any_connection(url)
            system = await md.first_autopilot(timeout_s=timeout)
            if system is None:
                raise MavsdkBackendError(f"MAVSDK {url}: no autopilot within {timeout:.1f} s")
            sysid = await system.get_system_id()
            if target_system is not None and sysid != target_system:
                raise MavsdkBackendError(f"MAVSDK {url}: expected autopilot sysid {target_system}, got {sysid}")
        except BaseException:
            md.destroy()
            raise
        return cls(md, system, sysid)

    async def _vel(self, v, yaw: float | None):
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        n, e, d = _vec3("velocity", v)
        if yaw is not None:
            if not math.isfinite(yaw):
                raise SetpointError(f"setpoint yaw: non-finite value {yaw}")
            self.yaw_deg = math.degrees(yaw)
        await self.offboard.set_velocity_ned(VelocityNedYaw(n, e, d, self.yaw_deg))

    async def start_offboard(self, v=(0.0, 0.0, 0.0), yaw: float | None = None,
                             proof_of_life_s: float = 1.2) -> None:
        """Set a first setpoint (MAVSDK refuses to start without one), let MAVSDK stream it at
        20 Hz for ``proof_of_life_s`` (PX4 wants > 1 s before OFFBOARD and before arming in
        it), then start OFFBOARD."""
        from mavsdk.asyncio.plugins.offboard import OffboardError

        if yaw is None:
            try:
                heading = float((await self.telemetry.attitude_euler()).yaw_deg)
            except Exception:
                heading = math.nan
            if math.isfinite(heading):  # MAVSDK reports NaN before the first ATTITUDE: keep 0
                self.yaw_deg = heading
        await self._vel(v, yaw)
        await asyncio.sleep(proof_of_life_s)
        try:
            await self.offboard.start()
        except OffboardError as e:
            raise MavsdkBackendError(f"sysid {self.target_system}: MAVSDK offboard start refused: "
                                     f"{getattr(e.result, 'name', e.result)}") from e

    async def arm(self) -> None:
        await self.action.arm()

    async def disarm(self) -> None:
        await self.action.disarm()

    async def land(self) -> None:
        await self.action.land()

    async def send_velocity(self, v, yaw: float | None = None, now: float | None = None) -> bool:
        """Velocity setpoint, NED m/s, yaw rad (None: keep the last yaw). Like
        ``SetpointSender.send_velocity``: not-fresh ``now`` (monotonic) is refused (False),
        non-finite values raise SetpointError and are never handed to MAVSDK."""
        t = time.monotonic() if now is None else now
        if self.last_time is not None and t <= self.last_time:
            self.counts["stale"] += 1
            return False
        await self._vel(v, yaw)
        self.last_time = t
        self.counts["sent"] += 1
        return True

    async def stop_offboard(self) -> None:
        """Stop OFFBOARD (MAVSDK switches to HOLD) and MAVSDK's own setpoint stream."""
        await self.offboard.stop()

    async def is_active(self) -> bool:
        return await self.offboard.is_active()

    async def flight_mode(self) -> str:
        return (await self.telemetry.flight_mode()).name

    async def armed(self) -> bool:
        return bool(await self.telemetry.armed())

    async def position_velocity_ned(self) -> tuple[np.ndarray, np.ndarray]:
        pv = await self.telemetry.position_velocity_ned()
        p, v = pv.position, pv.velocity
        return (np.array([p.north_m, p.east_m, p.down_m]), np.array([v.north_m_s, v.east_m_s, v.down_m_s]))

    async def close(self) -> None:
        """Release the plugins, then MAVSDK (in that order, or the native side may crash)."""
        if self._closed:
            return
        self._closed = True
        for plugin in (self.offboard, self.action, self.telemetry):
            try:
                plugin.destroy()
            except Exception:
                log.exception("MAVSDK plugin destroy failed")
        await asyncio.sleep(0)
        self._mavsdk.destroy()
