"""Signs and structure of the control laws: Lyapunov descent, the eq.-21 cross term, per-agent vs
vectorised objects, batch axes, invalid bearings, gains and the factory."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from offboard.control import (BacksteppingGains, BearingBasedReference, BearingOnlyPD, EdgeSet,
                              NDOBacksteppingController, PDGains, bearing_term, make_controller)
from offboard.formation import FormationError, bearings, make_formation, projections
from offboard.formation_file import load_formation

ROOT = Path(__file__).resolve().parents[1]
K1 = 90.0


def formation(name):
    return load_formation(ROOT / "configs" / "formations" / f"{name}.yaml")


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def star_edges(g_star):
    """One controlled agent (formation index 0) observing K neighbours 1..K."""
    K = len(g_star)
    return EdgeSet(np.array([0]), np.zeros(K, int), np.arange(1, K + 1), g_star)


def V1(edges, p):
    """Sum over the agent's edges of |g_ij - g*_ij|^2 (each undirected edge once)."""
    g, _ = edges.measured_from_positions(p)
    return float(np.sum((g - edges.g_star) ** 2))


# ------------------------------------------------------------------ descent of alpha (eq. 16)

@st.composite
def random_formation(draw):
    d = draw(st.sampled_from([2, 3]))
    n = draw(st.integers(3, 6))
    seed = draw(st.integers(0, 2 ** 31))
    rng = np.random.default_rng(seed)
    nominal = rng.uniform(-5, 5, (n, d))
    dmin = min(np.linalg.norm(nominal[i] - nominal[j]) for i in range(n) for j in range(i))
    assume(dmin > 0.5)
    edges = [(i + 1, j + 1) for i in range(n) for j in range(i + 1, n)]  # complete graph
    try:
        F = make_formation("rand", range(1, n + 1), [1, 2], edges, None, "enu", nominal_positions=nominal,
                           leader_positions=nominal[:2])
    except FormationError:  # a degenerate draw (e.g. collinear points: target not unique)
        assume(False)
    p = nominal.copy()
    p[2:] = rng.uniform(-6, 6, (n - 2, d))
    dmin = min(np.linalg.norm(p[i] - p[j]) for i in range(n) for j in range(i))
    assume(dmin > 0.2)
    return F, p


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(random_formation())
def test_alpha_decreases_zhao_zelazo_lyapunov_function_on_any_shape(case):
    # alpha_i = k1 sum_j P_gij (g_ij - g*_ij) = -k1 sum_j P_gij g*_ij. With leaders fixed and
    # V = sum_f |p_i - p*_i|^2 (Zhao & Zelazo's function for the bearing-only law):
    # dV/dt = 2 sum_i (p_i - p*_i)^T alpha_i = -2 k1 sum_{edges} |e*_ij| g*^T P_gij g* <= 0.
    F, p = case
    E = EdgeSet.for_agents(F)
    ctl = NDOBacksteppingController(E, BacksteppingGains(k1=K1))
    g, valid = E.measured_from_positions(p)
    alpha = ctl.virtual_velocity(g, valid)
    p_star = F.target()
    dV = 2.0 * np.sum((p - p_star)[F.follower_idx] * alpha)
    gk, _ = bearings(p, F.edges)
    dist_star = np.linalg.norm(p_star[F.edges[:, 1]] - p_star[F.edges[:, 0]], axis=1)
    P = projections(gk)
    expected = -2.0 * K1 * np.sum(dist_star * np.einsum("mi,mij,mj->m", F.bearings, P, F.bearings))
    assert dV <= 1e-9
    assert dV == pytest.approx(expected, rel=1e-8, abs=1e-8)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.sampled_from([2, 3]), st.floats(0.3, 20.0), st.integers(0, 2 ** 31))
def test_alpha_is_descent_direction_of_V1_when_neighbours_are_equidistant(K, d, rho, seed):
    # One moving agent i at the origin, K fixed neighbours at distance rho:
    # dV1/dt = -(2/rho) b^T alpha = -(2 k1/rho) |b|^2 <= 0.
    rng = np.random.default_rng(seed)
    dirs = unit(rng.normal(size=(K, d)))
    E = star_edges(unit(rng.normal(size=(K, d))))
    p = np.vstack([np.zeros(d), rho * dirs])
    ctl = NDOBacksteppingController(E, BacksteppingGains(k1=K1))
    alpha = ctl.virtual_velocity(*E.measured_from_positions(p))[0]
    h = 1e-6
    step = np.zeros_like(p)
    step[0] = h * alpha
    dV1 = (V1(E, p + step) - V1(E, p - step)) / (2 * h)
    b = alpha / K1
    assert dV1 <= 1e-7
    assert dV1 == pytest.approx(-2 * K1 * b @ b / rho, rel=1e-5, abs=1e-7)


