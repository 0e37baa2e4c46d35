"""sim_bridge over real UDP with pymavlink's mavutil as the client: wire ids, streams, commands,
PX4 quirks, failsafes, parameters, setpoint masks, malformed input and peer handling."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import socket
import struct

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from test_sim_bridge_client import OFFBOARD_MODE, Client, main_mode, trio

from sim_bridge.server import SimBridge

VEL_NO_YAW, ACC_NO_YAW, POS_YAW = 3527, 3135, 2552
HOLD_MODE = 50593792


@pytest.fixture
async def rig(request, tmp_path, port_plan):
    """A 3-vehicle simulator at 3x speed (or request.param), no camera, and a pymavlink client on
    vehicle 0's offboard link."""
    f = trio(tmp_path)
    param = getattr(request, "param", 3.0)
    speed, estimate_error = param if isinstance(param, tuple) else (param, True)
    async with SimBridge(f, None, port_plan, speed=speed, camera=False, estimate_error=estimate_error) as sim:
        c = Client(port_plan.client_offboard(0))
        await c.connect()
        yield sim, c
        c.close()


async def enter_offboard(sim, c, mask=VEL_NO_YAW, **sp):
    """Stream setpoints for > 1 s, switch to OFFBOARD, arm; returns the streaming task."""
    task = asyncio.create_task(c.stream(mask, 0.02, **sp))
    await sim.wait_sim(1.3)
    assert await c.command(176, 1, 6, 0) == 0
    assert await c.command(400, 1) == 0
    hb = await c.wait_type("HEARTBEAT", 3)
    assert main_mode(hb) == 6 and hb.base_mode & 128
    return task


