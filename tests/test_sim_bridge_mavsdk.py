"""MAVSDK 4 (a client we did not write) flies a sim_bridge vehicle: connect, offboard start, arm,
velocity then acceleration setpoints, movement seen in position_velocity_ned, mode in flight_mode."""

from __future__ import annotations

import asyncio

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import (
    AccelerationNed,
    OffboardAsync,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from test_sim_bridge_client import trio

from sim_bridge.server import SimBridge


async def fresh_position_velocity(telemetry: TelemetryAsync, timeout: float = 3.0):
    async def first():
        async for pv in telemetry.subscribe_position_velocity_ned():
            return pv
    return await asyncio.wait_for(first(), timeout)


async def fresh_flight_mode(telemetry: TelemetryAsync, want, timeout: float = 3.0):
    async def until():
        async for m in telemetry.subscribe_flight_mode():
            if m == want:
                return m
    return await asyncio.wait_for(until(), timeout)


async def test_mavsdk_offboard_velocity_then_acceleration(tmp_path, port_plan):
    f = trio(tmp_path)
    async with SimBridge(f, None, port_plan, speed=2.0, camera=False) as sim:
        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        plugins = []
        try:
            await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port_plan.client_offboard(0)}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None
            telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            plugins = [offboard, action, telemetry]
            assert not await telemetry.armed()

            await offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, -1.5, 0.0))
            await asyncio.sleep(0.8)  # MAVSDK streams at 20 Hz: > 1 s of sim time before the mode switch
            await offboard.start()
            await action.arm()
            assert await telemetry.armed()  # HEARTBEAT is sent before the ACK
            await fresh_flight_mode(telemetry, FlightMode.OFFBOARD)
            assert sim.mode(0) == "OFFBOARD" and sim.armed(0)

            await sim.wait_sim(6.0)
            pv = await fresh_position_velocity(telemetry)
            assert pv.position.down_m < -2.0 and pv.position.north_m > 1.0 and pv.velocity.north_m_s > 0.5

            await offboard.set_acceleration_ned(AccelerationNed(0.0, 2.0, 0.0))
            await sim.wait_sim(2.5)
            pv2 = await fresh_position_velocity(telemetry)
            assert pv2.velocity.east_m_s > 0.8 and pv2.velocity.east_m_s > pv.velocity.east_m_s + 0.6
            assert sim.mode(0) == "OFFBOARD"

            await offboard.stop()  # MAVSDK switches to HOLD
            await fresh_flight_mode(telemetry, FlightMode.HOLD)
            assert sim.mode(0) == "HOLD" and sim.armed(0)
        finally:
            for p in plugins:
                p.destroy()
            mavsdk.destroy()
