"""PX4 helpers without a vehicle: mode table, parameter encoding, state from encoded telemetry,
attitude history lookups."""

import math
import os
import struct

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from offboard.mavlink import px4  # noqa: E402


@pytest.mark.parametrize("name, custom", [("OFFBOARD", 393216), ("POSCTL", 196608), ("HOLD", 50593792),
                                          ("TAKEOFF", 33816576), ("RTL", 84148224), ("LAND", 100925440)])
def test_mode_table_matches_px4(name, custom):
    assert px4.custom_mode(name) == custom
    assert px4.mode_name(custom) == name


def test_unknown_modes_and_names():
    assert px4.mode_name(4 << 16 | 9 << 24) == "MODE(4/9)"
    assert px4.mode_name(3 << 16 | 1 << 24) == "POSCTL"  # a POSCTL sub mode is still POSCTL
    with pytest.raises(ValueError, match="unknown PX4 mode 'FLY'"):
        px4.custom_mode("FLY")
    assert px4.result_name(1) == "TEMPORARILY_REJECTED" and px4.result_name(None) == "NO_ACK"
    assert px4.command_name(176) == "DO_SET_MODE"


@pytest.mark.parametrize("value", [0, 1, 5, -1, 2**31 - 1, -(2**31)])
def test_int32_params_travel_bytewise(value):
    wire, ptype = px4.encode_param(value, int_type=True)
    assert ptype == mavlink2.MAV_PARAM_TYPE_INT32
    assert struct.pack("<f", wire) == struct.pack("<i", value)
    # through a real PARAM_VALUE frame and back
    mav = mavlink2.MAVLink(None, 1, 1)
    frame = mav.param_value_encode(b"COM_OBL_RC_ACT", wire, ptype, 1, 0).pack(mav)
    msg = mavlink2.MAVLink(None, 2, 1).parse_buffer(frame)[0]
    assert px4.decode_param(msg.param_value, msg.param_type) == value


def test_param_encoding_refuses_bad_values():
    with pytest.raises(ValueError, match="whole"):
        px4.encode_param(1.5, int_type=True)
    with pytest.raises(ValueError, match="out of range"):
        px4.encode_param(2**31, int_type=True)
    with pytest.raises(ValueError, match="finite"):
        px4.encode_param(math.nan, int_type=False)
    assert px4.encode_param(1.5, int_type=False) == (1.5, mavlink2.MAV_PARAM_TYPE_REAL32)


def _decoded(msg):
    mav = mavlink2.MAVLink(None, 1, 1)
    out = mavlink2.MAVLink(None, 255, 0).parse_buffer(msg.pack(mav))[0]
    out._rx_time = 1000.0
    return out


def test_state_from_encoded_telemetry():
    s = px4.VehicleState(sysid=1)
    s.update(_decoded(mavlink2.MAVLink_heartbeat_message(2, 12, 157, 393216, 4, 3)))
    assert s.mode == "OFFBOARD" and s.armed and s.heartbeat_time == 1000.0
    s.update(_decoded(mavlink2.MAVLink_local_position_ned_message(1, 1.0, 2.0, -3.0, 0.1, 0.2, -0.3)))
    assert np.allclose(s.position, [1, 2, -3]) and np.allclose(s.velocity, [0.1, 0.2, -0.3])
    assert s.altitude == pytest.approx(3.0)
    s.update(_decoded(mavlink2.MAVLink_extended_sys_state_message(0, mavlink2.MAV_LANDED_STATE_IN_AIR)))
    assert s.landed == "IN_AIR"
    s.update(_decoded(mavlink2.MAVLink_global_position_int_message(1, 473977418, 85455939, 488000, 3000,
                                                                    100, -50, 0, 9000)))
    lat, _lon, _alt, rel = s.global_position
    assert lat == pytest.approx(47.3977418) and rel == pytest.approx(3.0)
    assert np.allclose(s.global_velocity, [1.0, -0.5, 0.0])
    s.update(_decoded(mavlink2.MAVLink_heartbeat_message(2, 12, 29, 50593792, 3, 3)))
    assert s.mode == "HOLD" and not s.armed and s.heartbeats == 2