async def test_heartbeat_ids_and_default_streams(rig):
    sim, c = rig
    hb = await c.wait_type("HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.base_mode, hb.custom_mode, hb.system_status) == (2, 12, 29, HOLD_MODE, 3)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    await sim.wait_sim(2.0)
    c.pump()
    types = {m.get_type() for _, m in c.log}
    for t in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS",
              "EXTENDED_SYS_STATE", "HOME_POSITION"):
        assert t in types, t
    assert {m.get_srcSystem() for _, m in c.log} == {1}  # the offboard link of vehicle 0 only
    lpn = [m for _, m in c.log if m.get_type() == "LOCAL_POSITION_NED"]
    span = (lpn[-1].time_boot_ms - lpn[0].time_boot_ms) / 1000.0
    assert 25 <= (len(lpn) - 1) / span <= 35  # ~30 Hz on the simulator clock
    home = next(m for _, m in c.log if m.get_type() == "HOME_POSITION")
    gpi = [m for _, m in c.log if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    lat, lon, alt = (np.column_stack(sim.world.home_geodetic())[0])
    assert home.latitude == round(lat * 1e7) and home.longitude == round(lon * 1e7)
    assert abs(gpi.lat - home.latitude) < 100 and abs(gpi.alt - home.altitude) < 3000  # estimate: < ~1 m, < 3 m
    ess = next(m for _, m in c.log if m.get_type() == "EXTENDED_SYS_STATE")
    assert ess.landed_state == 1


async def test_gcs_port_sees_every_vehicle(tmp_path, port_plan):
    f = trio(tmp_path)
    gcs = Client(port_plan.gcs())
    try:
        async with SimBridge(f, None, port_plan, speed=2.0, camera=False):
            seen = set()
            while len(seen) < 3:
                hb = await gcs.wait_type("HEARTBEAT", 3)
                seen.add(hb.get_srcSystem())
            assert seen == {1, 2, 3}
    finally:
        gcs.close()


async def test_offboard_not_entered_without_stream_but_acked(rig):
    sim, c = rig
    assert await c.command(400, 1) == 0  # arm in HOLD on the ground
    assert sim.armed(0)
    assert await c.command(176, 1, 6, 0) == 0  # ACCEPTED ...
    await sim.wait_sim(0.5)
    assert sim.mode(0) == "HOLD"  # ... but not entered
    hb = await c.wait_type("HEARTBEAT", 3)
    assert hb.custom_mode == HOLD_MODE and hb.base_mode == 157


async def test_disarmed_offboard_without_stream_refuses_arming(rig):
    sim, c = rig
    assert await c.command(176, 1, 6, 0) == 0
    hb = await c.wait_type("HEARTBEAT", 3)
    assert hb.custom_mode == OFFBOARD_MODE and hb.base_mode == 29  # disarmed: the mode is taken
    assert await c.command(400, 1) == 1  # TEMPORARILY_REJECTED
    assert not sim.armed(0)
    task = asyncio.create_task(c.stream(VEL_NO_YAW, 0.02))
    await sim.wait_sim(1.3)
    assert await c.command(400, 1) == 0  # with a live stream arming works
    task.cancel()


async def test_velocity_then_acceleration_setpoints_move_the_vehicle(rig):
    sim, c = rig
    task = await enter_offboard(sim, c, vel=(1.0, 0.0, -1.5))
    await sim.wait_sim(6.0)
    lp = await c.wait_type("LOCAL_POSITION_NED")
    assert lp.z < -2.0 and lp.x > 1.0 and lp.vx > 0.5  # climbed and flew north
    c.sp = dict(mask=ACC_NO_YAW, acc=(0.0, 2.0, 0.0))  # switch to acceleration, east
    await sim.wait_sim(2.5)
    lp2 = await c.wait_type("LOCAL_POSITION_NED")
    assert lp2.vy > 0.8 and lp2.vy > lp.vy + 0.6
    assert sim.mode(0) == "OFFBOARD"
    truth = sim.fleet.pos[0] - sim.world.home_ned[0]
    assert abs(truth[1] - lp2.y) < 3.0  # telemetry is the estimate of the truth
    task.cancel()


async def test_offboard_loss_timing_and_default_action_rtl(rig):
    sim, c = rig
    task = await enter_offboard(sim, c, vel=(0.0, 0.0, -1.0))
    await sim.wait_sim(5.0)
    assert not sim.fleet.landed[0]
    task.cancel()
    v = sim.vehicles[0]
    assert await sim.wait_for(lambda: sim.mode(0) != "OFFBOARD", 3.0)
    t_mode = next(t for t, e in v.events if e == "mode RTL")
    assert abs((t_mode - v.last_sp_t) - 1.0) < 0.1  # COM_OF_LOSS_T = 1 s on the sim clock
    assert sim.mode(0) == "RTL"
    hb = await c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 84148224, 3)
    assert hb.base_mode == 157


async def test_offboard_loss_action_hold_set_over_param(rig):
    sim, c = rig
    pv = await c.param_set("COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 5))[0], 6)
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 5
    pv = await c.param_set("COM_OF_LOSS_T", 0.5, 9)
    assert pv.param_value == pytest.approx(0.5)
    task = await enter_offboard(sim, c, vel=(0.0, 0.0, -1.0))
    await sim.wait_sim(4.0)
    task.cancel()
    assert await sim.wait_for(lambda: sim.mode(0) != "OFFBOARD", 3.0)
    v = sim.vehicles[0]
    t_mode = next(t for t, e in v.events if e == "mode HOLD")
    assert abs((t_mode - v.last_sp_t) - 0.5) < 0.1
    assert sim.mode(0) == "HOLD" and sim.armed(0)


async def test_offboard_loss_on_the_ground_holds(rig):
    sim, c = rig
    task = await enter_offboard(sim, c, vel=(0.0, 0.0, 0.0))
    task.cancel()
    assert await sim.wait_for(lambda: sim.mode(0) != "OFFBOARD", 3.0)
    assert sim.mode(0) == "HOLD" and sim.fleet.landed[0]


async def test_auto_disarm_without_takeoff(rig):
    sim, c = rig
    await c.param_set("COM_DISARM_PRFLT", 3.0, 9)
    assert await c.command(400, 1) == 0
    t_arm = sim.t
    assert await sim.wait_for(lambda: not sim.armed(0), 5.0)
    assert sim.t - t_arm == pytest.approx(3.0, abs=0.1)
    hb = await c.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & 128, 3)
    assert hb.system_status == 3


