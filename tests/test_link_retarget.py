"""Who a link sends to, over real UDP sockets (issue 11, the retargeting holes the MAVLink fuzz found):

- the daemon's udpin link (offboard/mavlink/link.py) follows only its autopilot: the address of the
  first autopilot HEARTBEAT of the expected sysid and component; frames of other systems, forged
  HEARTBEATs and frames claiming its sysid from another address never move where it sends (refused
  and counted); the autopilot restarted on another port is followed once its old address is silent;
- the simulator's links (sim_bridge/links.py) follow only a client that addresses the vehicle
  (target_system = its sysid, or a GCS/companion HEARTBEAT); garbage, other vehicles' HEARTBEATs
  and frames for other systems never take its telemetry.
"""

import asyncio
import os
import socket

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from offboard.mavlink import link as link_mod  # noqa: E402
from offboard.mavlink.link import MavlinkLink  # noqa: E402
from offboard.mavlink.px4 import MavlinkVehicle  # noqa: E402


def udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def frame(mav, msg) -> bytes:
    buf = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf


def autopilot_hb(mav) -> bytes:
    return frame(mav, mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 157, 393216, 4))


def position(mav, x: float) -> bytes:
    return frame(mav, mav.local_position_ned_encode(0, x, 0.0, -5.0, 0, 0, 0))


def received(sock: socket.socket) -> list[int]:
    """Message ids of every frame waiting on ``sock``."""
    ids = []
    while True:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return ids
        i = 0
        while i + 12 <= len(data) and data[i] == 0xFD:
            ids.append(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
            i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)


async def until(pred, timeout: float = 2.0) -> bool:
    for _ in range(int(timeout / 0.01)):
        if pred():
            return True
        await asyncio.sleep(0.01)
    return pred()


async def send_ours(link: MavlinkLink) -> None:
    """One untargeted (HEARTBEAT) and one targeted (COMMAND_LONG to sysid 1) message from the daemon side."""
    link.send(link.mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4))
    link.send(link.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    await asyncio.sleep(0.1)


# ------------------------------------------------------------------ the daemon's link


async def test_daemon_link_never_retargets_to_a_stranger(port_plan):
    port = port_plan.client_offboard(0)
    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port}")
    v = MavlinkVehicle(link, 1)  # follows sysid 1, component 1
    px4, stranger = udp(), udp()
    dest = ("127.0.0.1", port)
    real, forged, foreign = (mavlink2.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 1, 200))
    try:
        # before its first HEARTBEAT even frames claiming sysid 1 set nothing
        stranger.sendto(position(forged, 99.0), dest)
        stranger.sendto(frame(forged, forged.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                                              0, 0, 4)), dest)  # sysid 1, but a GCS
        assert await until(lambda: link.stats["datagrams"] >= 2)
        assert link.remote is None and 1 not in link.peers and link.stats["before_heartbeat"] == 2
        px4.sendto(autopilot_hb(real), dest)
        assert await until(lambda: link.remote == px4.getsockname())
        await v.wait_heartbeat(1.0)
        # a foreign autopilot's HEARTBEAT, its frames, a forged HEARTBEAT and position for sysid 1
        stranger.sendto(autopilot_hb(foreign), dest)
        stranger.sendto(frame(foreign, foreign.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)), dest)
        stranger.sendto(autopilot_hb(forged), dest)
        stranger.sendto(position(forged, 99.0), dest)
        px4.sendto(position(real, 1.0), dest)
        assert await until(lambda: link.stats["datagrams"] >= 7)
        await asyncio.sleep(0.05)
        assert link.remote == px4.getsockname() and link.peers[1] == px4.getsockname()
        assert link.stats["retarget_refused"] == 2 and link.stats["retargets"] == 0
        assert v.state.position[0] == 1.0  # the forged position never reached the vehicle's state
        assert 200 in link.autopilots  # heard (for the sysid-mismatch diagnosis), not followed
        await send_ours(link)
        assert sorted(received(px4)) == [0, 76] and received(stranger) == []
    finally:
        px4.close()
        stranger.close()
        await link.close()


async def test_daemon_link_follows_its_autopilot_restarted_on_another_port(port_plan, monkeypatch):
    monkeypatch.setattr(link_mod, "RETARGET_SILENCE_S", 0.3)
    port = port_plan.client_offboard(0)
    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port}")
    MavlinkVehicle(link, 1)
    old, new = udp(), udp()
    dest = ("127.0.0.1", port)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    old_addr = old.getsockname()
    try:
        old.sendto(autopilot_hb(mav), dest)
        assert await until(lambda: link.remote == old_addr)
        new.sendto(autopilot_hb(mav), dest)  # the old address spoke 0 s ago: refused
        assert await until(lambda: link.stats["retarget_refused"] == 1)
        assert link.remote == old_addr
        old.close()  # the autopilot restarts on another port: its old address goes silent
        await asyncio.sleep(0.4)
        new.sendto(position(mav, 2.0), dest)  # only its HEARTBEAT may move the link
        assert await until(lambda: link.stats["retarget_refused"] == 2)
        assert link.remote == old_addr and link.stats["retargets"] == 0
        new.sendto(autopilot_hb(mav), dest)
        assert await until(lambda: link.remote == new.getsockname())
        assert link.stats["retargets"] == 1 and link.peers[1] == new.getsockname()
        await send_ours(link)
        assert sorted(received(new)) == [0, 76]
    finally:
        new.close()
        await link.close()


