"""The simulator's SIH display link: HIL_STATE_QUATERNION of the truth at 25 Hz to 19410+k+offset,
decoded by pymavlink; and `offboard camera --positions truth` flying on it."""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from offboard.bearings import decode
from offboard.core.geodesy import GeoReference
from offboard.core.ports import PortPlan
from offboard.formation_file import load_formation
from offboard.ports import find_free_offset
from sim_bridge.server import SimBridge
from sim_bridge.world_config import WorldConfig
from sim_bridge.world_loader import load_world

ROOT = Path(__file__).resolve().parents[1]
TRIANGLE = """name: tri
frame: ned
agents: [1, 2, 3]
leaders: [1, 2]
edges: [[1, 2], [2, 3], [1, 3]]
nominal_positions: {1: [4, 0, -5], 2: [4, 4, -5], 3: [0, 2, -5]}
"""


def _formation(tmp_path):
    p = tmp_path / "tri.yaml"
    p.write_text(TRIANGLE)
    return p, load_formation(p)


def _drain(sock) -> list[tuple[float, bytes, tuple]]:
    out = []
    while True:
        try:
            data, addr = sock.recvfrom(4096)
        except BlockingIOError:
            return out
        out.append((time.monotonic(), data, addr))


async def test_truth_link_sends_the_truth_at_25_hz(tmp_path, caplog):
    _, f = _formation(tmp_path)
    plan = PortPlan(find_free_offset(f.n))
    world = WorldConfig.default(f, airborne=True, altitude_m=5.0)
    socks = []
    for k in range(2):  # vehicle 2's truth port has no listener: ICMP errors, counted
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", plan.truth(k)))
        s.setblocking(False)
        socks.append(s)
    caplog.set_level(logging.WARNING)
    try:
        async with SimBridge(f, world, plan, estimate_error=True, camera=False) as sim:
            sent_states = {}  # (k, seq) -> (truth pos, truth vel, estimate pos, q) at send time
            orig = sim.truth_link.send

            def spy(t, snap, counters):
                seq = sim.truth_link.seq.copy()
                q, _ = sim.fleet.attitude()
                est = sim.fleet.pos + sim.parts.estimator.bias()[0]
                for k in range(sim.n):
                    sent_states[(k, int(seq[k]))] = (sim.fleet.pos[k].copy(), sim.fleet.vel[k].copy(), est[k].copy(),
                                                     np.asarray(q[k], float).copy())
                orig(t, snap, counters)

            sim.truth_link.send = spy
            await sim.wait_sim(0.5)
            for s in socks:
                _drain(s)
            got = [[] for _ in socks]
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                await asyncio.sleep(0.02)
                for k, s in enumerate(socks):
                    got[k] += _drain(s)
            errors = sim.counters[2]["truth_send_errors"]
            origin = GeoReference(*world.origin)
    finally:
        for s in socks:
            s.close()
    assert errors > 10, "sends to a closed port are refused (ICMP) and counted"
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    for k, rows in enumerate(got):
        rate = (len(rows) - 1) / (rows[-1][0] - rows[0][0])
        assert 20.0 <= rate <= 30.0, f"vehicle {k}: {rate:.1f} Hz"
        assert len({addr for _, _, addr in rows}) == 1  # one socket of its own per vehicle
        parser = mavlink2.MAVLink(None)
        d_truth, d_est = [], []
        for _, data, _ in rows:
            (msg,) = parser.parse_buffer(data)  # one frame per datagram
            assert msg.get_type() == "HIL_STATE_QUATERNION"
            assert (msg.get_srcSystem(), msg.get_srcComponent(), msg.time_usec) == (k + 1, 1, 0)
            pos, vel, est, q = sent_states[(k, msg.get_seq())]
            ned = origin.to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            d_truth.append(np.linalg.norm(ned - pos))
            d_est.append(np.linalg.norm(ned - est))
            np.testing.assert_allclose(np.array([msg.vx, msg.vy, msg.vz]) * 0.01, vel, atol=0.006)
            np.testing.assert_allclose(msg.attitude_quaternion, q, atol=1e-6)
        assert max(d_truth) < 0.01, f"vehicle {k}: truth off by {max(d_truth):.4f} m"
        assert min(d_est) > 0.03, "the estimate is not what is sent"


