"""The compiled batch simulator (offboard/batch/) against the numpy path (offboard/offline/simulator.py):
same inputs, same SimResult, equal to 1e-9; plus properties of its own (convergence, errors)."""

from __future__ import annotations

import numpy as np
import pytest

from offboard import batch
from offboard.batch.inputs import BearingNoise, NoisyBearings, RandomDisturbance, hashed_normals
from offboard.batch.montecarlo import MonteCarloSpec, monte_carlo_inputs, random_starts
from offboard.control import EdgeSet, make_controller
from offboard.core.motion import LeaderVelocity
from offboard.core.plants import DoubleIntegrator, PaperPlant, step_disturbance
from offboard.offline import simulator as numpy_sim
from offboard.offline.scenario import load_scenario, scenario_paths
from offboard.offline.sweep import union

FIELDS = ("t", "p", "v", "u", "v0", "bearing_error", "peak_u", "min_distance")
GAINS = {"ndo_backstepping": {"k1": 90, "k2": 10, "r": 100, "m1": 5, "m2": 2, "m3": 2, "m4": 2},
         "bearing_pd": {"kp": 98.7, "kd": 87.4}}


def scenario(name):
    return load_scenario(scenario_paths()[name])


def both(formation, plant, law, gains, lv, p0, *, noise=None, dt=1e-3, duration=2.0, groups=None, **kw):
    """Run the numpy path and the compiled one on the very same inputs."""
    B = p0.shape[0]
    edges = EdgeSet.for_agents(formation)
    out = []
    for sim in (numpy_sim.simulate, batch.simulate):
        ctrl = make_controller(law, edges, gains, batch_shape=(B,))
        if noise is not None:
            ctrl = NoisyBearings(ctrl, noise)
        out.append(sim(formation, plant, ctrl, edges, lv, p0, None, dt=dt, duration=duration, groups=groups, **kw))
    return out


def assert_same(a, b, tol=1e-9):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, f
        np.testing.assert_allclose(y, x, rtol=tol, atol=tol, err_msg=f)
    np.testing.assert_array_equal(a.follower_idx, b.follower_idx)


def mc_inputs(sc, runs, seed, table_steps=None):
    f = sc.formation
    edges = EdgeSet.for_agents(f)
    spec = MonteCarloSpec(runs=runs, seed=seed, spread=0.8, t0=0.7, noise_sigma=0.01)
    p0, noise, dist = monte_carlo_inputs(f, edges.m, spec)
    if table_steps is not None:  # pre-drawn table instead of the hashed stream
        rng = np.random.default_rng(seed + 1)
        noise = BearingNoise(table=0.01 * rng.normal(size=(table_steps, runs, edges.m, f.dim)))
    return p0, noise, dist


@pytest.mark.parametrize("name", ["case1_static", "case3_comparison"])  # cube (3D), pentagon (2D)
@pytest.mark.parametrize("law", ["ndo_backstepping", "bearing_pd"])
def test_equal_to_numpy_path_with_noise_and_disturbance(name, law):
    sc = scenario(name)
    p0, noise, dist = mc_inputs(sc, runs=3, seed=7, table_steps=1500)
    lv = LeaderVelocity(tuple([0.4] * sc.formation.dim), tuple([0.3] * sc.formation.dim), 3.0)
    a, b = both(sc.formation, DoubleIntegrator(dist), law, GAINS[law], lv, p0, noise=noise, duration=1.5)
    assert np.all(np.isfinite(b.p)) and b.peak_u.min() > 1.0  # a run that does something
    assert_same(a, b)


@pytest.mark.parametrize("law", ["ndo_backstepping", "bearing_pd"])
def test_equal_with_hashed_noise_sub_steps_and_log_interval(law):
    sc = scenario("case3_comparison")
    p0, noise, dist = mc_inputs(sc, runs=2, seed=3)
    a, b = both(sc.formation, DoubleIntegrator(dist), law, GAINS[law], sc.leader_velocity, p0, noise=noise,
                dt=5e-4, control_period=2e-3, duration=1.0, log_interval=0.03)
    assert_same(a, b)