async def test_follow_keeps_an_autopilot_heard_before(port_plan):
    """A link opened, the autopilot's HEARTBEAT received, then the vehicle object made: no re-wait."""
    port = port_plan.client_offboard(0)
    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port}")
    px4, stranger = udp(), udp()
    dest = ("127.0.0.1", port)
    try:
        px4.sendto(autopilot_hb(mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)), dest)
        stranger.sendto(position(mavlink2.MAVLink(None, srcSystem=2, srcComponent=1), 0.0), dest)
        assert await until(lambda: link.stats["datagrams"] >= 2)
        assert link.remote == stranger.getsockname()  # nobody followed yet: the last sender
        MavlinkVehicle(link, 1)
        assert link.remote == px4.getsockname() and link.peers[1] == px4.getsockname()
        MavlinkVehicle(link, 2)  # sysid 2 was heard only from an unverified frame: forgotten
        assert 2 not in link.peers
    finally:
        px4.close()
        stranger.close()
        await link.close()


# ------------------------------------------------------------------ the simulator's links


async def test_simulator_follows_only_a_client_addressing_the_vehicle(port_plan):
    from offboard.formation_file import load_formation
    from sim_bridge.links import GCS_LINK, OFFBOARD_LINK
    from sim_bridge.server import SimBridge

    formation = load_formation("configs/formations/pentagon.yaml")
    async with SimBridge(formation, None, port_plan, speed=1.0, camera=False) as sim:
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", port_plan.client_offboard(0)))  # the default client port
        client.setblocking(False)
        stranger, gcs = udp(), udp()
        vehicle = ("127.0.0.1", port_plan.vehicle_offboard(0))
        link = sim.links[0][OFFBOARD_LINK]
        me = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
        bad = mavlink2.MAVLink(None, srcSystem=200, srcComponent=1)
        try:
            client.sendto(frame(me, me.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                                        0, 0, 4)), vehicle)
            assert await until(lambda: link.peer == client.getsockname())
            garbage = [autopilot_hb(bad),  # another vehicle's HEARTBEAT
                       frame(bad, bad.command_long_encode(200, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),  # for sysid 200
                       frame(bad, bad.set_position_target_local_ned_encode(0, 2, 1, 1, 3527, 0, 0, 0, 1, 0, 0,
                                                                           0, 0, 0, 0, 0)),  # for vehicle 2
                       frame(bad, bad.command_long_encode(1, 5, 400, 0, 1, 0, 0, 0, 0, 0, 0)),  # another component
                       os.urandom(40), b"\xfd" + os.urandom(30)]
            n0 = sim.counters[0]["datagrams"]
            for g in garbage:
                stranger.sendto(g, vehicle)
            assert await until(lambda: sim.counters[0]["datagrams"] >= n0 + len(garbage))
            await asyncio.sleep(0.5)  # telemetry keeps flowing meanwhile
            assert link.peer == client.getsockname() and sim.counters[0]["peer_refused"] >= 4
            assert received(stranger) == [] and len(received(client)) > 10
            # a frame addressed to vehicle 1 is a client of it (as PX4, which has no more to go on)
            stranger.sendto(frame(bad, bad.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)), vehicle)
            assert await until(lambda: link.peer == stranger.getsockname())
            # a broadcast command (target_system 0, which the dispatcher takes as PX4 does) is a client
            # too: its COMMAND_ACK goes back to its sender
            caster = udp()
            caster.sendto(frame(bad, bad.command_long_encode(0, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)), vehicle)
            assert await until(lambda: link.peer == caster.getsockname())
            got: list[int] = []
            assert await until(lambda: got.extend(received(caster)) or mavlink2.MAVLINK_MSG_ID_COMMAND_ACK in got)
            caster.close()
            # the GCS link: a GCS HEARTBEAT from anywhere is a GCS (QGroundControl sends one first)
            gm = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            gcs.sendto(frame(gm, gm.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4)),
                       ("127.0.0.1", port_plan.vehicle_gcs(0)))
            assert await until(lambda: sim.links[0][GCS_LINK].peer == gcs.getsockname())
            assert await until(lambda: len(received(gcs)) > 0)
        finally:
            for s in (client, stranger, gcs):
                s.close()
