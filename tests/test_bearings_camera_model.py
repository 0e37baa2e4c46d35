"""CameraModel: exact geometry without noise, the stated noise, FOV, range, dropout, frames."""

import numpy as np
import pytest

from offboard import formation as fm
from offboard.core import rotation as att
from offboard.core.camera_model import CameraModel, CameraParams, tangent_basis
from offboard.formation_file import load_formation


@pytest.fixture(scope="module")
def cube():
    f = load_formation("configs/formations/cube.yaml").to_frame("ned")
    return f, f.nominal_positions + np.array([10.0, -3.0, -20.0])


def topology(positions, edges):
    """A formation used only for its ids and edges (the camera needs no uniqueness)."""
    p, e = np.array(positions, float), np.array(edges)
    return fm.Formation("t", (1, 2, 3), (1, 2), e, fm.bearings_from_positions(p, e), "ned", nominal_positions=p)


def true_bearing(f, p, a, b):
    e = p[f.index(b)] - p[f.index(a)]
    return e / np.linalg.norm(e)


def test_zero_noise_gives_true_bearings_for_every_directed_edge(cube):
    f, p = cube
    frames = CameraModel(f, CameraParams(noise_deg=0.0, frame="ned"), 0).measure(p)
    assert [fr.observer for fr in frames] == list(f.ids)
    count = 0
    for fr in frames:
        assert sorted(fr.ids.tolist()) == list(f.neighbours(fr.observer))
        for b, v in zip(fr.ids.tolist(), fr.vectors):
            np.testing.assert_allclose(v, true_bearing(f, p, fr.observer, b), atol=1e-12)
            count += 1
    assert count == 2 * f.m


def test_frd_frame_rotates_into_the_observer_body(cube):
    f, p = cube
    yaw = np.linspace(-3, 3, f.n)
    q = att.from_euler(0.2, -0.1, yaw)
    frames = CameraModel(f, CameraParams(noise_deg=0.0, frame="frd"), 0).measure(p, q)
    for k, fr in enumerate(frames):
        for b, v in zip(fr.ids.tolist(), fr.vectors):
            np.testing.assert_allclose(att.rotate(q[k], v), true_bearing(f, p, fr.observer, b), atol=1e-12)
    with pytest.raises(ValueError, match="q_body_to_ned"):
        CameraModel(f, CameraParams(frame="frd")).measure(p)


def test_noise_is_isotropic_on_the_tangent_plane_with_the_stated_sigma(cube):
    f, p = cube
    sigma_deg = 2.0
    model = CameraModel(f, CameraParams(noise_deg=sigma_deg, frame="ned"), 42)
    g_true, _ = fm.bearings(p, model.edges)
    e1, e2 = tangent_basis(g_true)
    a, b = [], []
    for _ in range(400):
        eb = model.measure_edges(p)
        np.testing.assert_allclose(np.linalg.norm(eb.vectors, axis=1), 1.0, atol=1e-12)
        a.append(np.sum(eb.vectors * e1, axis=1))
        b.append(np.sum(eb.vectors * e2, axis=1))
    a, b = np.concatenate(a), np.concatenate(b)  # 8800 samples per tangent axis
    s = np.radians(sigma_deg)
    assert abs(a.mean()) < 0.05 * s and abs(b.mean()) < 0.05 * s
    assert np.std(a) == pytest.approx(s, rel=0.04) and np.std(b) == pytest.approx(s, rel=0.04)
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.05
    assert model.measure(p)[0].sigma == pytest.approx(s)


def test_field_of_view_keeps_only_bearings_inside_the_cone():
    f = topology([[0, 0, 0], [10, 0, 0], [0, 10, 0]], [[0, 1], [0, 2]])
    p = f.nominal_positions
    q = np.tile(att.IDENTITY, (3, 1))  # everyone faces north
    model = CameraModel(f, CameraParams(noise_deg=0.0, fov_half_angle_deg=60.0, frame="ned"), 0)
    seen = {fr.observer: fr.ids.tolist() for fr in model.measure(p, q)}
    assert seen == {1: [2], 2: [], 3: []}  # 2 is ahead of 1; 3 is 90 deg to the right; 1 is behind 2
    q[0] = att.from_yaw(np.pi / 2)  # 1 turns east: sees 3, no longer 2
    seen = {fr.observer: fr.ids.tolist() for fr in model.measure(p, q)}
    assert seen[1] == [3]
    q[2] = att.from_yaw(-np.pi * 0.75)  # 3 looks south-west: 45 deg from 1 (due west), inside the cone
    assert {fr.observer: fr.ids.tolist() for fr in model.measure(p, q)}[3] == [1]


def test_range_and_absent_agents_and_coincident_agents():
    f = fm.make_formation("tri", [1, 2, 3], [1, 2], [(1, 2), (1, 3), (2, 3)], None, "ned",
                          nominal_positions=[[0, 0, 0], [5, 0, 0], [0, 50, 0]])
    model = CameraModel(f, CameraParams(noise_deg=0.0, range_m=20.0, frame="ned"), 0)
    p = f.nominal_positions.copy()
    seen = {fr.observer: fr.ids.tolist() for fr in model.measure(p)}
    assert seen == {1: [2], 2: [1], 3: []}
    seen = {fr.observer: fr.ids.tolist() for fr in model.measure(p, present=[True, False, True])}
    assert seen == {1: [], 3: []}
    p[1] = p[0]  # two vehicles at one point: no bearing, and never a NaN
    eb = model.measure_edges(p)
    assert np.all(np.isfinite(eb.vectors))
    assert not eb.seen[(eb.edges[:, 0] <= 1) & (eb.edges[:, 1] <= 1)].any()


def test_dropout_removes_the_stated_fraction(cube):
    f, p = cube
    model = CameraModel(f, CameraParams(noise_deg=0.0, dropout=0.3, frame="ned"), 7)
    kept = np.mean([model.measure_edges(p).seen.mean() for _ in range(300)])
    assert kept == pytest.approx(0.7, abs=0.02)
    assert CameraModel(f, CameraParams(dropout=1.0, frame="ned"), 0).measure_edges(p).seen.sum() == 0


def test_bad_params_name_the_field():
    with pytest.raises(ValueError, match="camera.dropout"):
        CameraParams(dropout=1.5)
    with pytest.raises(ValueError, match="camera.fov_half_angle_deg"):
        CameraParams(fov_half_angle_deg=0.0)
    with pytest.raises(ValueError, match="camera.frame"):
        CameraParams(frame="enu")


def test_frame_encodes_to_the_wire_format(cube):
    from offboard.bearings import decode

    f, p = cube
    fr = CameraModel(f, CameraParams(noise_deg=0.3, frame="ned"), 1).measure(p)[2]
    ms = decode(fr.encode(123.5))
    assert [m.neighbour for m in ms] == fr.ids.tolist() and all(m.timestamp == 123.5 for m in ms)
    np.testing.assert_array_equal([m.vector for m in ms], fr.vectors)
    assert [m.problem() for m in fr.measurements(1.0)] == [None] * len(fr.ids)