@pytest.mark.parametrize("rig", [6.0], indirect=True)
async def test_land_in_offboard_then_disarm_after_touchdown(rig):
    sim, c = rig
    task = await enter_offboard(sim, c, vel=(0.0, 0.0, -1.5))
    await sim.wait_sim(5.0)
    assert await c.command(21) == 0  # NAV_LAND in OFFBOARD
    task.cancel()
    assert sim.mode(0) == "LAND"
    hb = await c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 100925440, 3)
    ess = await c.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 4, 3)
    assert ess is not None and hb is not None
    assert await sim.wait_for(lambda: not sim.armed(0), 20.0)
    v = sim.vehicles[0]
    t_disarm = next(t for t, e in v.events if e == "disarmed")
    assert sim.fleet.landed[0]
    touchdown = [t for t, e in v.events if e == "touchdown"][-1]
    assert t_disarm - touchdown == pytest.approx(4.0, abs=0.1)


async def test_params_bytewise_and_limits(rig):
    sim, c = rig
    since = c.mark()
    c.m.mav.param_request_list_send(1, 1)
    first = await c.wait_type("PARAM_VALUE", 3, since=since)
    await sim.wait_sim(0.3)
    c.pump()
    names = {m.param_id for _, m in c.log[since:] if m.get_type() == "PARAM_VALUE"}
    assert len(names) == first.param_count
    for n in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_PRFLT", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP",
              "MPC_Z_VEL_MAX_DN", "MPC_ACC_HOR_MAX", "MPC_ACC_UP_MAX", "MPC_ACC_DOWN_MAX", "MPC_TILTMAX_AIR",
              "MAV_SYS_ID"):
        assert n in names
    sysid = await c.param("MAV_SYS_ID")
    assert sysid.param_type == 6
    assert struct.pack("<f", sysid.param_value) == struct.pack("<i", 1)  # INT32 as its four bytes
    ro = await c.param_set("MAV_SYS_ID", struct.unpack("<f", struct.pack("<i", 7))[0], 6)
    assert struct.unpack("<i", struct.pack("<f", ro.param_value))[0] == 1  # read-only
    pv = await c.param_set("MPC_XY_VEL_MAX", 2.0, 9)
    assert pv.param_value == pytest.approx(2.0)
    assert sim.fleet.limits.mpc_xy_vel_max == pytest.approx(2.0)
    nan = await c.param_set("MPC_XY_VEL_MAX", math.nan, 9)
    assert nan.param_value == pytest.approx(2.0)  # NaN refused, old value echoed
    task = await enter_offboard(sim, c, vel=(5.0, 0.0, -1.0))
    await sim.wait_sim(5.0)
    assert np.hypot(*sim.fleet.vel[0, :2]) < 2.3  # the new limit flies
    task.cancel()


async def test_message_interval_request_message_and_unknown_command(rig):
    sim, c = rig
    assert await c.command(511, 0, 100000) == 4  # HEARTBEAT rate: FAILED, as PX4
    assert await c.command(511, 115, 50000) == 0  # HIL_STATE_QUATERNION at 20 Hz (truth)
    hil = await c.wait_type("HIL_STATE_QUATERNION", 2)
    assert abs(hil.alt - round(sim.world.origin_alt_m * 1000)) < 200  # truth: on the ground
    assert await c.command(511, 32, 200000) == 0  # LOCAL_POSITION_NED at 5 Hz
    await sim.wait_sim(0.5)
    c.pump()
    start = len(c.log)
    await sim.wait_sim(2.0)
    c.pump()
    lpn = [m for _, m in c.log[start:] if m.get_type() == "LOCAL_POSITION_NED"]
    assert 8 <= len(lpn) <= 12
    since = c.mark()
    assert await c.command(512, 148) == 0
    av = await c.wait_type("AUTOPILOT_VERSION", 2, since=since)
    assert av.capabilities & 16  # PARAM_ENCODE_BYTEWISE
    since = c.mark()
    assert await c.command(520, 1) == 0
    await c.wait_type("AUTOPILOT_VERSION", 2, since=since)
    since = c.mark()
    assert await c.command(512, 242) == 0
    await c.wait_type("HOME_POSITION", 2, since=since)
    assert await c.command(31000, 1) == 3  # unknown command: UNSUPPORTED
    assert await c.command(176, 1, 2, 0) == 1  # ALTCTL: not a mode this simulator flies


