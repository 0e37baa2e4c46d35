"""The fixed-step RK4 simulator agrees with scipy's adaptive solve_ivp (RK45 and LSODA)
integrating the same plant between the same zero-order-hold control samples."""

import numpy as np
import pytest

from offboard.offline.runs import run_scenario
from offboard.offline.scenario import load_scenario, scenario_paths


@pytest.mark.parametrize("method", ["RK45", "LSODA"])
def test_rk4_matches_solve_ivp_on_the_paper_plant(method):
    # Case 1: the nonlinear plant a = cos u + u + f(t, p, v); 0.25 s covers the largest inputs.
    sc = load_scenario(scenario_paths()["case1_static"])
    rk4 = run_scenario(sc, "ndo_backstepping", duration=0.25)
    ivp = run_scenario(sc, "ndo_backstepping", duration=0.25, integrator="solve_ivp", ivp_method=method)
    assert rk4.integrator == "rk4" and ivp.integrator == "solve_ivp"
    assert rk4.p.shape == ivp.p.shape
    moved = np.abs(rk4.p[-1] - rk4.p[0]).max()
    assert moved > 0.5                                  # the agents really moved
    # measured: 4e-12 m / 2e-10 m/s (RK45), 6e-8 m / 2e-6 m/s (LSODA) after ~5 m of motion
    assert np.abs(rk4.p - ivp.p).max() < 1e-6
    assert np.abs(rk4.v - ivp.v).max() < 1e-4
    np.testing.assert_allclose(rk4.bearing_error, ivp.bearing_error, atol=1e-6)


def test_rk4_with_held_input_is_exact_for_the_double_integrator():
    # u is constant over each control period, so RK4 integrates p'' = u + d exactly: the
    # positions must satisfy the discrete kinematics p(t+T) = p + v T + u T^2 / 2 to round-off.
    sc = load_scenario(scenario_paths()["case3_comparison"])
    res = run_scenario(sc, "bearing_pd", duration=0.05, control_period=1e-3, dt=2.5e-4)
    full = run_scenario(sc.replace(log_interval=1e-3), "bearing_pd", duration=0.05)
    f = full.follower_idx
    p, v, u = full.p[:, 0, f], full.v[:, 0, f], full.u[:, 0]
    T = 1e-3
    np.testing.assert_allclose(p[1:], p[:-1] + v[:-1] * T + 0.5 * u[:-1] * T ** 2, atol=1e-12)
    # sub-stepping (4 RK4 steps per control period) changes nothing for this plant
    np.testing.assert_allclose(res.p[-1], full.p[-1], atol=1e-12)


def test_exact_alphadot_is_the_time_derivative_of_alpha():
    from offboard.control import EdgeSet, make_controller
    from offboard.offline.simulator import exact_alphadot

    sc = load_scenario(scenario_paths()["case1_static"])
    edges = EdgeSet.for_agents(sc.formation)
    ctrl = make_controller("ndo_backstepping", edges, sc.laws["ndo_backstepping"], (1,))
    rng = np.random.default_rng(0)
    p = sc.positions0[None]
    v = rng.normal(size=p.shape)
    h = 1e-6
    alpha = lambda q: ctrl.virtual_velocity(*edges.measured_from_positions(q))  # noqa: E731
    fd = (alpha(p + h * v) - alpha(p - h * v)) / (2 * h)
    np.testing.assert_allclose(exact_alphadot(edges, ctrl.gains.k1, p, v), fd, rtol=1e-5, atol=1e-5)
