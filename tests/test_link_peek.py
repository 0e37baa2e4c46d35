"""The link's cheap receive path over real UDP: frames are counted by message id from their
headers, ``decode_only`` drops the unused ones before pymavlink parses or verifies them, skipped
frames from a verified peer's address still count as link health, and ``request_streams`` against
the built-in simulator."""

import asyncio
import math
import os
import socket

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from offboard.mavlink.link import MavlinkLink  # noqa: E402
from offboard.mavlink.px4 import STREAM_RATES, USED_MESSAGES, MavlinkVehicle  # noqa: E402
from offboard.mavlink.signing import setup_signing  # noqa: E402

KEY = bytes(range(32))


def frames(mav, *kinds):
    out = b""
    for k in kinds:
        if k == "hb":
            m = mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 29, 393216, 3)
        elif k == "sys":
            m = mav.sys_status_encode(*[0] * 13)
        elif k == "gpi":
            m = mav.global_position_int_encode(0, 1, 2, 3, 4, 0, 0, 0, 0)
        else:
            m = mav.local_position_ned_encode(0, 1.0, 2.0, -3.0, 0, 0, 0)
        out += m.pack(mav)
        mav.seq = (mav.seq + 1) % 256
    return out


async def settle(link, n, timeout=2.0):
    for _ in range(int(timeout / 0.01)):
        if sum(link.rx_by_id.values()) >= n:
            return
        await asyncio.sleep(0.01)
    assert sum(link.rx_by_id.values()) >= n, link.rx_by_id


async def test_unused_ids_are_counted_and_skipped_used_ones_parsed(port_plan):
    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        link.decode_only(USED_MESSAGES)
        q = link.subscribe()
        mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        dest = ("127.0.0.1", port_plan.client_offboard(0))
        tx.sendto(frames(mav, "hb", "sys", "lpn", "gpi"), dest)  # one datagram, four frames
        await settle(link, 4)
        got = [q.get_nowait().get_type() for _ in range(q.qsize())]
        assert got == ["HEARTBEAT", "LOCAL_POSITION_NED"]
        assert link.rx_by_id == {0: 1, 1: 1, 32: 1, 33: 1}
        assert link.skipped_by_id == {1: 1, 33: 1}
        assert link.stats["rx"] == 2 and link.stats["parse_errors"] == 0 and link.stats["bad_crc"] == 0
        # garbage after valid frames reaches the parser (counted), never silently dropped
        tx.sendto(frames(mav, "sys") + b"\x00garbage", dest)
        await settle(link, 5)
        await asyncio.sleep(0.05)
        assert link.skipped_by_id[1] == 2 and link.stats["parse_errors"] >= 1
        link.decode_only(None)  # back to parsing everything
        tx.sendto(frames(mav, "gpi"), dest)
        msg = await asyncio.wait_for(q.get(), 1.0)
        assert msg.get_type() == "GLOBAL_POSITION_INT"
    finally:
        tx.close()
        await link.close()


async def test_skipped_frames_count_as_health_only_from_a_verified_peer(port_plan):
    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}")
    v = MavlinkVehicle(link, 1)
    good, stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        v.decode_only_used()
        mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        dest = ("127.0.0.1", port_plan.client_offboard(0))
        stranger.sendto(frames(mav, "sys"), dest)  # sysid 1's unused frame from an address never verified
        await settle(link, 1)
        assert math.isnan(v.state.rx_time)  # not heard from
        good.sendto(frames(mav, "hb"), dest)
        await settle(link, 2)
        t_hb = v.state.rx_time
        assert math.isfinite(t_hb) and t_hb > 0
        await asyncio.sleep(0.02)
        good.sendto(frames(mav, "sys"), dest)
        await settle(link, 3)
        assert v.state.rx_time > t_hb and v.state.heartbeats == 1
        v.close()  # stops tracking: neither listener is called any more
        t_closed = v.state.rx_time
        await asyncio.sleep(0.02)
        good.sendto(frames(mav, "sys", "hb"), dest)
        await settle(link, 5)
        assert v.state.rx_time == t_closed and v.state.heartbeats == 1
    finally:
        good.close()
        stranger.close()
        await link.close()


