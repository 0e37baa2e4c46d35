"""sim_bridge simulated camera: bearings from true positions and attitudes, noise, field of view,
range, dropout, latency and rate, encoded with the real bearing wire format."""

import math

import numpy as np
import pytest

from offboard.core.bearing_wire import decode
from offboard.formation import bearings
from offboard.formation_file import load_formation
from offboard.core.camera_model import perturb
from sim_bridge.camera import Camera, CameraParams
from sim_bridge.dynamics import attitude_matrix, quaternion_to_rotation, rotation_to_quaternion
from offboard.core.layout import lift, shape_ned

T0 = 1_765_678_000.0  # a UNIX time


@pytest.fixture(scope="module")
def cube():
    return load_formation("configs/formations/cube.yaml")


@pytest.fixture(scope="module")
def pentagon():
    return load_formation("configs/formations/pentagon.yaml")


def random_attitudes(n, rng, max_tilt=0.6):
    thrust = np.column_stack([rng.uniform(-max_tilt, max_tilt, (n, 2)) * 9.8, np.full(n, -9.8)])
    return rotation_to_quaternion(attitude_matrix(thrust, rng.uniform(-math.pi, math.pi, n)))


def frames(cam, t):
    return [(k, decode(d)) for k, d in cam.due(t)]


def scene(formation, rng):
    pos = lift(shape_ned(formation), 5.0) + rng.normal(scale=0.3, size=(formation.n, 3))
    return pos, random_attitudes(formation.n, rng)


@pytest.mark.parametrize("frame", ["frd", "ned"])
def test_noise_free_bearings_are_the_true_unit_bearings(cube, frame):
    rng = np.random.default_rng(0)
    cam = Camera(cube, CameraParams(noise_deg=0.0, latency_s=0.0, frame=frame), rng)
    pos, q = scene(cube, rng)
    cam.capture(T0, pos, q)
    out = frames(cam, T0)
    assert sorted(k for k, _ in out) == list(range(cube.n))
    R = quaternion_to_rotation(q)
    for k, ms in out:
        me = cube.ids[k]
        assert sorted(m.neighbour for m in ms) == list(cube.neighbours(me))
        for m in ms:
            assert m.observer == me and m.frame == frame and m.timestamp == T0 and m.sigma == 0.0
            assert m.problem() is None
            j = cube.index(m.neighbour)
            g, _ = bearings(pos, np.array([[k, j]]))
            want = g[0] if frame == "ned" else R[k].T @ g[0]
            np.testing.assert_allclose(m.vector, want, atol=1e-12)
            assert np.linalg.norm(m.vector) == pytest.approx(1.0, abs=1e-12)


def test_two_dimensional_formation_flies_embedded(pentagon):
    rng = np.random.default_rng(1)
    pos = lift(shape_ned(pentagon), 5.0)
    q = np.tile([1.0, 0, 0, 0], (pentagon.n, 1))
    cam = Camera(pentagon, CameraParams(noise_deg=0.0, latency_s=0.0, frame="ned"), rng)
    cam.capture(T0, pos, q)
    g3 = pentagon.embed_3d().to_frame("ned")
    for k, ms in frames(cam, T0):
        for m in ms:
            np.testing.assert_allclose(m.vector, g3.desired_bearing(m.observer, m.neighbour), atol=1e-9)
            assert m.vector[2] == pytest.approx(0.0, abs=1e-12)  # horizontal formation