def quat_yaw(yaw):
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def test_vehicle_state_keeps_an_attitude_history_for_exposure_lookups():
    """ATTITUDE_QUATERNION samples land in the (shared, offboard.bearings.attitude) history."""
    st = px4.VehicleState(sysid=1)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    for i in range(12):
        q = quat_yaw(0.1 * i)
        msg = mav.attitude_quaternion_encode(0, *q, 0, 0, 0)
        msg._rx_time = 100.0 + 0.1 * i
        st.update(msg)
    q = st.attitude_history.at(100.85)
    assert q is not None and 2 * math.atan2(q[3], q[0]) == pytest.approx(0.85, abs=1e-3)
    assert st.attitude_history.at(102.0) is None  # beyond the newest by more than the tolerance
    msg = mav.attitude_encode(0, 0.0, 0.0, 0.5, 0, 0, 0)  # ignored while quaternions are fresh
    msg._rx_time = 101.2
    st.update(msg)
    assert 2 * math.atan2(st.attitude[3], st.attitude[0]) == pytest.approx(1.1, abs=1e-9)


# ----- command_long against a real pymavlink peer over UDP -----

from offboard.mavlink.link import MavlinkLink  # noqa: E402


async def _pair(port_plan, respond):
    client = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}")
    peer = await MavlinkLink.open(
        f"udpout://127.0.0.1:{port_plan.client_offboard(0)}?bind={port_plan.vehicle_offboard(0)}",
        source_system=1, source_component=1)
    seen = []

    def on(m):
        if m.get_type() == "COMMAND_LONG":
            seen.append(m.confirmation)
            for result in respond(m, len(seen)):
                peer.send(peer.mav.command_ack_encode(m.command, result))

    peer.add_listener(on)
    peer.send(peer.mav.heartbeat_encode(2, 12, 29, 50593792, 3))
    v = px4.MavlinkVehicle(client, 1)
    await v.wait_heartbeat(2.0)
    return v, client, peer, seen


async def test_command_retries_with_confirmation_then_times_out(port_plan):
    v, client, peer, seen = await _pair(port_plan, lambda m, n: [])
    try:
        with pytest.raises(px4.CommandTimeout, match="no COMMAND_ACK for COMPONENT_ARM_DISARM after 3 attempts"):
            await v.command_long(400, 1, timeout=0.1, retries=2)
        assert seen == [0, 1, 2]
        assert not await v.arm(timeout=0.05)
        assert "no COMMAND_ACK" in v.last_error
    finally:
        await client.close()
        await peer.close()


async def test_lost_ack_retry_duplicates_and_in_progress(port_plan):
    # 1st attempt unanswered, 2nd answered IN_PROGRESS then ACCEPTED twice (PX4 duplicates ACKs)
    def respond(m, n):
        if m.command == 400:
            return [] if n == 1 else [mavlink2.MAV_RESULT_IN_PROGRESS, 0, 0]
        return [mavlink2.MAV_RESULT_DENIED]

    v, client, peer, seen = await _pair(port_plan, respond)
    try:
        assert await v.command_long(400, 1, timeout=0.2, retries=3) == 0
        assert seen == [0, 1]
        assert await v.command_long(176, 1, 6, 0, timeout=0.2) == mavlink2.MAV_RESULT_DENIED
        assert not await v.set_mode("OFFBOARD", timeout=0.2)
        assert v.last_error == "sysid 1: DO_SET_MODE OFFBOARD refused: DENIED"
    finally:
        await client.close()
        await peer.close()


async def test_a_broken_listener_is_counted_and_the_link_keeps_working(port_plan):
    v, client, peer, _ = await _pair(port_plan, lambda m, n: [0])
    try:
        def broken(m):
            raise RuntimeError("bug in a listener")
        client.add_listener(broken)
        assert await v.command_long(400, 1, timeout=0.5) == 0
        assert client.stats["listener_errors"] >= 1
    finally:
        await client.close()
        await peer.close()