async def test_offboard_camera_truth_bearings_from_the_simulator(tmp_path):
    fpath, f = _formation(tmp_path)
    plan = PortPlan(find_free_offset(f.n))
    wpath = tmp_path / "world.yaml"  # homes 40 m apart: degE7 rounding < 1e-3 rad
    wpath.write_text("spawn: {positions: [[40, 0], [40, 40], [-20, 50]]}\nestimate: {enabled: true}\n")
    world = load_world(wpath, f)
    np.testing.assert_allclose(world.home_ned, [[40, 0, 0], [40, 40, 0], [-20, 50, 0]])
    socks = []
    for k in range(f.n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", plan.camera(k)))
        s.setblocking(False)
        socks.append(s)
    async with SimBridge(f, world, plan, camera=False) as sim:
        cam = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "offboard.cli", "camera", "--formation", str(fpath), "--port-offset",
            str(plan.offset), "--positions", "truth", "--frame", "ned", "--noise-deg", "0", "--stats-every", "0",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=ROOT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            frames = {}
            t_end = time.monotonic() + 8.0
            while time.monotonic() < t_end and not all(len(frames.get(a, [])) >= 5 for a in f.ids):
                await asyncio.sleep(0.05)
                for s in socks:
                    for _, data, _ in _drain(s):
                        for m in decode(data):
                            frames.setdefault(m.observer, []).append(m)
            pos = sim.fleet.pos.copy()
            est_off = np.linalg.norm(sim.parts.estimator.bias()[0], axis=1)
        finally:
            cam.send_signal(signal.SIGINT)
            out, _ = await asyncio.wait_for(cam.communicate(), 10)
            for s in socks:
                s.close()
    assert all(len(frames.get(a, [])) >= 5 for a in f.ids), out.decode()[-800:]
    assert est_off.min() > 0.05  # the estimate differs: truth bearings are not estimate bearings
    for a, ms in frames.items():
        i = f.index(a)
        for m in ms:
            j = f.index(m.neighbour)
            g = (pos[j] - pos[i]) / np.linalg.norm(pos[j] - pos[i])
            assert m.frame == "ned"
            assert np.linalg.norm(np.asarray(m.vector) - g) < 1e-3, (a, m.neighbour, m.vector, g)


def test_world_yaml_ground_points_in_formation_order(tmp_path):
    import pytest

    from offboard.configfile import ConfigError
    _, f = _formation(tmp_path)
    p = tmp_path / "w.yaml"
    p.write_text("spawn: {positions: [[4, 0], [4, 4, 0], [-2, 5]]}\nparams: {COM_OBL_RC_ACT: 5, MPC_XY_VEL_MAX: 8}\n")
    w = load_world(p, f)
    np.testing.assert_allclose(w.home_ned, [[4, 0, 0], [4, 4, 0], [-2, 5, 0]])
    assert not w.airborne_mask.any() and w.params == (("COM_OBL_RC_ACT", 5.0), ("MPC_XY_VEL_MAX", 8.0))
    sim = SimBridge(f, w, PortPlan(0))  # not started: no sockets
    assert [sim.params[k]["COM_OBL_RC_ACT"] for k in range(3)] == [5, 5, 5]
    assert sim.fleet.limits.mpc_xy_vel_max == 8 and sim.params[1]["MPC_XY_VEL_MAX"] == 8
    for text, where in (("spawn: {positions: [[4, 0], [4, 4]]}", "spawn.positions"),
                        ("spawn: {airborne: true, positions: [[4, 0, -5], [4, 4], [0, 2, -5]]}", "spawn.positions[1]"),
                        ("params: {MAV_SYS_ID: 3}", "params.MAV_SYS_ID"),
                        ("params: {COM_OBL_RC_ACT: 9}", "params.COM_OBL_RC_ACT"),
                        ("params: {NOPE: 1}", "params.NOPE")):
        p.write_text(text + "\n")
        with pytest.raises(ConfigError, match=where.replace("[", r"\[").replace("]", r"\]")):
            load_world(p, f)


async def test_cli_homes_and_truth_port(tmp_path):
    fpath, f = _formation(tmp_path)
    plan = PortPlan(find_free_offset(f.n))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", plan.truth(2)))
    s.settimeout(10)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "offboard.cli", "sim", "--formation", str(fpath), "--homes=-4,0;4,4;-2,5",
        "--port-offset", str(plan.offset), "--no-camera", "--duration", "1.5",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, cwd=ROOT)
    try:
        out, err = await asyncio.wait_for(proc.communicate(), 20)
        data = s.recv(4096)
    finally:
        s.close()
    assert proc.returncode == 0, err.decode()
    assert "truth ->" in out.decode() and str(plan.truth(2)) in out.decode()
    (msg,) = mavlink2.MAVLink(None).parse_buffer(data)
    ned = GeoReference(*WorldConfig.default(f).origin).to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
    np.testing.assert_allclose(ned, [-2, 5, 0], atol=0.01)
    assert msg.get_srcSystem() == 3