def test_bearing_only_alpha_can_increase_V1_with_unequal_distances():
    # Dropping 1/|e_ij| (eq. 16) gives up the gradient property for V1: a near neighbour A and
    # a far one B whose terms nearly cancel make V1 grow along alpha. (Convergence rests on
    # Zhao & Zelazo's function instead, tested above.)
    th = 0.1
    phi = np.arcsin(1.5 * np.sin(th))
    g_star = np.array([[np.cos(th), np.sin(th)], [-np.cos(phi), -np.sin(phi)]])
    E = star_edges(g_star)
    p = np.array([[0.0, 0.0], [1.0, 0.0], [-100.0, 0.0]])
    alpha = NDOBacksteppingController(E, BacksteppingGains(k1=K1)).virtual_velocity(*E.measured_from_positions(p))[0]
    h = 1e-7
    dV1 = (V1(E, p + np.array([h * alpha, [0, 0], [0, 0]])) - V1(E, p - np.array([h * alpha, [0, 0], [0, 0]]))) / (2 * h)
    assert dV1 > 0.1


# ------------------------------------------------------------------ cross term of eq. 21

@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.sampled_from([2, 3]), st.integers(0, 2 ** 31))
def test_cross_term_cancels_coupling_in_dV2(K, d, seed):
    # Unit-distance neighbours (where the bearing-only alpha is exactly the V1 gradient law),
    # Ehat = E = 0, exact alphadot: V2 = V1 + |s|^2 / 2 must satisfy
    # dV2/dt = -2 k1 |b|^2 - k2 |s|^2 with the cross term +2 b = +2 sum P_g (g - g*).
    rng = np.random.default_rng(seed)
    E = star_edges(unit(rng.normal(size=(K, d))))
    p = np.vstack([np.zeros(d), unit(rng.normal(size=(K, d)))])
    v = rng.normal(size=d) * 2
    gains = BacksteppingGains(k1=K1, k2=10.0)
    ctl = NDOBacksteppingController(E, gains)

    def alpha_at(pp):
        return ctl.virtual_velocity(*E.measured_from_positions(pp))[0]

    def shift(pp, dx):
        q = pp.copy()
        q[0] = q[0] + dx
        return q

    h = 1e-6
    alphadot = (alpha_at(shift(p, h * v)) - alpha_at(shift(p, -h * v))) / (2 * h)
    ctl.reset(v[None])
    u = ctl.step(1e-3, *E.measured_from_positions(p), v[None], 0.0, 0.0, alphadot_exact=alphadot[None])[0]

    def V2(pp, vv):
        return V1(E, pp) + 0.5 * np.sum((vv - alpha_at(pp)) ** 2)

    dV2 = (V2(shift(p, h * v), v + h * u) - V2(shift(p, -h * v), v - h * u)) / (2 * h)
    b = alpha_at(p) / K1
    s = v - alpha_at(p)
    expected = -2 * K1 * b @ b - gains.k2 * s @ s
    assert dV2 == pytest.approx(expected, rel=1e-5, abs=1e-6)


# ------------------------------------------------------------------ structure

def _closed_loop_inputs(F, E, law, steps, seed, batch=(), dt=2e-3):
    """A physically consistent input sequence (g, valid, v) for the followers: the law itself
    flies a semi-implicit-Euler double integrator from a perturbed start."""
    rng = np.random.default_rng(seed)
    fi = F.follower_idx
    p = F.target() + rng.uniform(-0.4, 0.4, batch + (F.n, F.dim)) * np.isin(np.arange(F.n), fi)[:, None]
    vel = np.zeros(batch + (F.n, F.dim))
    vel[..., fi, :] = rng.normal(size=batch + (fi.size, F.dim))
    ctl = make_controller(law, E, {}, batch_shape=batch)
    out = []
    for _ in range(steps):
        g, valid = E.measured_from_positions(p)
        out.append((g, valid, vel[..., fi, :].copy()))
        u = ctl.step(dt, g, valid, vel[..., fi, :], 0.0, 0.0)
        vel[..., fi, :] += dt * u
        p = p + dt * vel
    return out