async def test_two_vehicles_sharing_one_udpin_port(port_plan):
    """PX4 SITL instances > 9 all send to 14549: one link, two MavlinkVehicle objects, replies routed by sysid."""
    client = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}")
    peers = [await MavlinkLink.open(
        f"udpout://127.0.0.1:{port_plan.client_offboard(0)}?bind={port_plan.vehicle_offboard(i)}",
        source_system=i + 1, source_component=1) for i in range(2)]
    got = {1: [], 2: []}
    try:
        for i, p in enumerate(peers):
            p.add_listener(lambda m, i=i: got[i + 1].append(m.target_system) if m.get_type() == "COMMAND_LONG" else None)
            p.add_listener(lambda m, p=p: p.send(p.mav.command_ack_encode(m.command, 0))
                           if m.get_type() == "COMMAND_LONG" else None)
        for p in peers:
            p.send(p.mav.heartbeat_encode(2, 12, 29, 50593792, 3))
        v1, v2 = px4.MavlinkVehicle(client, 1), px4.MavlinkVehicle(client, 2)
        await v1.wait_heartbeat(2.0)
        peers[0].send(peers[0].mav.heartbeat_encode(2, 12, 29, 50593792, 3))  # sysid 1 spoke last
        await v2.wait_heartbeat(2.0)
        assert await v2.command_long(400, 1, timeout=0.5) == 0  # reaches sysid 2, not the last sender
        assert await v1.command_long(400, 1, timeout=0.5) == 0
        assert got == {1: [1], 2: [2]}
        v3 = px4.MavlinkVehicle(client, 3)
        with pytest.raises(px4.SysidMismatch, match=r"expected autopilot sysid 3, got HEARTBEAT from sysid 1, 2"):
            await v3.wait_heartbeat(0.3)
    finally:
        await client.close()
        for p in peers:
            await p.close()


async def test_both_backends_implement_the_one_vehicle_interface():
    """The daemon flies through offboard.mavlink.vehicle.Vehicle; what differs is a capability."""
    from offboard.mavlink.mavsdk_backend import MavsdkVehicle
    from offboard.mavlink.vehicle import Vehicle

    v = await px4.MavlinkVehicle.open("udpin://127.0.0.1:0", 3)
    try:
        m = await MavsdkVehicle.open("udpin://0.0.0.0:14540", 3)  # nothing opened before connect()
        for x in (v, m):
            assert isinstance(x, Vehicle) and x.target_system == 3
            assert x.attitude is x.state.attitude_history  # the one attitude history
        assert (v.supports_position_setpoints, m.supports_position_setpoints) == (True, False)
        assert "sysid 3" in v.description and "MAVSDK" in m.description
        with pytest.raises(Exception, match="no raw setpoint stream"):
            m.send_setpoint(None)
    finally:
        await v.aclose()
    assert v.link.closed  # it owned its link


@pytest.mark.parametrize("q", [(math.nan, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 0.0), (math.inf, 0.0, 0.0, 0.0)])
def test_unusable_attitude_never_enters_the_history(q):
    """A non-finite or degenerate ATTITUDE_QUATERNION (one decode: core.rotation.attitude_of) is
    counted and refused; the last good attitude stays the one bearings are rotated with."""
    st = px4.VehicleState(sysid=1)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    good = mav.attitude_quaternion_encode(0, *quat_yaw(0.3), 0, 0, 0)
    good._rx_time = 100.0
    st.update(good)
    bad = mav.attitude_quaternion_encode(0, *q, 0, 0, 0)
    bad._rx_time = 100.05
    st.update(bad)
    assert st.bad_attitudes == 1 and st.attitude_time == 100.0
    assert np.all(np.isfinite(st.attitude)) and 2 * math.atan2(st.attitude[3], st.attitude[0]) == pytest.approx(0.3)
    assert np.all(np.isfinite(st.attitude_history.at(100.05)))