# the commander's climb and return checked on the truth: no estimate error (the vehicle flies its
# estimate, off by PX4's EKF origin error of ~0.4 m vertical: tests/test_px4_fidelity.py)
@pytest.mark.parametrize("rig", [(6.0, False)], indirect=True)
async def test_takeoff_command_then_hold(rig):
    sim, c = rig
    assert await c.command(22, 0, 0, 0, 0, math.nan, math.nan, math.nan) == 0
    assert sim.mode(0) == "TAKEOFF"
    assert await c.command(400, 1) == 0
    assert await sim.wait_for(lambda: sim.mode(0) == "HOLD", 15.0)
    assert -sim.fleet.pos[0, 2] == pytest.approx(2.5, abs=0.3)  # MIS_TAKEOFF_ALT


# the commander's climb and return checked on the truth: no estimate error (the vehicle flies its
# estimate, off by PX4's EKF origin error of ~0.4 m vertical: tests/test_px4_fidelity.py)
@pytest.mark.parametrize("rig", [(6.0, False)], indirect=True)
async def test_rtl_climbs_returns_and_lands(rig):
    sim, c = rig
    await c.param_set("RTL_RETURN_ALT", 4.0, 9)
    task = await enter_offboard(sim, c, vel=(1.5, 0.0, -1.0))
    await sim.wait_sim(7.0)  # > 4 m from home: PX4's return cone allows RTL_RETURN_ALT (4 m)
    task.cancel()
    assert await c.command(176, 1, 4, 5) == 0
    assert sim.mode(0) == "RTL"
    assert await sim.wait_for(lambda: -sim.fleet.pos[0, 2] > 3.7, 6.0)
    assert await sim.wait_for(lambda: not sim.armed(0), 40.0)
    home = sim.world.home_ned[0]
    assert np.hypot(*(sim.fleet.pos[0, :2] - home[:2])) < 1.5
    assert sim.mode(0) == "HOLD"  # disarmed in RTL: the user intention resets to HOLD


async def test_setpoint_masks_accepted_and_rejected(rig):
    sim, c = rig
    # velocity, acceleration, position (+yaw / yaw rate / neither), position + velocity feed-forward,
    # position + velocity + acceleration, position without yaw
    ok_masks = [2503, 1479, 3527, 1087, 2111, 3135, 2552, 2496, 2048, 3576]
    for m in ok_masks:
        c.setpoint(m, pos=(1, 2, -3), vel=(0.5, 0, 0), acc=(0, 0.1, 0), yaw=0.3, yaw_rate=0.1)
    bad = [dict(mask=3527, frame=7), dict(mask=3527 | 512), dict(mask=0b110111111000 | 0b100),  # frame, force, partial
           dict(mask=3583), dict(mask=3527, vel=(math.nan, 0, 0)), dict(mask=2552, frame=8),
           dict(mask=3527, target=2)]
    for b in bad:
        c.setpoint(**b)
    await sim.wait_for(lambda: sim.counters[0]["datagrams"] >= len(ok_masks) + len(bad), 2.0)
    cnt = sim.counters[0]
    assert cnt["setpoints"] == len(ok_masks)
    assert cnt["setpoints_ignored"] == len(bad) - 1
    assert cnt["wrong_target"] == 1
    assert sim.vehicles[0].last_setpoint.kind == "position"


