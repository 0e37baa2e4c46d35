"""The MAVLink layer against the built-in simulator (sim_bridge) over real UDP: sysid check,
OFFBOARD handshake confirmed from HEARTBEAT, the refusal path, INT32 params, the stall watchdog
handing over to PX4's failsafe, and the MAVSDK backend flying a vehicle."""

import asyncio
import logging
import time

import numpy as np
import pytest

from offboard.formation_file import load_formation
from offboard.mavlink import setpoints as sps
from offboard.mavlink.handshake import HandshakeError, enter_offboard
from offboard.mavlink.link import MavlinkLink
from offboard.mavlink.px4 import ParamError, MavlinkVehicle, SysidMismatch

SPEED = 2.0  # sim seconds per wall second: PX4's timers run in sim time


@pytest.fixture
async def sim(port_plan):
    from sim_bridge.server import SimBridge

    formation = load_formation("configs/formations/pentagon.yaml")
    async with SimBridge(formation, None, port_plan, speed=SPEED, camera=False) as s:  # no bearings needed
        yield s


async def vehicle_for(port_plan, k: int, target_system: int | None = None):
    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(k)}")
    return MavlinkVehicle(link, target_system if target_system is not None else k + 1)


async def test_wait_heartbeat_checks_the_sysid(sim, port_plan):
    good = await vehicle_for(port_plan, 1)
    wrong = await vehicle_for(port_plan, 0, target_system=3)
    try:
        hb = await good.wait_heartbeat(3.0)
        assert hb.get_srcSystem() == 2 and good.state.mode == "HOLD" and not good.state.armed
        with pytest.raises(SysidMismatch, match="expected autopilot sysid 3, got HEARTBEAT from sysid 1"):
            await wrong.wait_heartbeat(1.5)  # only sysid 1 speaks on this port
    finally:
        await good.link.close()
        await wrong.link.close()


async def test_params_int32_and_real32(sim, port_plan):
    v = await vehicle_for(port_plan, 0)
    try:
        await v.wait_heartbeat(3.0)
        assert await v.get_param("COM_OBL_RC_ACT") == 0
        assert await v.set_param("COM_OBL_RC_ACT", 5, int_type=True) == 5
        got = await v.get_param("COM_OBL_RC_ACT")
        assert got == 5 and isinstance(got, int)
        assert await v.set_param("COM_OF_LOSS_T", 1.5) == pytest.approx(1.5)
        assert await v.get_param("COM_OF_LOSS_T") == pytest.approx(1.5)
        with pytest.raises(ParamError, match="NO_SUCH_PARAM"):
            await v.get_param("NO_SUCH_PARAM", timeout=0.2, retries=1)
    finally:
        await v.link.close()


async def test_disarmed_offboard_without_stream_arming_refused_then_handshake_retries(sim, port_plan, caplog):
    v = await vehicle_for(port_plan, 2)
    try:
        await v.wait_heartbeat(3.0)
        # PX4, disarmed: OFFBOARD without a stream is taken, but arming is then refused
        assert await v.set_mode("OFFBOARD", confirm_timeout=1.5) and sim.mode(2) == "OFFBOARD"
        assert not await v.arm()
        assert "ARM refused: TEMPORARILY_REJECTED" in v.last_error and not sim.armed(2)

        # the controller only becomes ready after the first refusal: attempt 1 has no stream
        v.last_error = ""
        ready = {"at": None}

        def late():
            if ready["at"] is None and "ARM refused" in v.last_error:
                ready["at"] = time.monotonic()
            return sps.velocity((0.0, 0.0, 0.0)) if ready["at"] is not None else None
        with caplog.at_level(logging.INFO, logger="offboard.mavlink.handshake"):
            res = await enter_offboard(v, late, proof_of_life_s=1.2, retries=4, backoff=0.5, mode_timeout=1.0)
        assert res["attempts"] >= 2
        assert sim.mode(2) == "OFFBOARD" and sim.armed(2)
        assert v.state.mode == "OFFBOARD" and v.state.armed
        text = caplog.text
        assert "no setpoint streamed" in text and "TEMPORARILY_REJECTED" in text and "retrying in" in text
    finally:
        await v.link.close()


async def test_handshake_fails_cleanly_when_nothing_is_ever_streamed(sim, port_plan):
    v = await vehicle_for(port_plan, 3)
    try:
        with pytest.raises(HandshakeError, match="after 2 attempts: .*ARM refused: TEMPORARILY_REJECTED"):
            await enter_offboard(v, lambda: None, proof_of_life_s=0.3, retries=2, backoff=0.1, mode_timeout=0.8)
        assert sim.mode(3) == "HOLD" and not sim.armed(3)
    finally:
        await v.link.close()


