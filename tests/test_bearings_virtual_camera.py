"""SitlVirtualCamera over real UDP: pymavlink-encoded GCS telemetry in, wire-format bearings out."""

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from offboard.bearings import UdpBearingSource, decode
from offboard.core import rotation as att
from offboard.core.camera_model import CameraParams
from offboard.bearings.virtual_camera import GeoReference, SitlVirtualCamera
from offboard.formation_file import load_formation
from conftest import full_frame

REF = GeoReference(47.397742, 8.545594, 488.0)


@pytest.fixture(scope="module")
def cube():
    f = load_formation("configs/formations/cube.yaml").to_frame("ned")
    p = 10.0 * f.nominal_positions + np.array([30.0, -20.0, -15.0])  # 40 m cube: degE7 rounding < 1e-3 rad
    q = att.from_euler(np.linspace(-0.2, 0.2, f.n), np.linspace(0.1, -0.1, f.n), np.linspace(-3.0, 3.0, f.n))
    return f, p, q


class Vehicles:
    """One UDP socket per vehicle, bound like PX4's GCS link (18570+k), speaking real MAVLink 2."""

    def __init__(self, plan, n):
        self.plan, self.n = plan, n
        self.socks, self.mavs = [], []
        for k in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", plan.vehicle_gcs(k)))
            self.socks.append(s)
            self.mavs.append(mavlink2.MAVLink(None, srcSystem=k + 1, srcComponent=1))

    def send(self, k, msg):
        self.socks[k].sendto(msg.pack(self.mavs[k]), ("127.0.0.1", self.plan.gcs()))

    def telemetry(self, p, q, vel=None, euler_for=()):
        for k in range(self.n):
            lat, lon, alt = REF.to_geodetic(p[k])
            v = np.zeros(3) if vel is None else vel[k]
            m = self.mavs[k]
            self.send(k, m.global_position_int_encode(1000, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)),
                                                      int(round(float(alt) * 1e3)), int(round(-p[k, 2] * 1e3)),
                                                      *(int(round(x * 100)) for x in v), 0))
            if k in euler_for:
                r, pi, y = att.to_euler(q[k])
                self.send(k, m.attitude_encode(1000, r, pi, y, 0, 0, 0))
            else:
                self.send(k, m.attitude_quaternion_encode(1000, *q[k], 0, 0, 0))

    def close(self):
        for s in self.socks:
            s.close()


def assert_true_geometry(f, p, q, frame_ms, tol=1e-3):
    for m in frame_ms:
        i, j = f.index(m.observer), f.index(m.neighbour)
        e = p[j] - p[i]
        g_ned = att.rotate(q[i], m.vector) if m.frame == "frd" else m.vector
        np.testing.assert_allclose(g_ned, e / np.linalg.norm(e), atol=tol)


async def test_virtual_camera_sends_true_bearings_to_every_vehicle(port_plan, cube):
    f, p, q = cube
    veh = Vehicles(port_plan, f.n)
    cam = SitlVirtualCamera(f, CameraParams(noise_deg=0.0, frame="frd", rate_hz=50), gcs_host="127.0.0.1",
                            port_offset=port_plan.offset, rng=0)
    srcs = [UdpBearingSource("127.0.0.1", port_plan.camera(k), observer_id=a) for k, a in enumerate(f.ids)]
    async with cam:
        for s in srcs:
            await s.start()
        t0 = time.time()
        veh.telemetry(p, q, euler_for=(3,))  # vehicle 4 sends ATTITUDE (Euler) instead of the quaternion
        frames = [await full_frame(s, len(f.neighbours(a))) for s, a in zip(srcs, f.ids)]
        t1 = time.time()
        for s in srcs:
            await s.close()
    veh.close()
    for a, fr in zip(f.ids, frames):
        assert {m.neighbour for m in fr} == set(f.neighbours(a))
        assert all(m.frame == "frd" and t0 <= m.timestamp <= t1 and m.problem() is None for m in fr)
        assert_true_geometry(f, p, q, fr)
    assert cam.stats["positions"] == f.n and cam.stats["attitudes"] == f.n
    assert cam.stats["bad_data"] == 0 and cam.stats["unknown_sysid"] == 0
    assert cam.reference is not None  # taken from the first position received


