"""SIH ground truth in the virtual camera, over real UDP: pymavlink-encoded HIL_STATE_QUATERNION
(truth ports) and GLOBAL_POSITION_INT / ATTITUDE_QUATERNION (GCS link) in, bearings and the
--record CSV out."""

import asyncio
import csv
import json
import os
import random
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
from offboard.bearings.sih_truth import other_v2_frame
from offboard.bearings.virtual_camera import GeoReference, SampleRecorder, SitlVirtualCamera, port_ranges
from offboard.formation_file import load_formation
from offboard.ports import udp_port_free
from conftest import full_frame

REF = GeoReference(47.397742, 8.545594, 488.0)


def free_block(n: int) -> int:
    """A base port with ``n`` consecutive free UDP ports on 127.0.0.1."""
    for _ in range(200):
        base = random.randrange(20000, 60000)
        if all(udp_port_free(base + i) for i in range(n)):
            return base
    raise RuntimeError("no free port block")


@pytest.fixture(scope="module")
def square():
    """Truth and a deliberately different estimate (metres off, other attitudes)."""
    f = load_formation("configs/drones/px4-sitl/square.yaml").to_frame("ned")
    p = 5.0 * f.nominal_positions + np.array([10.0, -5.0, 0.0])  # 20 m square, 25 m up
    q = att.from_euler(np.array([0.1, -0.1, 0.05, 0.0]), np.array([0.0, 0.1, -0.05, 0.1]),
                       np.array([0.5, 2.0, -1.0, 3.0]))
    rng = np.random.default_rng(1)
    p_est = p + rng.uniform(-4.0, 4.0, p.shape)
    q_est = att.from_euler(np.zeros(4), np.zeros(4), np.array([-1.0, 0.0, 1.5, -2.5]))
    return f, p, q, p_est, q_est


class Sender:
    """Vehicles speaking real MAVLink 2 from ephemeral sockets: GCS link and SIH display link."""

    def __init__(self, sysids):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mavs = {s: mavlink2.MAVLink(None, srcSystem=s, srcComponent=1) for s in sysids}

    def raw(self, data, port):
        self.sock.sendto(data, ("127.0.0.1", port))

    def estimate(self, s, port, p, q, v=(0.0, 0.0, 0.0)):
        m = self.mavs[s]
        lat, lon, alt = REF.to_geodetic(p)
        self.raw(m.global_position_int_encode(1000, round(float(lat) * 1e7), round(float(lon) * 1e7),
                                              round(float(alt) * 1e3), 0, *(round(x * 100) for x in v), 0).pack(m), port)
        self.raw(m.attitude_quaternion_encode(1000, *q, 0, 0, 0).pack(m), port)

    def truth_msg(self, s, p, q, v=(0.0, 0.0, 0.0)):
        lat, lon, alt = REF.to_geodetic(p)
        return self.mavs[s].hil_state_quaternion_encode(
            0, [float(x) for x in q], 0, 0, 0, round(float(lat) * 1e7), round(float(lon) * 1e7),
            round(float(alt) * 1e3), *(round(x * 100) for x in v), 0, 0, 0, 0, 0)

    def truth(self, s, port, p, q, v=(0.0, 0.0, 0.0)):
        self.raw(self.truth_msg(s, p, q, v).pack(self.mavs[s]), port)

    def close(self):
        self.sock.close()


def ned_of(frame_ms, q_obs):
    return {m.neighbour: att.rotate(q_obs, m.vector) if m.frame == "frd" else m.vector for m in frame_ms}


def assert_geometry(f, p, q, frame_ms, tol):
    i = f.index(frame_ms[0].observer)
    for j_id, g in ned_of(frame_ms, q[i]).items():
        e = p[f.index(j_id)] - p[i]
        np.testing.assert_allclose(g, e / np.linalg.norm(e), atol=tol)


def max_angle(f, p, q, frame_ms):
    i = f.index(frame_ms[0].observer)
    out = 0.0
    for j_id, g in ned_of(frame_ms, q[i]).items():
        e = p[f.index(j_id)] - p[i]
        out = max(out, float(np.arccos(np.clip(g @ e / np.linalg.norm(e), -1, 1))))
    return out