def test_noise_has_the_configured_tangent_plane_std():
    rng = np.random.default_rng(2)
    g = rng.normal(size=(40000, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    sigma = math.radians(2.0)
    h = perturb(g, sigma, rng)
    np.testing.assert_allclose(np.linalg.norm(h, axis=1), 1.0, atol=1e-12)
    # log map of h at g: tangent vector with angle |w|; its components on a tangent basis
    cos = np.clip(np.sum(g * h, axis=1), -1, 1)
    ang = np.arccos(cos)
    t = h - g * cos[:, None]
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    w = t * ang[:, None]
    a = np.cross(g, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(g, a)
    comp = np.concatenate([np.sum(w * a, axis=1), np.sum(w * b, axis=1)])
    assert comp.std() == pytest.approx(sigma, rel=0.02)
    assert abs(comp.mean()) < 0.02 * sigma
    assert np.sqrt(np.mean(ang ** 2)) == pytest.approx(math.sqrt(2) * sigma, rel=0.02)


def test_camera_noise_matches_config_end_to_end(cube):
    rng = np.random.default_rng(3)
    p = CameraParams(noise_deg=1.0, latency_s=0.0, frame="ned", rate_hz=1000)
    cam = Camera(cube, p, rng)
    pos, q = scene(cube, rng)
    errs = []
    for i in range(300):
        cam.capture(T0 + i * 1e-3, pos, q)
    for k, ms in frames(cam, T0 + 1):
        for m in ms:
            g, _ = bearings(pos, np.array([[k, cube.index(m.neighbour)]]))
            errs.append(math.acos(min(1.0, float(m.vector @ g[0]))))
            assert m.sigma == pytest.approx(math.radians(1.0))
    rms = np.sqrt(np.mean(np.square(errs)))
    assert rms == pytest.approx(math.sqrt(2) * math.radians(1.0), rel=0.05)


def test_field_of_view_range_and_dropout_drop_the_right_bearings(cube):
    rng = np.random.default_rng(4)
    pos, q = scene(cube, rng)
    base = Camera(cube, CameraParams(noise_deg=0.0, latency_s=0.0), rng)
    g_frd, _ = base.measure(pos, q)
    _, dist = bearings(pos, base.edges)
    fov = 60.0
    in_fov = g_frd[:, 0] >= math.cos(math.radians(fov))
    in_range = dist <= 5.0
    assert 0 < in_fov.sum() < len(in_fov) and 0 < in_range.sum() < len(in_range)  # both cut something
    cam = Camera(cube, CameraParams(noise_deg=0.0, latency_s=0.0, fov_half_angle_deg=fov, range_m=5.0), rng)
    cam.capture(T0, pos, q)
    got = {(cube.ids[k], m.neighbour) for k, ms in frames(cam, T0) for m in ms}
    want = {(cube.ids[i], cube.ids[j]) for (i, j), ok in zip(base.edges, in_fov & in_range) if ok}
    assert got == want
    # dropout: independent per bearing
    drop = Camera(cube, CameraParams(noise_deg=0.0, latency_s=0.0, dropout=0.3, rate_hz=1000), rng)
    for i in range(400):
        drop.capture(T0 + i * 1e-3, pos, q)
    out = frames(drop, T0 + 1)
    assert len(out) == 400 * cube.n  # every frame is sent, empty or not
    kept = sum(len(ms) for _, ms in out) / (400 * len(base.edges))
    assert kept == pytest.approx(0.7, abs=0.02)


def test_latency_and_rate(cube):
    rng = np.random.default_rng(5)
    cam = Camera(cube, CameraParams(rate_hz=30.0, latency_s=0.1), rng)
    pos, q = scene(cube, rng)
    released = []
    t = T0
    for i in range(250):  # 1 s at the physics rate
        t = T0 + i / 250
        cam.capture(t, pos, q)
        for k, d in cam.due(t):
            released.append((t, decode(d)[0].timestamp if decode(d) else None, k))
    assert cam.frames_captured == 30
    lags = [r - ts for r, ts, _ in released]
    assert min(lags) >= 0.1 - 1e-6 and max(lags) < 0.1 + 1 / 250 + 1e-6
    exposures = sorted({ts for _, ts, _ in released})
    np.testing.assert_allclose(np.diff(exposures), 1 / 30, atol=1 / 250 + 1e-6)
    fresh = Camera(cube, CameraParams(latency_s=0.1), rng)
    fresh.capture(T0, pos, q)
    assert fresh.due(T0 + 0.099) == [] and fresh.pending() == cube.n
    assert len(fresh.due(T0 + 0.1)) == cube.n and fresh.pending() == 0


def test_disabled_camera_sends_nothing(cube):
    cam = Camera(cube, CameraParams(enabled=False))
    pos, q = scene(cube, np.random.default_rng(6))
    cam.capture(T0, pos, q)
    assert cam.due(T0 + 10) == []


@pytest.mark.parametrize("bad, field", [(dict(rate_hz=0), "rate_hz"), (dict(noise_deg=-1), "noise_deg"),
                                        (dict(dropout=1.5), "dropout"), (dict(frame="enu"), "frame"),
                                        (dict(fov_half_angle_deg=0), "fov_half_angle_deg")])
def test_bad_camera_params_are_named(bad, field):
    with pytest.raises(ValueError, match=f"CameraParams.{field}"):
        CameraParams(**bad)
