"""Setpoint masks on the wire, refusal of non-finite values, the fresh-only sender and its watchdog."""

import asyncio
import math
import os
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from offboard.mavlink import setpoints as sps  # noqa: E402
from offboard.mavlink.link import MavlinkLink  # noqa: E402
from offboard.mavlink.px4 import MavlinkVehicle  # noqa: E402

CASES = [  # (setpoint, type_mask from the PX4 facts, checked fields)
    (sps.velocity((1.0, -2.0, -0.5), yaw=0.3), 2503, dict(vx=1.0, vy=-2.0, vz=-0.5, yaw=0.3)),
    (sps.velocity((1.0, 0.0, 0.0), yaw_rate=0.2), 1479, dict(vx=1.0, yaw_rate=0.2)),
    (sps.velocity((0.0, 0.5, 0.0)), 3527, dict(vy=0.5)),
    (sps.acceleration((0.5, 0.0, -1.0), yaw_rate=-0.1), 1087, dict(afx=0.5, afz=-1.0, yaw_rate=-0.1)),
    (sps.acceleration((0.5, 0.0, 0.0), yaw=1.0), 2111, dict(afx=0.5, yaw=1.0)),
    (sps.acceleration((0.0, 0.0, 0.25)), 3135, dict(afz=0.25)),
    (sps.position((3.0, 4.0, -5.0), yaw=0.0), 2552, dict(x=3.0, y=4.0, z=-5.0)),
    (sps.position((3.0, 4.0, -5.0)), 3576, dict(x=3.0)),
    (sps.position_velocity((1.0, 2.0, -3.0), (0.5, 0.0, 0.0), yaw=0.1), 2496, dict(x=1.0, vx=0.5)),
    (sps.velocity((1.0, 0.0, 0.0), frame="body_ned"), 3527, dict(vx=1.0)),
]


@pytest.fixture
async def pair(port_plan):
    client = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(0)}")
    peer = await MavlinkLink.open(
        f"udpout://127.0.0.1:{port_plan.client_offboard(0)}?bind={port_plan.vehicle_offboard(0)}",
        source_system=1, source_component=1)
    peer.send(peer.mav.heartbeat_encode(2, 12, 29, 0, 3))  # so the udpin side learns where to send
    vehicle = MavlinkVehicle(client, target_system=1)
    await vehicle.wait_heartbeat(2.0)
    yield vehicle, peer
    await client.close()
    await peer.close()


async def test_masks_and_frames_on_the_wire(pair):
    vehicle, peer = pair
    q = peer.subscribe(["SET_POSITION_TARGET_LOCAL_NED"])
    for sp, _, _ in CASES:
        sps.send_setpoint(vehicle, sp)
    for sp, mask, fields in CASES:
        m = await asyncio.wait_for(q.get(), 1.0)
        # decode again with an independent parser from the raw bytes
        again = mavlink2.MAVLink(None, 255, 0).parse_buffer(bytes(m.get_msgbuf()))[0]
        assert again.type_mask == mask == sps.type_mask(sp)
        want_frame = 8 if sp.frame == "body_ned" else 1
        assert again.coordinate_frame == want_frame
        assert (again.target_system, again.target_component) == (1, 1)
        for k, v in fields.items():
            assert getattr(again, k) == pytest.approx(v, abs=1e-6), k


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_setpoints_are_refused(bad):
    for build in (lambda: sps.velocity((0.0, bad, 0.0)), lambda: sps.acceleration((bad, 0, 0)),
                  lambda: sps.position((0, 0, bad)), lambda: sps.velocity((0, 0, 0), yaw=bad),
                  lambda: sps.acceleration((0, 0, 0), yaw_rate=bad),
                  lambda: sps.position_velocity((0, 0, 0), (0, 0, bad))):
        with pytest.raises(sps.SetpointError, match="non-finite"):
            build()


def test_bad_combinations_are_refused():
    with pytest.raises(sps.SetpointError, match="not both"):
        sps.velocity((0, 0, 0), yaw=0.1, yaw_rate=0.1)
    with pytest.raises(sps.SetpointError, match="frame 'global'"):
        sps.velocity((0, 0, 0), frame="global")
    with pytest.raises(sps.SetpointError, match="3 components"):
        sps.velocity((0, 0))


async def test_a_nan_smuggled_into_a_built_setpoint_never_reaches_the_wire(pair):
    vehicle, peer = pair
    q = peer.subscribe(["SET_POSITION_TARGET_LOCAL_NED"])
    sender = sps.SetpointSender(vehicle)
    sp = sps.velocity((1.0, 0.0, 0.0))
    object.__setattr__(sp, "velocity", (math.nan, 0.0, 0.0))  # bypassing the frozen dataclass
    with pytest.raises(sps.SetpointError):
        sender.send(sp)
    with pytest.raises(sps.SetpointError):
        sps.send_setpoint(vehicle, sp)
    assert sender.send(sps.velocity((0.5, 0.0, 0.0)))
    m = await asyncio.wait_for(q.get(), 1.0)
    assert m.vx == 0.5  # the first thing on the wire is the valid setpoint
    await asyncio.sleep(0.05)
    assert q.empty() and sender.counts["invalid"] == 1


async def test_sender_sends_fresh_only(pair):
    vehicle, peer = pair
    q = peer.subscribe(["SET_POSITION_TARGET_LOCAL_NED"])
    sender = sps.SetpointSender(vehicle, stall_timeout=0.3)
    t = time.monotonic()
    assert sender.send(sps.velocity((1, 0, 0)), t)
    assert not sender.send(sps.velocity((2, 0, 0)), t)  # same timestamp: not fresh
    assert not sender.send(sps.velocity((3, 0, 0)), t - 0.1)  # older
    assert not sender.send(sps.velocity((4, 0, 0)), time.monotonic() - 1.0)  # computed too long ago
    assert sender.send(sps.velocity((5, 0, 0)), time.monotonic())
    got = [(await asyncio.wait_for(q.get(), 1.0)).vx for _ in range(2)]
    assert got == [1.0, 5.0] and sender.counts["stale"] == 3


async def test_watchdog_stops_the_stream_on_stall(pair):
    vehicle, peer = pair
    q = peer.subscribe(["SET_POSITION_TARGET_LOCAL_NED"])
    sender = sps.SetpointSender(vehicle, stall_timeout=0.3)
    watch = asyncio.create_task(sender.watch())
    for _ in range(10):  # a healthy controller at 20 Hz
        assert sender.send(sps.velocity((1, 0, 0)))
        await asyncio.sleep(0.05)
    t_hang = time.monotonic()  # ... then it hangs
    assert await asyncio.wait_for(watch, 1.0) is True
    took = time.monotonic() - t_hang
    assert sender.stalled and 0.25 <= took <= 0.5
    # a late setpoint from the recovered controller is refused: the stream stays stopped
    assert not sender.send(sps.velocity((9, 0, 0)))
    await asyncio.sleep(0.1)
    vx = [q.get_nowait().vx for _ in range(q.qsize())]
    assert len(vx) == 10 and 9.0 not in vx
    sender.reset()  # a new offboard entry may stream again
    assert sender.send(sps.velocity((2, 0, 0)))


async def test_stop_ends_the_watch(pair):
    vehicle, _ = pair
    sender = sps.SetpointSender(vehicle)
    watch = asyncio.create_task(sender.watch())
    await asyncio.sleep(0.05)
    sender.stop()
    assert await asyncio.wait_for(watch, 1.0) is False
    assert not sender.send(sps.velocity((1, 0, 0)))