async def wait_for(cond, timeout=2.0):
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise TimeoutError
        await asyncio.sleep(0.01)


async def test_truth_mode_bearings_follow_truth_not_estimate(port_plan, square):
    f, p, q, p_est, q_est = square
    base = free_block(f.n)
    cam = SitlVirtualCamera(f, CameraParams(noise_deg=0.0, frame="frd", rate_hz=50), gcs_host="127.0.0.1",
                            port_offset=port_plan.offset, positions="truth", truth_port=base, rng=0)
    tx = Sender(range(1, f.n + 1))
    srcs = [UdpBearingSource("127.0.0.1", port_plan.camera(k), observer_id=a) for k, a in enumerate(f.ids)]
    async with cam:
        for s in srcs:
            await s.start()
        for k in range(f.n):  # the estimate arrives first: it sets the one shared reference
            tx.estimate(k + 1, port_plan.gcs(), p_est[k], q_est[k])
        await wait_for(lambda: cam.stats["positions"] == f.n)
        assert cam.frames_at(time.time()) == []  # no truth yet: no bearings, although estimates exist
        for k in range(f.n):
            tx.truth(k + 1, base + k, p[k], q[k])
        frames = [await full_frame(s, len(f.neighbours(a))) for s, a in zip(srcs, f.ids)]
        for s in srcs:
            await s.close()
    tx.close()
    for fr in frames:
        assert_geometry(f, p, q, fr, tol=2e-3)  # truth positions and truth attitude
        assert max_angle(f, p_est, q_est, fr) > 0.1  # not the estimate's geometry
    ref = cam.reference  # the first estimate, for both conversions
    np.testing.assert_allclose(REF.to_ned(ref.lat_deg, ref.lon_deg, ref.alt_m), p_est[0], atol=0.01)
    assert cam.stats["truth_samples"] == f.n and cam.stats["truth_bad_data"] == 0
    assert cam.stats["truth_other_sysid"] == 0
    np.testing.assert_allclose(cam.offsets(cam.truth.table.t.max()), np.linalg.norm(p_est - p, axis=1), atol=0.02)


async def test_estimate_mode_records_both_sources(port_plan, square, tmp_path):
    f, p, q, p_est, q_est = square
    sysids = [9, 10, 11, 12]  # as with SIH_FIRST=8: the truth port follows the sysid
    base = free_block(12)
    path = tmp_path / "x.csv"
    rec = SampleRecorder(str(path))
    cam = SitlVirtualCamera(f, CameraParams(noise_deg=0.0, frame="ned"), gcs_host="127.0.0.1",
                            gcs_port=port_plan.gcs(), send=False, reference=REF, positions="estimate",
                            sysid_map=dict(zip(sysids, f.ids)), truth_port=base, recorder=rec)
    assert cam.truth.ports == [base + s - 1 for s in sysids]
    v = np.array([[1.0, -2.0, 0.5], [0.0, 0.0, 0.0], [-0.3, 0.2, 0.1], [2.5, 0.0, -1.0]])
    tx = Sender(sysids)
    t0 = time.time()
    async with cam:
        assert json.loads((tmp_path / "x.csv.json").read_text())["reference_from"] == "--ref"
        for k, s in enumerate(sysids):
            tx.estimate(s, port_plan.gcs(), p_est[k], q_est[k], v[k] + 0.1)
            tx.truth(s, base + s - 1, p[k], q[k], v[k])
            tx.truth(s, base + s - 1, p[k], q[k], v[k])
        await wait_for(lambda: cam.stats["positions"] == 4 and cam.stats["truth_samples"] == 8)
        frames = cam.frames_at(time.time())
    rec.close()
    t1 = time.time()
    tx.close()
    for fr in frames:  # estimate mode: bearings from the estimate, although truth arrived
        assert_geometry(f, p_est, q_est, fr.measurements(0.0), tol=2e-3)
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(SampleRecorder.COLUMNS)
    assert rec.counts == {"estimate": 4, "truth": 8} and len(rows) == 12
    for r in rows:
        k = sysids.index(int(r["sysid"]))
        assert int(r["agent"]) == f.ids[k] and t0 <= float(r["t"]) <= t1
        want_p, want_v = (p, v) if r["source"] == "truth" else (p_est, v + 0.1)
        np.testing.assert_allclose([float(r[c]) for c in "ned"], want_p[k], atol=0.01)
        np.testing.assert_allclose([float(r[c]) for c in ("vn", "ve", "vd")], want_v[k], atol=1e-9)
    side = json.loads((tmp_path / "x.csv.json").read_text())
    assert side["reference"] == {"lat_deg": REF.lat_deg, "lon_deg": REF.lon_deg, "alt_m": REF.alt_m}
    assert side["positions"] == "estimate" and side["truth"]["ports"]["9"] == base + 8


