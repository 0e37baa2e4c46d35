"""Formation geometry: bearings, Laplacian, rigidity matrix, uniqueness and the target solve."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from offboard.formation import (
    FormationError,
    bearing_error,
    bearing_laplacian,
    bearings,
    bearings_from_positions,
    make_formation,
    partition,
    projections,
    rigidity_matrix,
    target_configuration,
    uniqueness,
)
from offboard.formation_file import load_formation

FORMATIONS = ["configs/formations/cube.yaml", "configs/formations/pentagon.yaml",
              "configs/formations/lattice27.yaml"]


def complete_edges(n):
    return np.array([(i, j) for i in range(n) for j in range(i + 1, n)])


def shapes(dim):
    return st.integers(3, 7).flatmap(
        lambda n: arrays(np.float64, (n, dim), elements=st.floats(-10, 10, allow_nan=False)))


@settings(max_examples=60, deadline=None)
@given(st.sampled_from([2, 3]).flatmap(shapes), st.data())
def test_random_shape_target_solve_recovers_followers(p, data):
    n, d = p.shape
    edges = complete_edges(n)
    _, dist = bearings(p, edges)
    assume(dist.min() > 0.5)
    g_star = bearings_from_positions(p, edges)
    leaders = np.array(data.draw(st.lists(st.integers(0, n - 1), min_size=2, max_size=2, unique=True)))
    rep = uniqueness(g_star, edges, n, leaders)
    assume(rep.unique and rep.condition_number < 1e6)
    target = target_configuration(g_star, edges, n, leaders, p[leaders])
    np.testing.assert_allclose(target, p, atol=1e-6 * max(1.0, rep.condition_number * 1e-3))


@pytest.mark.parametrize("path", FORMATIONS)
def test_shipped_formations_are_unique_and_consistent(path):
    f = load_formation(path)
    rep = f.uniqueness()
    assert rep.unique and rep.lambda_min > 1e-3
    target = f.target()
    g, _ = bearings(target, f.edges)
    assert bearing_error(g, f.bearings) < 1e-9
    B = f.bearing_laplacian()
    np.testing.assert_allclose(B, B.T)
    assert np.linalg.eigvalsh(B).min() > -1e-9
    np.testing.assert_allclose(B @ target.ravel(), 0, atol=1e-9)  # the target is in B's null space


def test_cube_reconstruction_matches_paper_positions():
    f = load_formation("configs/formations/cube.yaml")
    np.testing.assert_allclose(f.target(), f.nominal_positions, atol=1e-9)
    assert f.n == 8 and f.leaders == (1, 2) and f.dim == 3


def test_pentagon_reading_is_a_regular_hexagon_of_side_two():
    f = load_formation("configs/formations/pentagon.yaml")
    t = f.target()
    hull = t[[0, 1, 2, 4, 5, 3]]  # 1, 2, 3, 5, 6, 4 around the shape
    sides = np.linalg.norm(np.roll(hull, -1, axis=0) - hull, axis=1)
    np.testing.assert_allclose(sides, 2.0, atol=1e-9)


def test_printed_cube_edges_alone_are_singular_and_named():
    f = load_formation("configs/formations/cube.yaml")
    keep = [k for k, (i, j) in enumerate(f.edges) if abs(f.bearings[k][1]) != 1.0]  # drop the y-edges
    rep = uniqueness(f.bearings[keep], f.edges[keep], f.n, f.leader_idx, list(f.ids))
    assert not rep.unique
    assert rep.lambda_min < 1e-9
    assert set(rep.underconstrained) <= set(f.followers) and rep.underconstrained


def test_square_without_diagonal_is_singular():
    p = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    rep = uniqueness(bearings_from_positions(p, edges), edges, 4, [0, 1])
    assert not rep.unique and set(rep.underconstrained) == {2, 3}


@settings(max_examples=30, deadline=None)
@given(arrays(np.float64, (5, 3), elements=st.floats(-5, 5, allow_nan=False)))
def test_rigidity_matrix_is_the_jacobian_of_the_bearing_function(p):
    edges = complete_edges(5)
    _, dist = bearings(p, edges)
    assume(dist.min() > 0.5)
    R = rigidity_matrix(p, edges)
    h = 1e-6
    J = np.zeros_like(R)
    for c in range(p.size):
        dp = np.zeros(p.size)
        dp[c] = h
        gp, _ = bearings(p + dp.reshape(p.shape), edges)
        gm, _ = bearings(p - dp.reshape(p.shape), edges)
        J[:, c] = (gp - gm).ravel() / (2 * h)
    np.testing.assert_allclose(R, J, atol=1e-5)
    R_hat = rigidity_matrix(p, edges, scaled=False)
    np.testing.assert_allclose(R_hat.reshape(10, 3, 15) / dist[:, None, None], R.reshape(10, 3, 15), atol=1e-12)


def test_vectorised_shapes_and_batch_axes():
    f = load_formation("configs/formations/cube.yaml")
    rng = np.random.default_rng(1)
    p = rng.normal(size=(4, 7, f.n, 3))
    g, dist = bearings(p, f.edges)
    assert g.shape == (4, 7, f.m, 3) and dist.shape == (4, 7, f.m)
    assert bearing_error(g, f.bearings).shape == (4, 7)
    P = projections(g)
    assert P.shape == (4, 7, f.m, 3, 3)
    np.testing.assert_allclose(np.einsum("...ij,...j->...i", P, g), 0, atol=1e-12)
    B = bearing_laplacian(f.bearings, f.edges, f.n)
    Bll, Blf, Bfl, Bff = partition(B, f.leader_idx, f.follower_idx, 3)
    assert Bll.shape == (6, 6) and Blf.shape == (6, 18) and Bfl.shape == (18, 6) and Bff.shape == (18, 18)


def test_frames_convert_and_round_trip():
    f = load_formation("configs/formations/cube.yaml")
    ned = f.to_frame("ned")
    assert ned.frame == "ned"
    np.testing.assert_allclose(ned.desired_bearing(5, 1), [0, 0, -1])  # 'up' in ENU is -z in NED
    np.testing.assert_allclose(ned.to_frame("enu").bearings, f.bearings)
    np.testing.assert_allclose(ned.target(), f.target() @ np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]]).T, atol=1e-9)


def test_embed_2d_formation_in_3d_keeps_it_unique():
    f = load_formation("configs/formations/pentagon.yaml").embed_3d(height=5.0)
    assert f.dim == 3 and f.uniqueness().unique
    np.testing.assert_allclose(f.target()[:, 2], 5.0)


def test_make_formation_error_on_fewer_than_two_leaders():
    with pytest.raises(FormationError, match="at least 2 leaders"):
        make_formation("x", [1, 2, 3], [1], [(1, 2), (2, 3)], [[1, 0], [1, 0]], "ned")
