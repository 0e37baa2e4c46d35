"""MavlinkLink over real UDP sockets and a real pty, with pymavlink encoding on both sides."""

import asyncio
import os
import socket

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from offboard.mavlink.link import MavlinkLink, rx_time  # noqa: E402

KEY = bytes(range(32))


async def pair(port_plan, **kw_a):
    """Vehicle-like side binds vehicle_offboard(0) and talks to the client's udpin port."""
    client = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}",
                                    **kw_a.pop("client", {}))
    vehicle = await MavlinkLink.open(
        f"udpout://127.0.0.1:{port_plan.client_offboard(0)}?bind={port_plan.vehicle_offboard(0)}",
        source_system=1, source_component=1, **kw_a.pop("vehicle", {}))
    return client, vehicle


def heartbeat(link):
    return link.mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 29, 393216, 3)


async def next_of(q, timeout=1.0):
    return await asyncio.wait_for(q.get(), timeout)


async def test_send_receive_both_ways(port_plan):
    client, vehicle = await pair(port_plan)
    try:
        q = client.subscribe(["HEARTBEAT", "COMMAND_ACK"])
        vehicle.send(heartbeat(vehicle))
        vehicle.send(vehicle.mav.command_ack_encode(176, 0))
        vehicle.send(vehicle.mav.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0))  # filtered out
        hb, ack = await next_of(q), await next_of(q)
        assert (hb.get_type(), hb.custom_mode, hb.get_srcSystem(), hb.get_srcComponent()) == ("HEARTBEAT", 393216, 1, 1)
        assert (ack.command, ack.result) == (176, 0)
        assert rx_time(hb) > 0
        # udpin replies to the last sender: the vehicle's bound port
        assert client.remote == ("127.0.0.1", port_plan.vehicle_offboard(0))
        got = []
        reader = asyncio.create_task(anext(vehicle.messages()))
        await asyncio.sleep(0)
        client.send(client.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        got.append(await asyncio.wait_for(reader, 1.0))
        assert got[0].get_type() == "COMMAND_LONG" and got[0].param1 == 1
        assert got[0].get_srcSystem() == 1 and got[0].get_srcComponent() == 191
        assert client.stats["tx"] == 1 and vehicle.stats["tx"] == 3 and client.stats["rx"] == 3
    finally:
        await client.close()
        await vehicle.close()


async def test_udpin_before_any_peer_does_not_send(port_plan):
    client = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}")
    client.send(heartbeat(client))
    assert client.stats["tx"] == 0 and client.stats["tx_unrouted"] == 1
    await client.close()


async def test_malformed_datagrams_are_counted_and_link_keeps_working(port_plan):
    client, vehicle = await pair(port_plan)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        q = client.subscribe(["HEARTBEAT"])
        dest = ("127.0.0.1", port_plan.client_offboard(0))
        good = heartbeat(vehicle).pack(vehicle.mav)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        raw.sendto(b"\x00garbage\xff" * 5, dest)  # bad prefix
        raw.sendto(bytes(bad_crc), dest)  # CRC
        raw.sendto(good[:9], dest)  # truncated frame
        raw.sendto(b"", dest)
        raw.sendto(os.urandom(300), dest)
        await asyncio.sleep(0.1)
        vehicle.send(heartbeat(vehicle))
        hb = await next_of(q)
        assert hb.custom_mode == 393216
        s = client.stats
        assert s["bad_crc"] >= 1 and s["parse_errors"] >= 2 and s["rx"] == 1 and s["datagrams"] == 6
        # garbage from a stranger never became the reply address
        assert client.remote == ("127.0.0.1", port_plan.vehicle_offboard(0))
    finally:
        raw.close()
        await client.close()
        await vehicle.close()