async def test_in_process_observer_extrapolation_and_bad_input(port_plan, cube):
    f, p, q = cube
    veh = Vehicles(port_plan, f.n)
    cam = SitlVirtualCamera(f, CameraParams(noise_deg=0.0, frame="ned", rate_hz=50), gcs_host="127.0.0.1",
                            gcs_port=port_plan.gcs(), send=False, reference=REF, observer=f.ids[0])
    async with cam:
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        junk.sendto(os.urandom(300), ("127.0.0.1", port_plan.gcs()))
        stranger = mavlink2.MAVLink(None, srcSystem=77, srcComponent=1)
        junk.sendto(stranger.heartbeat_encode(2, 12, 0, 0, 3).pack(stranger), ("127.0.0.1", port_plan.gcs()))
        vel = np.zeros((f.n, 3))
        vel[1] = [2.0, -1.0, 0.5]
        veh.telemetry(p, q, vel)
        veh.send(0, veh.mavs[0].attitude_quaternion_encode(0, float("nan"), 0, 0, 0, 0, 0, 0))
        frame = await full_frame(cam, len(f.neighbours(f.ids[0])))
        assert_true_geometry(f, p, q, frame, tol=1e-2)
        assert cam.stats["bad_data"] >= 1 and cam.stats["unknown_sysid"] == 1
        assert cam.stats["bad_attitude"] == 1 and np.all(np.isfinite(cam._q))
        # positions are extrapolated to the exposure time with the reported velocity
        t_rx = cam._t_pos[1]
        pos, _, present = cam.state_at(t_rx + 0.25)
        assert present.all()
        np.testing.assert_allclose(pos[1], p[1] + 0.25 * vel[1], atol=0.02)
        np.testing.assert_allclose(pos[0], p[0], atol=0.02)
        # a vehicle whose telemetry is older than max_telemetry_age_s drops out of every frame
        pos, _, present = cam.state_at(t_rx + 5.0)
        assert not present.any() and cam.frames_at(t_rx + 5.0) == []
        junk.close()
    veh.close()
    assert [x async for x in cam] == []  # iteration ends after close


async def test_fov_and_missing_attitude_exclude_observers(port_plan, cube):
    f, p, q = cube
    veh = Vehicles(port_plan, f.n)
    cam = SitlVirtualCamera(f, CameraParams(noise_deg=0.0, fov_half_angle_deg=45.0, frame="frd"),
                            gcs_host="127.0.0.1", gcs_port=port_plan.gcs(), send=False, reference=REF)
    async with cam:
        for k in range(f.n):  # positions only: no attitude yet
            lat, lon, alt = REF.to_geodetic(p[k])
            veh.send(k, veh.mavs[k].global_position_int_encode(0, int(lat * 1e7), int(lon * 1e7), int(alt * 1e3), 0, 0, 0, 0, 0))
        for _ in range(200):
            if cam.stats["positions"] == f.n:
                break
            await asyncio.sleep(0.01)
        assert cam.frames_at(time.time()) == []  # a body-frame camera needs the observer's attitude
        veh.telemetry(p, q)
        for _ in range(200):
            if cam.stats["attitudes"] == f.n:
                break
            await asyncio.sleep(0.01)
        frames = cam.frames_at(time.time())
    veh.close()
    assert len(frames) == f.n
    for fr in frames:
        np.testing.assert_array_less(np.cos(np.radians(45.0)) - 1e-9, fr.vectors[:, 0])  # inside the cone
    n_seen = sum(len(fr.ids) for fr in frames)
    assert 0 < n_seen < 2 * f.m


async def test_requests_message_intervals_on_first_heartbeat(port_plan, cube):
    f, p, q = cube
    veh = Vehicles(port_plan, 2)
    cam = SitlVirtualCamera(f, CameraParams(frame="ned"), gcs_host="127.0.0.1", gcs_port=port_plan.gcs(),
                            send=False, request_rate_hz=50.0)
    async with cam:
        veh.send(1, veh.mavs[1].heartbeat_encode(2, 12, 29, 0, 3))
        loop = asyncio.get_running_loop()
        veh.socks[1].setblocking(False)
        parser = mavlink2.MAVLink(None)
        got = []
        while len(got) < 2:
            data = await asyncio.wait_for(loop.sock_recv(veh.socks[1], 2048), 2.0)
            got += parser.parse_buffer(data) or []
    veh.close()
    assert [m.get_type() for m in got] == ["COMMAND_LONG", "COMMAND_LONG"]
    assert all(m.command == 511 and m.target_system == 2 and m.param2 == 20000 for m in got)
    assert sorted(m.param1 for m in got) == [31, 33]  # ATTITUDE_QUATERNION, GLOBAL_POSITION_INT