@pytest.mark.parametrize("law", ["ndo_backstepping", "bearing_pd"])
@pytest.mark.parametrize("name", ["cube", "pentagon"])
def test_per_agent_objects_equal_vectorised_object(law, name):
    F = formation(name)
    E = EdgeSet.for_agents(F)
    whole = make_controller(law, E, {})
    parts = []
    for pos, a in enumerate(F.followers):
        Ek = EdgeSet.for_agents(F, [a])
        rows = np.flatnonzero(E.observer == pos)
        assert np.array_equal(E.neighbour[rows], Ek.neighbour)  # same edges, same order
        parts.append((make_controller(law, Ek, {}), rows))
    v0, v0d = np.array([0.5, -0.2, 0.1])[:F.dim], np.array([0.1, 0.0, -0.1])[:F.dim]
    worst = 0.0
    for g, valid, v in _closed_loop_inputs(F, E, law, 60, seed=1):
        u = whole.step(2e-3, g, valid, v, v0, v0d)
        for pos, (ctl, rows) in enumerate(parts):
            uk = ctl.step(2e-3, g[rows], valid[rows], v[pos:pos + 1], v0, v0d)
            worst = max(worst, np.max(np.abs(uk[0] - u[pos])))
            if law == "ndo_backstepping":
                assert np.allclose(ctl.E_hat[0], whole.E_hat[pos], rtol=0, atol=1e-12)
    assert np.max(np.abs(u)) > 1.0
    assert worst <= 1e-12


@pytest.mark.parametrize("law", ["ndo_backstepping", "bearing_pd"])
def test_batch_axes_equal_independent_runs(law):
    F = formation("cube")
    E = EdgeSet.for_agents(F)
    batch = (2, 3)
    seq = _closed_loop_inputs(F, E, law, 40, seed=2, batch=batch)
    batched = make_controller(law, E, {}, batch_shape=batch)
    singles = {idx: make_controller(law, E, {}) for idx in np.ndindex(batch)}
    for g, valid, v in seq:
        u = batched.step(2e-3, g, valid, v, 0.0, 0.0)
        assert u.shape == batch + (E.na, 3)
        for idx, ctl in singles.items():
            uk = ctl.step(2e-3, g[idx], valid[idx], v[idx], 0.0, 0.0)
            assert np.allclose(uk, u[idx], rtol=0, atol=1e-12)


@pytest.mark.parametrize("gains", [{}, {"max_speed": 5.0, "max_accel": 20.0}])
@pytest.mark.parametrize("law", ["ndo_backstepping", "bearing_pd"])
def test_invalid_bearings_contribute_nothing_and_never_give_nan(law, gains):
    # The dirty controller flies the plant on corrupted bearings; the clean twin gets the same
    # velocities and only the good bearings (bad ones flagged invalid, filled with other data).
    F = formation("cube")
    E = EdgeSet.for_agents(F)
    fi = F.follower_idx
    if law == "bearing_pd":
        gains = {"max_accel": gains["max_accel"]} if gains else {}
    rng = np.random.default_rng(7)
    dirty = make_controller(law, E, gains)
    clean = make_controller(law, E, gains)
    p = F.target() + rng.uniform(-0.4, 0.4, (F.n, 3)) * np.isin(np.arange(F.n), fi)[:, None]
    vel = np.zeros((F.n, 3))
    dt = 2e-3
    for k in range(60):
        g, valid = E.measured_from_positions(p)
        bad = rng.random(E.m) < 0.3
        if k == 20:
            bad[E.observer == 0] = True  # agent 0 loses every bearing
        garbage = g.copy()
        choice = rng.integers(0, 4, E.m)
        garbage[bad & (choice == 0)] = np.nan
        garbage[bad & (choice == 1)] = np.inf
        garbage[bad & (choice == 2)] = 0.0
        garbage[bad & (choice == 3)] = 7.0  # not a unit vector
        flagged = bad & (rng.random(E.m) < 0.5)  # some also flagged invalid, some only malformed
        u_dirty = dirty.step(dt, garbage, valid & ~flagged, vel[fi], 0.0, 0.0)
        u_clean = clean.step(dt, np.where(bad[:, None], g[::-1], g), valid & ~bad, vel[fi], 0.0, 0.0)
        assert np.all(np.isfinite(u_dirty))
        assert np.allclose(u_dirty, u_clean, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(u_clean))))
        if k == 20:
            assert dirty.n_valid[0] == 0
        vel[fi] += dt * u_dirty
        p = p + dt * vel


def test_bearing_term_sign_and_zero_at_target():
    F = formation("cube")
    E = EdgeSet.for_agents(F)
    g, valid = E.measured_from_positions(F.target())
    assert np.allclose(bearing_term(E, g, valid), 0.0, atol=1e-12)
    # b = sum P_g (g - g*) = -sum P_g g*
    rng = np.random.default_rng(0)
    g = unit(rng.normal(size=(E.m, 3)))
    b = bearing_term(E, g, np.ones(E.m, bool))
    ref = np.zeros((E.na, 3))
    for k in range(E.m):
        ref[E.observer[k]] -= (np.eye(3) - np.outer(g[k], g[k])) @ E.g_star[k]
    assert np.allclose(b, ref, atol=1e-12)