async def test_signed_link_still_verifies_what_it_parses(port_plan):
    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}", signing_key=KEY)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        link.decode_only(USED_MESSAGES)
        q = link.subscribe()
        dest = ("127.0.0.1", port_plan.client_offboard(0))
        forger = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        setup_signing(forger, bytes(32))  # the wrong key
        tx.sendto(frames(forger, "lpn", "gpi"), dest)
        honest = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        setup_signing(honest, KEY)
        tx.sendto(frames(honest, "sys", "lpn"), dest)  # signed frames: 13 more bytes each, still walked
        await settle(link, 4)
        await asyncio.sleep(0.05)
        got = [q.get_nowait() for _ in range(q.qsize())]
        assert [m.get_type() for m in got] == ["LOCAL_POSITION_NED"] and got[0].x == 1.0
        assert link.skipped_by_id == {33: 1, 1: 1}
        assert link.stats["rx"] == 1 and link.mav.signing.badsig_count >= 1
    finally:
        tx.close()
        await link.close()


async def test_request_streams_against_the_simulator(port_plan):
    from offboard.formation_file import load_formation
    from sim_bridge.server import SimBridge

    formation = load_formation("configs/formations/pentagon.yaml")
    async with SimBridge(formation, None, port_plan, speed=1.0, camera=False):
        link = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}")
        v = MavlinkVehicle(link, 1)
        try:
            await v.wait_heartbeat(3.0)
            got = await v.request_streams()
            assert set(got) == set(STREAM_RATES) and all(r == "ACCEPTED" for r in got.values()), got
            # asking for the quaternion at a rate turns ATTITUDE off once it is accepted
            got = await v.request_streams({mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 30.0})
            assert got == {31: "ACCEPTED", 30: "ACCEPTED"}
            # HEARTBEAT's rate is refused (as PX4 does): a NAK is reported, never raised
            refused = await v.request_streams({mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 2.0})
            assert refused == {mavlink2.MAVLINK_MSG_ID_HEARTBEAT: "FAILED"}
            before = dict(link.rx_by_id)
            await asyncio.sleep(1.5)
            new = {k: link.rx_by_id.get(k, 0) - before.get(k, 0) for k in (1, 30, 31, 33)}
            assert new[1] == 0 and new[30] == 0 and new[33] == 0 and new[31] >= 5, new
        finally:
            await link.close()


async def test_attitude_is_not_decoded_while_quaternions_flow_and_is_again_when_they_stop(port_plan):
    """PX4 sends ATTITUDE (~100 Hz) beside ATTITUDE_QUATERNION (~50 Hz): the daemon reads the
    quaternion, so ATTITUDE is skipped unparsed while quaternions come and used again after
    QUATERNION_FRESH_S without one."""
    from offboard.mavlink.px4 import QUATERNION_FRESH_S

    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}")
    v = MavlinkVehicle(link, 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", port_plan.client_offboard(0))
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    ATT = mavlink2.MAVLINK_MSG_ID_ATTITUDE

    def send(*msgs):
        for m in msgs:
            sock.sendto(m.pack(mav), dest)
            mav.seq = (mav.seq + 1) % 256

    try:
        v.decode_only_used()
        send(mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 29, 393216, 3),
             mav.attitude_encode(1, 0.3, 0.0, 0.0, 0, 0, 0))
        await settle(link, 2)
        assert link.skipped_by_id.get(ATT, 0) == 0 and v.state.attitude is not None  # no quaternion yet: used
        roll_only = v.state.attitude.copy()
        send(mav.attitude_quaternion_encode(2, 1.0, 0.0, 0.0, 0.0, 0, 0, 0, [0.0] * 4),
             mav.attitude_encode(3, 0.5, 0.0, 0.0, 0, 0, 0))
        await settle(link, 4)
        assert link.skipped_by_id.get(ATT, 0) == 1  # skipped unparsed while quaternions come
        assert not (v.state.attitude == roll_only).all()  # the quaternion's (identity) attitude
        await asyncio.sleep(QUATERNION_FRESH_S + 0.1)
        send(mav.attitude_encode(4, 0.5, 0.0, 0.0, 0, 0, 0))  # skipped, and it turns decoding back on
        send(mav.attitude_encode(5, 0.5, 0.0, 0.0, 0, 0, 0))
        await settle(link, 6)
        assert link.skipped_by_id[ATT] == 2
        assert v.state.attitude_time > v.state.quaternion_time + QUATERNION_FRESH_S  # ATTITUDE is the attitude again
    finally:
        sock.close()
        await link.close()