def test_geo_reference_round_trip_and_scale():
    ned = np.array([[100.0, -250.0, -30.0], [0.0, 0.0, 0.0]])
    lat, lon, alt = REF.to_geodetic(ned)
    np.testing.assert_allclose(REF.to_ned(lat, lon, alt), ned, atol=1e-9)
    # one arc-minute of latitude is close to one nautical mile
    assert REF.to_ned(REF.lat_deg + 1 / 60, REF.lon_deg, REF.alt_m)[0] == pytest.approx(1853.0, abs=3.0)


def test_cli_camera_serves_bearings_and_stops_on_sigterm(port_plan):
    f = load_formation("configs/formations/pentagon.yaml")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port_plan.camera(2)))  # agent 3's bearing port
    rx.settimeout(5.0)
    proc = subprocess.Popen([sys.executable, "-m", "offboard.cli", "camera", "--formation",
                             "configs/formations/pentagon.yaml", "--port-offset", str(port_plan.offset),
                             "--gcs-host", "127.0.0.1", "--noise-deg", "0", "--frame", "ned", "--rate", "40",
                             "--stats-every", "0", "--positions", "estimate"], stderr=subprocess.PIPE, text=True)
    try:
        assert "listening on 127.0.0.1:%d" % port_plan.gcs() in proc.stderr.readline()
        veh = Vehicles(port_plan, f.n)
        p = np.column_stack([f.target()[:, [1, 0]] * 5.0, np.full(f.n, -10.0)])  # ENU xy -> NED, 5x scale
        q = np.tile(att.IDENTITY, (f.n, 1))
        want = len(f.neighbours(3))
        for _ in range(50):
            veh.telemetry(p, q)
            ms = decode(rx.recv(65536))
            if len(ms) == want:
                break
        veh.close()
        assert len(ms) == want and all(m.observer == 3 and m.frame == "ned" for m in ms)
        assert_true_geometry(f, p, q, ms)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        assert "stopped" in proc.stderr.read()
    finally:
        rx.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_cli_reports_a_busy_gcs_port(port_plan):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", port_plan.gcs()))
    try:
        out = subprocess.run([sys.executable, "-m", "offboard.cli", "camera", "--formation",
                              "configs/formations/cube.yaml", "--gcs-host", "127.0.0.1", "--gcs-port",
                              str(port_plan.gcs())], capture_output=True, text=True, timeout=20)
    finally:
        busy.close()
    assert out.returncode == 1
    assert f"cannot bind UDP 127.0.0.1:{port_plan.gcs()}" in out.stderr and len(out.stderr.splitlines()) == 1


async def test_virtual_camera_on_the_sim_bridge_gcs_link(port_plan):
    """Against the built-in simulator's GCS links (sysid k+1, real MAVLink over UDP)."""
    from sim_bridge.server import SimBridge

    f = load_formation("configs/formations/cube.yaml").to_frame("ned")
    async with SimBridge(f, port_plan=port_plan, estimate_error=False, delay=False, camera=False) as sim:
        cam = SitlVirtualCamera(f, CameraParams(noise_deg=0.0, frame="frd", rate_hz=30), gcs_host="127.0.0.1",
                                port_offset=port_plan.offset, send=False, observer=f.ids[0], request_rate_hz=30.0)
        async with cam:
            frame = await full_frame(cam, len(f.neighbours(f.ids[0])), timeout=8.0)
            p = np.array(sim.fleet.pos, float)
            q = sim.fleet.attitude()[0]
    # the simulator streams no attitude on its GCS link by default: a frame proves the requests worked
    assert cam.stats["interval_requests"] >= 2 and cam.stats["interval_acks"] >= 2
    assert cam.stats["bad_data"] == 0
    # the vehicles stand still: the camera's bearings are the simulator's true geometry
    assert_true_geometry(f, p, q, frame, tol=3e-3)


@pytest.mark.parametrize("extra, message", [
    (["--sysid-map", "1-3"], "--sysid-map: expected SYSID:AGENT"),
    (["--sysid-map", "1:99"], "sysid 1 -> agent 99: not an agent"),
    (["--ref", "47.3,8.5"], "--ref: expected LAT,LON,ALT"),
    (["--dropout", "2"], "camera.dropout: must be in [0, 1]"),
    (["--fov-deg", "0"], "camera.fov_half_angle_deg"),
])
def test_cli_argument_errors_are_one_line(extra, message, capsys):
    import argparse

    from offboard.bearings import virtual_camera

    parser = argparse.ArgumentParser()
    virtual_camera.add_arguments(parser)
    args = parser.parse_args(["--formation", "configs/formations/cube.yaml", *extra])
    assert virtual_camera.run(args) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