def test_bearing_based_reference_law_and_convergence():
    F = formation("cube")
    E = EdgeSet.for_agents(F)
    ctl = BearingBasedReference(E)
    rng = np.random.default_rng(4)
    p = F.target() + rng.uniform(-1, 1, (F.n, 3)) * np.isin(np.arange(F.n), F.follower_idx)[:, None]
    v = np.zeros_like(p)
    fi = F.follower_idx
    rp, rv = E.relative_from_states(p, v)
    u = ctl.step(0.01, rp, rv)
    ref = np.zeros((E.na, 3))
    for k in range(E.m):
        i, j = E.agent_idx[E.observer[k]], E.neighbour[k]
        P = np.eye(3) - np.outer(E.g_star[k], E.g_star[k])
        ref[E.observer[k]] += -ctl.gains.kp * P @ (p[i] - p[j]) - ctl.gains.kv * P @ (v[i] - v[j])
    assert np.allclose(u, ref, atol=1e-12)
    dt = 0.005
    for _ in range(4000):  # semi-implicit Euler is enough for this smooth linear law
        u = ctl.step(dt, *E.relative_from_states(p, v))
        v[fi] += dt * u
        p[fi] += dt * v[fi]
    assert np.max(np.abs(p - F.target())) < 1e-3


def test_pd_output_is_zero_at_rest_on_target_and_saturates():
    F = formation("pentagon")
    E = EdgeSet.for_agents(F)
    pd = BearingOnlyPD(E, PDGains(max_accel=2.0))
    g, valid = E.measured_from_positions(F.target())
    assert np.allclose(pd.step(0.01, g, valid), 0.0, atol=1e-12)
    assert np.allclose(pd.step(0.01, g, valid), 0.0, atol=1e-12)
    g2, _ = E.measured_from_positions(F.target() + 0.5)
    g2 = unit(g2 + 0.3)
    u = pd.step(0.01, g2, valid)
    assert np.all(np.linalg.norm(u, axis=-1) <= 2.0 + 1e-12) and np.any(pd.saturated)


# ------------------------------------------------------------------ gains and factory

@pytest.mark.parametrize("kwargs,field", [
    (dict(k1=-2.0), "BacksteppingGains.k1"),
    (dict(r=0.0), "BacksteppingGains.r"),
    (dict(filter_order=2.5), "BacksteppingGains.filter_order"),
    (dict(observer_input="raw"), "BacksteppingGains.observer_input"),
    (dict(observer_hold="foh"), "BacksteppingGains.observer_hold"),
    (dict(max_accel=float("nan")), "BacksteppingGains.max_accel"),
    (dict(max_speed="5"), "BacksteppingGains.max_speed"),
])
def test_gain_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        BacksteppingGains(**kwargs)


def test_make_controller_rejects_unknown_law_and_gain():
    E = EdgeSet.for_agents(formation("cube"))
    with pytest.raises(ValueError, match="unknown control law 'pid'"):
        make_controller("pid", E, {})
    with pytest.raises(ValueError, match="unknown gain 'kq' for law 'bearing_pd'.*kp, kd"):
        make_controller("bearing_pd", E, {"kq": 1.0})
    ctl = make_controller("ndo_backstepping", E, {"k1": 20.0, "max_accel": 5.0}, batch_shape=(4,))
    assert isinstance(ctl, NDOBacksteppingController) and ctl.gains.k1 == 20.0 and ctl.shape == (4, 6, 3)
    with pytest.raises(ValueError, match="PDGains.kp"):
        make_controller("bearing_pd", E, {"kp": -1})


def test_edge_set_for_agents_and_shapes():
    F = formation("cube")
    E = EdgeSet.for_agents(F)
    assert E.na == 6 and E.m == int(np.sum(np.isin(F.directed()[0][:, 0], F.follower_idx)))
    one = EdgeSet.for_agents(F, [8])
    assert one.na == 1 and set(one.neighbour.tolist()) == {F.index(a) for a in F.neighbours(8)}
    with pytest.raises(ValueError, match="duplicate"):
        EdgeSet.for_agents(F, [3, 3])
    x = np.arange(2 * E.m * 3, dtype=float).reshape(2, E.m, 3)
    s = E.sum_per_agent(x)
    assert s.shape == (2, 6, 3)
    assert np.allclose(s[1, 2], x[1, E.observer == 2].sum(axis=0))