async def test_handshake_climbs_then_stall_hands_over_to_px4_failsafe(sim, port_plan):
    v = await vehicle_for(port_plan, 0)
    try:
        await v.wait_heartbeat(3.0)
        assert await v.set_param("COM_OBL_RC_ACT", 5, int_type=True) == 5  # offboard loss -> Hold
        assert await v.request_message_interval(32, 30) == 0  # LOCAL_POSITION_NED
        res = await enter_offboard(v, lambda: sps.velocity((0.0, 0.0, 0.0)), climb_to=2.0, climb_speed=1.5)
        assert res["attempts"] == 1
        assert sim.mode(0) == "OFFBOARD" and sim.armed(0)
        assert v.state.altitude >= 1.7 and -sim.fleet.pos[0, 2] > 1.0

        sender = sps.SetpointSender(v, stall_timeout=0.3)
        watch = asyncio.create_task(sender.watch())
        for _ in range(10):
            sender.send(sps.velocity((0.0, 0.0, 0.0)))
            await asyncio.sleep(0.05)
        # the controller hangs: the watchdog stops the stream, PX4 (sim) leaves OFFBOARD by itself
        assert await asyncio.wait_for(watch, 3.0) is True
        assert await v.wait_until(lambda s: s.mode == "HOLD", timeout=8.0)  # generous: a loaded CI box
        assert sim.mode(0) == "HOLD" and sim.armed(0)

        # armed, no stream: PX4 ACKs OFFBOARD and stays in HOLD -- seen only from HEARTBEAT
        assert not await v.set_mode("OFFBOARD", confirm_timeout=1.0)
        assert "OFFBOARD not entered although ACKed" in v.last_error and "no setpoint stream?" in v.last_error
        assert sim.mode(0) == "HOLD"
        # and the handshake gets it back into OFFBOARD (already armed and airborne: no climb)
        res = await enter_offboard(v, lambda: sps.velocity((0.0, 0.0, 0.0)), climb_to=1.0, climb_tolerance=2.0)
        assert res["attempts"] == 1 and sim.mode(0) == "OFFBOARD"
        assert await v.land()
        assert sim.mode(0) == "LAND"
    finally:
        await v.link.close()


async def test_mavsdk_backend_moves_the_vehicle(sim, port_plan):
    from offboard.mavlink.mavsdk_backend import MavsdkBackend

    k = 4
    b = await MavsdkBackend.connect(f"udpin://0.0.0.0:{port_plan.client_offboard(k)}", target_system=k + 1)
    try:
        z0 = float(sim.fleet.pos[k, 2])
        await b.start_offboard((0.0, 0.0, 0.0))
        await b.arm()
        assert await asyncio.wait_for(_until(lambda: sim.mode(k) == "OFFBOARD" and sim.armed(k)), 10.0)
        assert await b.send_velocity((0.0, 0.0, -1.5))
        assert await asyncio.wait_for(_until(lambda: -(sim.fleet.pos[k, 2] - z0) > 1.0), 20.0)
        x0 = float(sim.fleet.pos[k, 0])
        assert await b.send_velocity((1.0, 0.0, 0.0))
        assert await asyncio.wait_for(_until(lambda: sim.fleet.pos[k, 0] - x0 > 0.5), 20.0)
        with pytest.raises(sps.SetpointError):
            await b.send_velocity((float("nan"), 0.0, 0.0))
        assert await b.flight_mode() == "OFFBOARD"
        await b.stop_offboard()
        assert await asyncio.wait_for(_until(lambda: sim.mode(k) == "HOLD"), 10.0)
    finally:
        await b.close()


async def _until(pred, poll: float = 0.05) -> bool:
    while not pred():
        await asyncio.sleep(poll)
    return True


async def test_the_handshake_climb_holds_the_horizontal_position_where_it_began():
    """Zero horizontal velocity during the climb let PX4 SIH drift ~1 m with its velocity-estimate
    error: the climb's setpoint pulls back to where the climb began (1/s, at most 0.5 m/s)."""
    from types import SimpleNamespace

    from offboard.mavlink.handshake import CLIMB_XY_MAX_MPS, _climb

    state = SimpleNamespace(mode="OFFBOARD", armed=True, altitude=0.0, position=np.array([1.0, 2.0, 0.0]))
    vehicle = SimpleNamespace(state=state, target_system=1, last_error="")
    current: dict = {}
    task = asyncio.create_task(_climb(vehicle, current, 5.0, 1.0, 0.3, 30.0, logging.getLogger("test")))
    try:
        await asyncio.sleep(0)
        sp = current["fn"]()
        assert np.allclose(sp.velocity[:2], 0.0) and -0.051 < sp.velocity[2] < 0  # on the spot; up, ramping
        await asyncio.sleep(1.2)
        assert np.allclose(current["fn"]().velocity, [0.0, 0.0, -1.0])  # at climb speed after ~1 s
        state.position, state.altitude = np.array([1.2, 1.9, -2.0]), 2.0  # drifted 0.22 m
        await asyncio.sleep(0.3)
        assert np.allclose(current["fn"]().velocity, [-0.2, 0.1, -1.0])
        state.position = np.array([4.0, 2.0, -2.0])  # far: clipped
        await asyncio.sleep(0.6)
        assert np.allclose(current["fn"]().velocity, [-CLIMB_XY_MAX_MPS, 0.0, -1.0])
    finally:
        task.cancel()


async def test_the_climb_continues_from_the_hold_streamed_before_it():
    """A restarted daemon's hold streamed 0.5 m/s toward its hold point when the climb began: the
    climb's command starts there and changes at CLIMB_ACCEL_MPS2, so the stream has no step."""
    from types import SimpleNamespace

    from offboard.mavlink.handshake import CLIMB_ACCEL_MPS2, CLIMB_FIRST_STEP_S, _climb

    state = SimpleNamespace(mode="OFFBOARD", armed=True, altitude=4.0, position=np.array([0.0, 0.0, -4.0]))
    vehicle = SimpleNamespace(state=state, target_system=1, last_error="")
    current: dict = {"fn": lambda: sps.velocity((0.0, 0.5, 0.0))}
    task = asyncio.create_task(_climb(vehicle, current, 5.0, 1.0, 0.3, 30.0, logging.getLogger("test")))
    try:
        await asyncio.sleep(0)
        first = current["fn"]().velocity
        assert np.linalg.norm(first - [0.0, 0.5, 0.0]) <= CLIMB_ACCEL_MPS2 * CLIMB_FIRST_STEP_S + 1e-9
    finally:
        task.cancel()
