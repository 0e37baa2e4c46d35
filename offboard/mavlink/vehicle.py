"""The one vehicle interface the daemon flies through, and ``open_vehicle`` choosing the backend.

Two implementations: ``px4.MavlinkVehicle`` (pymavlink over our own link; every setpoint kind,
MAVLink 2 signing) and ``mavsdk_backend.MavsdkVehicle`` (MAVSDK 4 in-process; velocity
setpoints only). The daemon never asks which one it has: what differs is a capability here.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from typing import Any, Protocol, runtime_checkable

from ..core.rotation import AttitudeHistory
from ..core.setpoint import Setpoint


@runtime_checkable
class Vehicle(Protocol):
    """One PX4 vehicle. ``state`` is a ``px4.VehicleState`` kept current by the backend; times
    are UNIX receive times. Modes are confirmed from the vehicle's telemetry, never an ACK."""

    backend: str  # "pymavlink" | "mavsdk" (flight-log header)
    target_system: int
    state: Any  # px4.VehicleState
    last_error: str  # the last refusal, in words
    supports_position_setpoints: bool  # False: velocity setpoints only (leaders fly the velocity law)
    streams_hold_on_stop: bool  # the stop action streams a hold until HOLD/LAND is confirmed

    @property
    def description(self) -> str: ...  # what ``connect`` waits for, in words (the CONNECTING reason)

    @property
    def attitude(self) -> AttitudeHistory: ...  # the one attitude history (FRD -> NED of bearings)

    async def connect(self, timeout: float = 5.0) -> Any: ...  # TimeoutError: not yet

    def run(self) -> Any: ...  # coroutine of background work (HEARTBEAT / telemetry) for a TaskGroup

    def status_texts(self) -> AsyncIterator[str]: ...  # the autopilot's STATUSTEXT

    async def enter_offboard(self, setpoint_fn: Callable[[], Setpoint | None], *, climb_to: float | None,
                             rate_hz: float, log: logging.Logger, mode_timeout: float,
                             climb_speed: float) -> dict: ...  # handshake.HandshakeError

    async def set_mode(self, name: str, confirm_timeout: float = 3.0) -> bool: ...

    async def land(self, confirm_timeout: float = 3.0) -> bool: ...

    def sender(self, stall_timeout: float) -> Any: ...  # a setpoints.SetpointSender

    def send_setpoint(self, sp: Setpoint) -> None: ...  # once, now (stop action's hold stream)

    def batch_receive(self, on: bool) -> bool: ...  # telemetry read only by ``drain`` (fewer wake-ups); False: not batching

    def drain(self) -> None: ...  # read the telemetry that has arrived (while batching; else nothing)

    async def aclose(self) -> None: ...


async def open_vehicle(cfg, log: logging.Logger | None = None, signing=None) -> Vehicle:
    """The vehicle of a ``config.VehicleConfig`` (``backend``, ``url``, ``sysid``, our ids).
    pymavlink opens its link now (OSError if the port is taken); MAVSDK connects in ``connect``.
    ``signing``: a ``config.SigningConfig`` (MAVLink 2 signing; pymavlink only)."""
    if cfg.backend == "mavsdk":
        if signing is not None and signing.key_file is not None:
            raise ValueError("MAVLink signing needs vehicle.backend pymavlink: MAVSDK 4.x has no signing API")
        from .mavsdk_backend import MavsdkVehicle

        return await MavsdkVehicle.open(cfg.url, cfg.sysid, log)
    from .px4 import MavlinkVehicle
    from .signing import LinkSigning

    return await MavlinkVehicle.open(cfg.url, cfg.sysid, cfg.source_system, cfg.companion_compid,
                                     LinkSigning.from_config(signing))