async def test_garbage_on_truth_port_is_counted_and_survived(port_plan, square):
    f, p, q, _, _ = square
    base = free_block(f.n)
    cam = SitlVirtualCamera(f, CameraParams(frame="ned"), gcs_host="127.0.0.1", gcs_port=port_plan.gcs(),
                            send=False, reference=REF, positions="truth", truth_port=base)
    tx = Sender([1, 2, 77])
    good = tx.truth_msg(1, p[0], q[0]).pack(tx.mavs[1])
    async with cam:
        tx.raw(os.urandom(300), base)
        tx.raw(b"\xfd" + os.urandom(40), base)
        tx.raw(good[:-5], base)  # truncated frame
        tx.raw(good[:-1] + bytes([good[-1] ^ 0xFF]), base)  # bad CRC
        tx.raw(b"", base)
        tx.raw(tx.mavs[1].heartbeat_encode(2, 12, 0, 0, 3).pack(tx.mavs[1]), base)  # other message: skipped
        bad_q = tx.truth_msg(1, p[0], [float("nan"), 0, 0, 0])
        tx.raw(bad_q.pack(tx.mavs[1]), base)
        far = tx.mavs[1].hil_state_quaternion_encode(0, [1, 0, 0, 0], 0, 0, 0, 950000000, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        tx.raw(far.pack(tx.mavs[1]), base)  # latitude 95 deg
        tx.raw(tx.truth_msg(77, p[1], q[1]).pack(tx.mavs[77]), base + 1)  # header sysid 77 on vehicle 2's port
        tx.raw(good, base)
        await wait_for(lambda: cam.stats["truth_samples"] == 2)
        s = cam.stats
        # random bytes may also pass as MAVLink 2 frames of unknown ids (no CRC known): skipped
        assert s["truth_datagrams"] == 10 and s["truth_bad_state"] == 2 and s["truth_skipped"] >= 1
        assert s["truth_bad_data"] >= 4 and s["truth_other_sysid"] == 1
        pos, qq, present = cam.state_at(time.time())
        assert present.tolist() == [True, True, False, False]  # keyed by the port it arrived on
        np.testing.assert_allclose(pos[:2], p[:2], atol=0.01)
        np.testing.assert_allclose(np.abs(np.sum(qq[:2] * q[:2], axis=1)), 1.0, atol=1e-6)
        assert np.all(np.isfinite(cam.truth.table.q))
        tx.truth(1, base, p[0], q[0])  # still alive after all that
        await wait_for(lambda: cam.stats["truth_samples"] == 3)
    tx.close()


async def test_silent_truth_ports_are_named(port_plan, square):
    f, p, q, _, _ = square
    base = free_block(f.n)
    cam = SitlVirtualCamera(f, CameraParams(frame="ned"), gcs_host="127.0.0.1", gcs_port=port_plan.gcs(),
                            send=False, positions="truth", truth_port=base)
    tx = Sender([1, 2, 3, 4])
    async with cam:
        now = time.time()
        assert cam.truth_problem(now) is None  # less than 5 s after start
        problem = cam.truth_problem(now + 6.0)
        assert f"4/4 vehicles (agents 1, 2, 3, 4) on 127.0.0.1:{base}-{base + 3}, no bearings" in problem
        tx.truth(3, base + 2, p[2], q[2])
        await wait_for(lambda: cam.stats["truth_samples"] == 1)
        assert f"3/4 vehicles (agents 1, 2, 4) on 127.0.0.1:{base}-{base + 1},{base + 3}" in cam.truth_problem(now + 6.0)
        for k in (0, 1, 3):
            tx.truth(k + 1, base + k, p[k], q[k])
        await wait_for(lambda: cam.stats["truth_samples"] == 4)
        assert cam.truth_problem(now + 6.0) is None and cam.seen_truth() == 4
    tx.close()


def test_cli_truth_default_record_and_totals(port_plan, square, tmp_path):
    f, p, q, p_est, q_est = square
    base = free_block(f.n + 8)
    path = tmp_path / "run.csv"
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port_plan.camera(1)))  # agent 2's bearing port
    rx.settimeout(3.0)
    sysmap = ",".join(f"{k + 9}:{a}" for k, a in enumerate(f.ids))
    proc = subprocess.Popen([sys.executable, "-m", "offboard.cli", "camera", "--formation",
                             "configs/drones/px4-sitl/square.yaml", "--port-offset", str(port_plan.offset),
                             "--gcs-host", "127.0.0.1", "--noise-deg", "0", "--frame", "ned", "--rate", "40",
                             "--sysid-map", sysmap, "--truth-port", str(base), "--record", str(path),
                             "--stats-every", "0"], stderr=subprocess.PIPE, text=True)
    tx = Sender(range(9, 9 + f.n))
    try:
        line = proc.stderr.readline()
        assert f"truth on 127.0.0.1:{base + 8}-{base + 11}" in line and "bearings from truth" in line
        want = len(f.neighbours(2))
        for _ in range(40):
            for k in range(f.n):
                tx.estimate(k + 9, port_plan.gcs(), p_est[k], q_est[k])
                tx.truth(k + 9, base + k + 8, p[k], q[k])
            ms = decode(rx.recv(65536))
            if len(ms) == want:
                break
        assert len(ms) == want and all(m.observer == 2 for m in ms)
        assert_geometry(f, p, q, ms, tol=2e-3)
        time.sleep(1.2)  # rows reach the file within a second, before the camera stops
        with open(path) as fh:
            live = list(csv.DictReader(fh))
        assert {r["source"] for r in live} == {"estimate", "truth"}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        err = proc.stderr.read()
    finally:
        tx.close()
        rx.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    n_est = sum(r["source"] == "estimate" for r in rows)
    assert f"recorded {len(rows)} rows (estimate {n_est}, truth {len(rows) - n_est})" in err
    assert {(int(r["sysid"]), int(r["agent"])) for r in rows} == {(k + 9, a) for k, a in enumerate(f.ids)}
    side = json.loads((tmp_path / "run.csv.json").read_text())
    first = rows[0]
    ref = GeoReference(side["reference"]["lat_deg"], side["reference"]["lon_deg"], side["reference"]["alt_m"])
    src = p_est if first["source"] == "estimate" else p
    k0 = int(first["sysid"]) - 9
    assert side["reference_from"] == f"first {first['source']}"
    np.testing.assert_allclose(ref.to_ned(*REF.to_geodetic(src[k0])), 0.0, atol=0.01)  # origin: first sample
    for r in rows[:40]:  # every row about that one reference
        k = int(r["sysid"]) - 9
        want = (p if r["source"] == "truth" else p_est)[k] - src[k0]
        np.testing.assert_allclose([float(r[c]) for c in "ned"], want, atol=0.02)


def test_pure_helpers():
    m = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = m.heartbeat_encode(2, 12, 0, 0, 3).pack(m)
    hil = m.hil_state_quaternion_encode(0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(m)
    assert other_v2_frame(hb, 115) and not other_v2_frame(hil, 115)
    assert not other_v2_frame(hb + hb, 115) and not other_v2_frame(b"\xfd\x00", 115)
    assert port_ranges([19419, 19418, 19420, 19430]) == "19418-19420,19430"


def test_cli_reports_a_busy_truth_port(port_plan):
    base = free_block(4)
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", base + 2))
    try:
        out = subprocess.run([sys.executable, "-m", "offboard.cli", "camera", "--formation",
                              "configs/drones/px4-sitl/square.yaml", "--gcs-host", "127.0.0.1",
                              "--port-offset", str(port_plan.offset), "--truth-port", str(base)],
                             capture_output=True, text=True, timeout=20)
    finally:
        busy.close()
    assert out.returncode == 1 and len(out.stderr.splitlines()) == 1
    assert f"cannot bind UDP 127.0.0.1:{base + 2} (truth, SIH display link)" in out.stderr