async def test_signing_round_trip_and_rejections(port_plan):
    client, vehicle = await pair(port_plan, client={"signing_key": KEY}, vehicle={"signing_key": KEY})
    intruder = await MavlinkLink.open(f"udpout://127.0.0.1:{port_plan.client_offboard(0)}",
                                      source_system=1, source_component=1)
    wrong = await MavlinkLink.open(f"udpout://127.0.0.1:{port_plan.client_offboard(0)}",
                                   source_system=1, source_component=1, signing_key=bytes(32))
    try:
        q = client.subscribe(["HEARTBEAT"])
        vehicle.send(heartbeat(vehicle))
        hb = await next_of(q)
        assert hb._signed and hb.get_srcSystem() == 1
        # the signed client signs what it sends; the vehicle verifies it
        vq = vehicle.subscribe(["COMMAND_LONG"])
        client.send(client.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        cmd = await next_of(vq)
        assert cmd._signed
        intruder.send(heartbeat(intruder))  # unsigned
        wrong.send(heartbeat(wrong))  # wrong key
        replay = heartbeat(vehicle).pack(vehicle.mav)  # signed, then sent twice: second is a replay
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.sendto(replay, ("127.0.0.1", port_plan.client_offboard(0)))
        raw.sendto(replay, ("127.0.0.1", port_plan.client_offboard(0)))
        raw.close()
        await asyncio.sleep(0.2)
        assert q.qsize() == 1  # only the first copy of the replayed frame
        q.get_nowait()
        s = client.stats
        assert s["bad_signature"] == 3 and s["rx"] == 2
        # a forged frame (wrong key, newer timestamp) did not make genuine frames look like replays
        vehicle.send(heartbeat(vehicle))
        assert (await next_of(q))._signed
    finally:
        for link in (client, vehicle, intruder, wrong):
            await link.close()


async def test_signing_key_must_be_32_bytes():
    with pytest.raises(ValueError, match="32 bytes, got 5"):
        await MavlinkLink.open("udpin://127.0.0.1:0", signing_key=b"short")


async def test_slow_subscriber_drops_oldest_and_close_ends_iteration(port_plan):
    client, vehicle = await pair(port_plan)
    try:
        q = client.subscribe(["COMMAND_ACK"], maxsize=4)
        for i in range(10):
            vehicle.send(vehicle.mav.command_ack_encode(i, 0))
        await asyncio.sleep(0.2)
        assert client.stats["dropped"] == 6
        assert [q.get_nowait().command for _ in range(4)] == [6, 7, 8, 9]
        it = client.messages()
        nxt = asyncio.create_task(anext(it))
        await asyncio.sleep(0.01)
        await client.close()
        with pytest.raises(StopAsyncIteration):
            await asyncio.wait_for(nxt, 1.0)
    finally:
        await client.close()
        await vehicle.close()


async def test_serial_over_a_pty():
    master, slave = os.openpty()
    link = await MavlinkLink.open(f"serial://{os.ttyname(slave)}:921600")
    peer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    peer.robust_parsing = True
    try:
        q = link.subscribe(["HEARTBEAT"])
        frame = heartbeat(link).pack(peer)
        os.write(master, b"\x01\x02junk" + frame[:7])  # a stream may split a frame anywhere
        await asyncio.sleep(0.05)
        os.write(master, frame[7:] + frame)
        a, b = await next_of(q), await next_of(q)
        assert a.custom_mode == b.custom_mode == 393216 and a.get_srcSystem() == 1
        assert link.stats["parse_errors"] >= 1
        link.send(link.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        await asyncio.sleep(0.05)
        msgs = peer.parse_buffer(os.read(master, 4096))
        assert [m.get_type() for m in msgs] == ["COMMAND_LONG"] and msgs[0].command == 400
    finally:
        await link.close()
        os.close(master)
        os.close(slave)


async def test_own_heartbeat_task(port_plan):
    from offboard.mavlink.link import send_heartbeats

    client, vehicle = await pair(port_plan)
    try:
        vehicle.send(heartbeat(vehicle))  # the udpin side learns its peer
        q = vehicle.subscribe(["HEARTBEAT"])
        await asyncio.sleep(0.05)
        task = asyncio.create_task(send_heartbeats(client, period=0.05))
        hbs = [await next_of(q) for _ in range(3)]
        task.cancel()
        assert all(h.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER and h.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
                   and h.get_srcComponent() == 191 for h in hbs)
        await client.close()
        assert len(client.autopilots) == 1 and 1 in client.autopilots  # the vehicle's, not our own
    finally:
        await client.close()
        await vehicle.close()


async def test_batched_receive_reads_only_on_drain_with_kernel_arrival_stamps(port_plan):
    import time

    client, vehicle = await pair(port_plan)
    try:
        q = client.subscribe(["HEARTBEAT", "ATTITUDE"])
        assert client.batch_receive(True)
        t_sent = time.time()
        for k in range(5):
            vehicle.send(vehicle.mav.attitude_encode(k, 0.1 * k, 0.0, 0.0, 0, 0, 0))
        await asyncio.sleep(0.2)  # the event loop runs, but nothing is read while batching
        assert q.empty() and client.stats["datagrams"] == 0
        t_drain = time.time()
        assert client.drain() == 5
        got = [q.get_nowait() for _ in range(5)]
        assert [m.time_boot_ms for m in got] == list(range(5))
        stamps = [rx_time(m) for m in got]
        assert all(t_sent - 0.01 <= t <= t_drain for t in stamps)  # when they arrived, not when read
        assert t_drain - max(stamps) > 0.1
        vehicle.send(heartbeat(vehicle))
        await asyncio.sleep(0.1)
        assert q.empty()
        assert client.batch_receive(False) is False  # reads what is waiting, then per datagram again
        assert q.get_nowait().get_type() == "HEARTBEAT"
        vehicle.send(heartbeat(vehicle))
        assert (await next_of(q)).get_type() == "HEARTBEAT"
        assert client.drain() == 0  # not batching: nothing to drain
    finally:
        await client.close()
        await vehicle.close()