async def test_body_frame_velocity_is_rotated_by_attitude(tmp_path, port_plan):
    from sim_bridge.world_config import WorldConfig
    f = trio(tmp_path)
    world = WorldConfig.default(f, airborne=True)
    world = dataclasses.replace(world, yaw=(math.pi / 2, 0.0, 0.0))
    async with SimBridge(f, world, port_plan, speed=2.0, camera=False, estimate_error=False) as sim:
        assert sim.armed(0) and sim.mode(0) == "HOLD"
        c = Client(port_plan.client_offboard(0))
        try:
            await c.connect()
            task = asyncio.create_task(c.stream(1479, 0.02, frame=8, vel=(1.0, 0.0, 0.0)))  # forward, body
            await sim.wait_sim(1.3)
            assert await c.command(176, 1, 6, 0) == 0
            assert sim.mode(0) == "OFFBOARD"
            await sim.wait_sim(3.0)
            v = sim.fleet.vel[0]
            assert v[1] > 0.7 and abs(v[0]) < 0.3  # nose east: body forward is NED east
            task.cancel()
        finally:
            c.close()


def _frame(mav: mavlink2.MAVLink, msg) -> bytes:
    return msg.pack(mav)


async def test_malformed_datagrams_are_counted_and_served_through(rig):
    sim, c = rig
    port = sim.port_plan.vehicle_offboard(0)
    rng = np.random.default_rng(1)
    enc = mavlink2.MAVLink(None, srcSystem=200, srcComponent=1)
    good = _frame(enc, enc.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i in range(200):
            s.sendto(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(), ("127.0.0.1", port))
            if i % 5 == 4:
                await asyncio.sleep(0.005)  # do not overflow the socket buffer: every datagram must arrive
        s.sendto(bytes(bad_crc), ("127.0.0.1", port))
        s.sendto(good[:-5], ("127.0.0.1", port))
        s.sendto(b"\xfd" + b"\xff" * 5, ("127.0.0.1", port))
        s.sendto(b"", ("127.0.0.1", port))
        s.sendto(_frame(enc, enc.command_long_encode(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)), ("127.0.0.1", port))
    await sim.wait_for(lambda: sim.counters[0]["datagrams"] >= 205, 3.0)
    cnt = sim.counters[0]
    assert cnt["datagrams"] >= 205
    assert cnt["bad_frames"] + cnt["truncated"] + cnt["malformed"] >= 150
    assert cnt["wrong_target"] >= 1 and not sim.armed(0)
    assert cnt["handler_errors"] == 0
    # still serving: our client's commands are answered, telemetry flows
    assert await c.command(400, 1) == 0
    assert sim.armed(0)
    await c.wait_type("LOCAL_POSITION_NED", 2)


async def test_peer_lock_follows_last_sender_and_falls_back(tmp_path, port_plan):
    f = trio(tmp_path)
    async with SimBridge(f, None, port_plan, speed=1.0, camera=False, peer_timeout_s=1.0) as sim:
        default = Client(port_plan.client_offboard(0))
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        other.bind(("127.0.0.1", 0))
        other.setblocking(False)
        try:
            await default.connect()
            enc = mavlink2.MAVLink(None, srcSystem=250, srcComponent=1)
            other.sendto(_frame(enc, enc.heartbeat_encode(6, 8, 0, 0, 0)), ("127.0.0.1", port_plan.vehicle_offboard(0)))
            # random bytes do not capture the link (PX4 would lock onto this sender)
            other2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            other2.sendto(os.urandom(64), ("127.0.0.1", port_plan.vehicle_offboard(0)))
            other2.close()
            await asyncio.sleep(0.2)
            got = b""
            for _ in range(100):
                try:
                    got += other.recv(4096)
                except BlockingIOError:
                    await asyncio.sleep(0.01)
                if len(got) > 200:
                    break
            assert len(got) > 200  # the server now answers the last valid sender
            assert sim.links[0][0].peer == other.getsockname()
            await asyncio.sleep(1.3)  # silent for longer than peer_timeout_s: back to the default port
            default.pump()
            n0 = len(default.log)
            await asyncio.sleep(0.3)
            default.pump()
            assert len(default.log) - n0 > 3
        finally:
            default.close()
            other.close()


async def test_several_vehicles_fly_independently(tmp_path, port_plan):
    f = trio(tmp_path)
    async with SimBridge(f, None, port_plan, speed=2.0, camera=False) as sim:
        clients = [Client(port_plan.client_offboard(k), sysid=245) for k in range(3)]
        tasks = []
        try:
            for c in clients:
                await c.connect()
            for k, c in enumerate(clients):
                tasks.append(asyncio.create_task(c.stream(VEL_NO_YAW, 0.02, target=k + 1,
                                                          vel=(0.0, 0.0, -0.5 - 0.5 * k))))
            await sim.wait_sim(1.3)
            for k, c in enumerate(clients):
                assert await c.command(176, 1, 6, 0, target=k + 1) == 0
                assert await c.command(400, 1, target=k + 1) == 0
            await sim.wait_sim(6.0)
            z = sim.fleet.pos[:, 2]
            assert z[0] > z[1] > z[2]  # different climb rates
            for k, c in enumerate(clients):
                lp = await c.wait_type("LOCAL_POSITION_NED", 2)
                assert lp.get_srcSystem() == k + 1
        finally:
            for t in tasks:
                t.cancel()
            for c in clients:
                c.close()


async def test_camera_datagrams_and_truthful_telemetry_without_estimate_error(tmp_path, port_plan):
    from offboard.core.bearing_wire import decode
    f = trio(tmp_path)
    cams = []
    for k in range(3):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", port_plan.camera(k)))
        s.setblocking(False)
        cams.append(s)
    try:
        async with SimBridge(f, None, port_plan, speed=2.0, estimate_error=False, delay=False) as sim:
            c = Client(port_plan.client_offboard(2))
            try:
                await c.connect()
                await sim.wait_sim(1.0)
                lp = await c.wait_type("LOCAL_POSITION_NED", 2)
                truth = sim.fleet.pos[2] - sim.world.home_ned[2]
                assert abs(lp.x - truth[0]) < 1e-3 and abs(lp.y - truth[1]) < 1e-3 and abs(lp.z - truth[2]) < 1e-3
            finally:
                c.close()
        for k, s in enumerate(cams):
            frames = []
            while True:
                try:
                    frames.append(decode(s.recv(65536)))
                except BlockingIOError:
                    break
            assert len(frames) >= 10  # ~30 Hz for > 1 s of sim time
            ms = frames[-1]
            assert ms and {m.observer for m in ms} == {f.ids[k]}
            assert {m.neighbour for m in ms} == set(f.neighbours(f.ids[k]))
    finally:
        for s in cams:
            s.close()


async def test_position_setpoints_are_in_each_vehicles_local_frame(tmp_path, port_plan):
    from sim_bridge.world_config import WorldConfig
    f = trio(tmp_path)
    world = WorldConfig.default(f, airborne=True)
    async with SimBridge(f, world, port_plan, speed=3.0, camera=False, estimate_error=False) as sim:
        c = Client(port_plan.client_offboard(1))  # vehicle 1: its home is not the world origin
        try:
            await c.connect()
            home = sim.world.home_ned[1]
            assert np.hypot(*home[:2]) > 1.0
            task = asyncio.create_task(c.stream(POS_YAW, 0.02, target=2, pos=(1.0, -1.0, -3.0)))
            await sim.wait_sim(1.3)
            assert await c.command(176, 1, 6, 0, target=2) == 0
            assert sim.mode(1) == "OFFBOARD"
            await sim.wait_sim(8.0)
            assert sim.fleet.pos[1] - home == pytest.approx([1.0, -1.0, -3.0], abs=0.3)
            lp = await c.wait_type("LOCAL_POSITION_NED", 2)
            assert (lp.x, lp.y, lp.z) == pytest.approx((1.0, -1.0, -3.0), abs=0.3)
            task.cancel()
        finally:
            c.close()
