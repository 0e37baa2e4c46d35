"""The random sweep: valid random formations, the disjoint-union batching is exact, summaries add up."""

import numpy as np

from offboard.control import EdgeSet, make_controller
from offboard.formation_file import load_formation
from offboard.core.motion import LeaderVelocity
from offboard.core.plants import DoubleIntegrator
from offboard.offline.scenario import scenario_paths
from offboard.offline.simulator import simulate
from offboard.offline.sweep import SweepConfig, component_result, random_formation, run_sweep, union

FORM = scenario_paths()["case3_comparison"].parents[1] / "formations"


def test_random_formations_have_unique_targets():
    rng = np.random.default_rng(4)
    cfg = SweepConfig()
    for d in (2, 3):
        for k in range(5):
            f = random_formation(rng, 6, d, cfg, f"r{k}")
            rep = f.uniqueness()
            assert rep.unique and rep.lambda_min >= cfg.min_lambda
            np.testing.assert_allclose(f.target(), f.nominal_positions, atol=1e-8)


def test_union_run_equals_the_standalone_run():
    pent = load_formation(FORM / "pentagon.yaml")
    other = random_formation(np.random.default_rng(1), 5, 2, SweepConfig(), "r")
    uni, groups = union([other, pent], "u")
    rng = np.random.default_rng(2)
    p_pent = pent.target() + np.where(np.isin(np.arange(pent.n), pent.follower_idx)[:, None],
                                      rng.uniform(-1.5, 1.5, (pent.n, 2)), 0.0)
    p_other = other.target()
    p_other[other.follower_idx] += rng.uniform(-1.5, 1.5, (other.follower_idx.size, 2))
    v0 = LeaderVelocity((1.0, 1.0))
    kw = dict(dt=1e-3, duration=0.3, log_interval=0.01)
    gains = {"kp": 98.7, "kd": 87.4}
    e_u = EdgeSet.for_agents(uni)
    res_u = simulate(uni, DoubleIntegrator(), make_controller("bearing_pd", e_u, gains, (1,)), e_u, v0,
                     np.concatenate([p_other, p_pent])[None], groups=groups, **kw)
    e_p = EdgeSet.for_agents(pent)
    res_p = simulate(pent, DoubleIntegrator(), make_controller("bearing_pd", e_p, gains, (1,)), e_p, v0,
                     p_pent[None], **kw)
    from offboard.offline.sweep import Component
    comp = component_result(res_u, Component(pent, np.arange(other.n, other.n + pent.n), "pentagon"), 1)
    np.testing.assert_allclose(comp.p, res_p.p, atol=1e-12)
    np.testing.assert_allclose(comp.bearing_error, res_p.bearing_error, atol=1e-12)
    np.testing.assert_allclose(comp.peak_u, res_p.peak_u, rtol=1e-12)
    np.testing.assert_allclose(comp.min_distance, res_p.min_distance, rtol=1e-12)


def test_small_sweep_summary_adds_up():
    cube = load_formation(FORM / "cube.yaml")
    pent = load_formation(FORM / "pentagon.yaml")
    cfg = SweepConfig(formations_per_dim=2, paper_copies=1, starts_per_formation=2, duration=0.6,
                      disturbance_time=0.3)
    out = run_sweep(cfg, cube, pent)
    for law, runs in out["runs"].items():
        assert len(runs) == cfg.runs == 12
        s = out["summary"][law]
        assert s["runs"] == 12 and 0 <= s["diverged"] <= 12
        assert {r["kind"] for r in runs} == {"random", "cube", "pentagon"}
        assert all(r["min_distance"] > 0 and r["peak_u"] > 0 for r in runs if not r["diverged"])
