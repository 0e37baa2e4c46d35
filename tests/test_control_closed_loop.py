"""Closed loop: the control laws on an RK4 double integrator (own loop, ZOH control), cube and
pentagon; protection vs the literal law from far starts."""

from pathlib import Path

import numpy as np
import pytest

from offboard.control import EdgeSet, make_controller
from offboard.formation import bearing_error, bearings
from offboard.formation_file import load_formation

ROOT = Path(__file__).resolve().parents[1]
PROTECTED = dict(max_speed=5.0, max_accel=20.0, observer_arg_limit=3.0)


def formation(name):
    return load_formation(ROOT / "configs" / "formations" / f"{name}.yaml")


def simulate(F, law, gains, p0, T, dt, v0=None, disturbance=None, blowup=1e6, record=None):
    """Leaders fly at constant v0; followers obey v' = u (+ disturbance(t)), u held over each
    step (ZOH), integrated with RK4. ``p0`` (..., n, d): leading axes are independent runs (the
    controller is batched over them). Returns dict(error = worst total bearing error at T,
    umax, blew_up, t_end, p); ``record(k, ctl, v_f)`` is called after every controller step with
    the followers' velocities the step was given."""
    E = EdgeSet.for_agents(F)
    fi, d = F.follower_idx, F.dim
    v0 = np.zeros(d) if v0 is None else np.asarray(v0, float)
    p = np.array(p0, float)
    v = np.zeros_like(p)
    v[..., F.leader_idx, :] = v0
    ctl = make_controller(law, E, gains, batch_shape=p.shape[:-2])
    ctl.reset(v[..., fi, :])
    umax, t = 0.0, 0.0
    for k in range(int(round(T / dt))):
        t = k * dt
        g, valid = E.measured_from_positions(p)
        u = ctl.step(dt, g, valid, v[..., fi, :], v0, np.zeros(d))
        if record is not None:
            record(k, ctl, v[..., fi, :])
        umax = max(umax, float(np.max(np.abs(u))))
        if not np.all(np.isfinite(u)) or umax > blowup:
            return dict(error=np.inf, umax=umax, blew_up=True, t_end=t, p=p)
        a = np.zeros_like(p)
        a[..., fi, :] = u + (0.0 if disturbance is None else disturbance(t))

        def f(x):  # (p, v) -> (v, a); a is held over the step
            return np.stack([x[1], a])

        x = np.stack([p, v])
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        p, v = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    g_all, _ = bearings(p, F.edges)
    return dict(error=float(np.max(bearing_error(g_all, F.bearings))), umax=umax, blew_up=False, t_end=t, p=p)


def perturbed_start(F, scale, seed, centre=None):
    rng = np.random.default_rng(seed)
    p = F.target().copy()
    fi = F.follower_idx
    if centre is None:
        p[fi] += rng.uniform(-scale, scale, (fi.size, F.dim))
    else:
        p[fi] = centre + rng.uniform(-scale, scale, (fi.size, F.dim))
    return p


# Bound: total bearing error sum_k |g_k - g*_k| < 1e-3 (over all m undirected edges).
@pytest.mark.parametrize("name,law,T,dt", [
    ("cube", "ndo_backstepping", 5.0, 2e-3),
    ("pentagon", "ndo_backstepping", 7.0, 2e-3),
    ("cube", "bearing_pd", 15.0, 5e-3),
    ("pentagon", "bearing_pd", 15.0, 5e-3),
])
def test_closed_loop_converges(name, law, T, dt):
    F = formation(name)
    out = simulate(F, law, {}, perturbed_start(F, 0.5, seed=3), T=T, dt=dt)
    assert not out["blew_up"]
    assert out["error"] < 1e-3, out["error"]


def test_closed_loop_tracks_moving_leaders_with_disturbance():
    # Case-2-like: leaders at v0 = (1, 1, 1), constant input disturbance on the followers.
    # The observer learns it (|Ehat - d| < 1e-6 after 1 s); bearing error < 1e-3 at 6 s.
    F = formation("cube")
    dist = np.array([1.0, -1.0, 0.5])
    est = []
    out = simulate(F, "ndo_backstepping", {}, perturbed_start(F, 0.5, seed=4), T=6.0, dt=2e-3,
                   v0=[1.0, 1.0, 1.0], disturbance=lambda t: dist,
                   record=lambda k, ctl, v_f: est.append(np.max(np.abs(ctl.E_hat - dist))))
    assert est[0] == pytest.approx(1.0)  # Ehat(0) = 0
    assert max(est[500:]) < 1e-6
    assert out["error"] < 1e-3, out["error"]


@pytest.mark.parametrize("literal_variant", [{"observer_hold": "zoh"}, {"observer_input": "filtered"}])
def test_protection_converges_where_literal_law_blows_up(literal_variant):
    # Followers scattered over a 10 m box. The literal law with a held velocity measurement or
    # with the paper's filtered observer input u^f escapes within 10 ms; the same law with
    # protection (max speed 5 m/s, max accel 20 m/s^2, sinh argument limit 3) converges.
    F = formation("cube")
    p0 = perturbed_start(F, 5.0, seed=1, centre=2.0)
    literal = simulate(F, "ndo_backstepping", literal_variant, p0, T=0.5, dt=5e-3)
    assert literal["blew_up"] and literal["t_end"] < 0.05, literal
    safe = simulate(F, "ndo_backstepping", dict(PROTECTED, **literal_variant), p0, T=8.0, dt=5e-3)
    assert not safe["blew_up"]
    assert safe["umax"] <= 20.0 + 1e-9
    assert safe["error"] < 1e-2, safe["error"]


def test_protected_equals_literal_while_no_limit_is_active():
    F = formation("pentagon")
    p0 = perturbed_start(F, 0.3, seed=5)
    limits = dict(max_speed=100.0, max_accel=1000.0, observer_arg_limit=3.0)
    trace = {"lit": [], "prot": []}
    for key, gains in (("lit", {}), ("prot", limits)):
        def rec(k, ctl, v_f, key=key):
            assert not np.any(ctl.saturated) and not np.any(ctl.alpha_saturated)
            # the observer's sinh arguments at this step: m2 (vhat - v) and m4 Ehat / r
            a = max(np.max(np.abs(2.0 * (ctl.v_hat - v_f))), np.max(np.abs(2.0 * ctl.E_hat / 100)))
            assert a < 2.5  # the argument limit (3 - margin 0.5) is never approached
            trace[key].append(np.concatenate([ctl.u.ravel(), ctl.E_hat.ravel(), ctl.alpha.ravel()]))
        simulate(F, "ndo_backstepping", gains, p0, T=1.0, dt=2e-3, record=rec)
    lit, prot = np.array(trace["lit"]), np.array(trace["prot"])
    assert np.max(np.abs(lit[:, :8])) > 10  # a real transient, not a trivial run
    assert np.max(np.abs(lit - prot)) <= 1e-12