def test_equal_on_the_paper_plant_with_protections_and_filtered_observer_input():
    sc = scenario("case1_static")   # b(u) = cos u + u, f = 2p + 2v sin t ...; parameter switch below
    plant = PaperPlant(disturbance=step_disturbance(0.5, [1.0, -1.0, 0.5]))
    gains = dict(GAINS["ndo_backstepping"], max_speed=5.0, max_accel=20.0, observer_arg_limit=3.0)
    p0 = np.stack([sc.positions0, sc.positions0 + 0.3])
    a, b = both(sc.formation, plant, "ndo_backstepping", gains, sc.leader_velocity, p0, duration=1.0)
    assert b.peak_u.max() == pytest.approx(20.0)  # the saturation acted
    assert_same(a, b)
    filtered = dict(GAINS["ndo_backstepping"], observer_input="filtered", r=40, k1=20)
    a, b = both(sc.formation, DoubleIntegrator(), "ndo_backstepping", filtered, sc.leader_velocity, p0,
                duration=0.5)
    assert_same(a, b)


def test_groups_give_per_component_peak_and_distance_like_the_numpy_path():
    cube = scenario("case1_static").formation
    uni, groups = union([cube, cube], "two_cubes")
    rng = np.random.default_rng(5)
    p0 = np.concatenate([random_starts(rng, cube, 2, 0.8, 0.5), random_starts(rng, cube, 2, 1.5, 0.5)], axis=1)
    a, b = both(uni, DoubleIntegrator(step_disturbance(0.3, 1.0)), "ndo_backstepping", GAINS["ndo_backstepping"],
                LeaderVelocity((0.0, 0.0, 0.0)), p0, duration=0.6, groups=groups)
    assert b.min_distance.shape == (2, 2)
    assert_same(a, b)


def test_hashed_noise_is_standard_normal_and_independent_of_batch_split():
    key = BearingNoise(1.0, 11).key
    z = hashed_normals(key, 4, np.arange(2000), 17, 3)
    assert abs(z.mean()) < 0.02 and abs(z.std() - 1.0) < 0.02
    np.testing.assert_array_equal(hashed_normals(key, 4, np.arange(5, 9), 17, 3), z[5:9])
    assert not np.allclose(hashed_normals(key, 5, np.arange(5), 17, 3), z[:5])


def test_monte_carlo_cube_converges_before_the_disturbance_and_stays_near_after():
    sc = scenario("case1_static")
    f = sc.formation
    edges = EdgeSet.for_agents(f)
    spec = MonteCarloSpec(runs=24, seed=1, t0=6.0, noise_sigma=0.0)
    p0, _, dist = monte_carlo_inputs(f, edges.m, spec)
    ctrl = make_controller("ndo_backstepping", edges, GAINS["ndo_backstepping"], batch_shape=(spec.runs,))
    res = batch.simulate(f, DoubleIntegrator(dist), ctrl, edges, LeaderVelocity((0.0, 0.0, 0.0)), p0,
                         dt=1e-3, duration=9.0, log_interval=0.05)
    at6 = res.bearing_error[np.searchsorted(res.t, 6.0 - 1e-9)]
    assert np.all(at6 < 1e-2), at6.max()          # every run converged undisturbed
    assert np.all(res.bearing_error[-1] < 1e-2)   # and the observer rejects the disturbance
    assert np.all(res.min_distance > 0.1)


def test_unsupported_inputs_are_refused_by_name():
    sc = scenario("case3_comparison")
    edges = EdgeSet.for_agents(sc.formation)
    ctrl = make_controller("bearing_plain", edges, {}, batch_shape=(1,))
    with pytest.raises(ValueError, match="BearingPlain"):
        batch.simulate(sc.formation, sc.plant, ctrl, edges, sc.leader_velocity, sc.positions0, dt=1e-3, duration=0.01)
    ctrl = make_controller("bearing_pd", edges, {}, batch_shape=(1,))
    with pytest.raises(ValueError, match="integrator"):
        batch.simulate(sc.formation, sc.plant, ctrl, edges, sc.leader_velocity, sc.positions0, dt=1e-3,
                       duration=0.01, integrator="solve_ivp")
    with pytest.raises(ValueError, match="RandomDisturbance"):
        bad = RandomDisturbance(0.0, np.zeros((2, 3, 2)), *(np.zeros((2, 3, 2, 1)),) * 3)
        batch.simulate(sc.formation, DoubleIntegrator(bad), ctrl, edges, sc.leader_velocity, sc.positions0,
                       dt=1e-3, duration=0.01)
