"""The PX4 law (ndo_px4): integral action removes a drift that the plain law cannot, the observer
learns a loop mismatch, limits hold; closed loop on a lagged velocity loop with a hidden drift."""

from pathlib import Path

import numpy as np
import pytest

from offboard.control import EdgeSet, PX4LawGains, make_controller
from offboard.formation_file import load_formation

ROOT = Path(__file__).resolve().parents[1]
SQUARE = ROOT / "configs" / "drones" / "px4-sitl" / "square.yaml"


def fly(law, gains, drift, seconds=60.0, dt=0.02, tau=0.5, setpoint="velocity"):
    """Followers of the square behind a first-order velocity loop (time constant tau) that flies a
    *reported* velocity; the true velocity is reported + drift (the estimate bias PX4 flies on)."""
    f = load_formation(SQUARE).embed_3d().to_frame("ned")
    edges = EdgeSet.for_agents(f)
    g = dict(gains)
    if law == "ndo_px4":
        g["mode"] = setpoint
    ctrl = make_controller(law, edges, g)
    target = f.target()
    fi = edges.agent_idx
    p = target.copy()
    p[fi] += np.array([[-3.0, 3.0, 0.5], [-4.0, -3.0, -0.5]])
    v_rep = np.zeros((fi.size, 3))
    errs = []
    for k in range(int(seconds / dt)):
        gm, valid = edges.measured_from_positions(p)
        u = ctrl.step(dt, gm, valid, v_rep, np.zeros_like(v_rep), np.zeros_like(v_rep))
        if setpoint == "velocity":
            v_rep = v_rep + dt / tau * (ctrl.velocity_command - v_rep)
        else:
            v_rep = v_rep + dt * (u - 1.0 * v_rep)  # SIH-like drag 1/s
        p[fi] += dt * (v_rep + drift)
        errs.append(np.max(np.linalg.norm(p[fi] - target[fi], axis=1)))
    return np.array(errs)


DRIFT = np.array([[0.25, -0.15, 0.1], [-0.2, 0.2, -0.1]])


def test_integral_action_removes_the_hidden_drift_the_plain_law_keeps():
    plain = fly("bearing_plain", {"k": 3.0}, DRIFT)
    px4 = fly("ndo_px4", {"k1": 3.0, "ki": 0.6, "tau_loop": 0.5, "k2": 2.0}, DRIFT)
    assert np.median(plain[-500:]) > 0.2  # the plain law's offset: about drift / (k lambda / range)
    assert np.median(px4[-500:]) < 0.05
    assert np.median(px4[-500:]) < np.median(plain[-500:]) / 4


def test_without_integral_and_drift_observer_the_px4_law_keeps_the_offset_too():
    bare = fly("ndo_px4", {"k1": 3.0, "ki": 0.0, "kw": 0.0}, DRIFT)
    assert np.median(bare[-500:]) > 0.2
    rate_only = fly("ndo_px4", {"k1": 3.0, "ki": 0.0, "kw": 0.8}, DRIFT)
    assert np.median(rate_only[-500:]) < 0.5 * np.median(bare[-500:])  # the bearing rates reveal the drift


def test_bearing_rates_give_the_true_velocity():
    """w_hat = v_true - v_reported from the bearing rates to the leaders alone, with the desired
    ranges; a neighbouring follower's motion does not enter it (no mutual positive feedback)."""
    f = load_formation(SQUARE).embed_3d().to_frame("ned")
    edges = EdgeSet.for_agents(f)
    assert edges.range_star is not None and np.allclose(sorted(set(np.round(edges.range_star, 6))), [4.0, 32 ** 0.5])
    ctrl = make_controller("ndo_px4", edges, {"kw": 1.0, "ki": 0.0, "rate_tau": 0.05, "d_max": 5.0})
    target = f.target()
    fi = edges.agent_idx
    v_true = np.array([[0.3, -0.2, 0.1], [0.0, 0.0, 0.0]])
    v_rep = np.array([[0.1, 0.0, 0.0], [0.0, 0.0, 0.0]])
    dt = 0.01
    p = target.copy()
    for _ in range(100):
        g, valid = edges.measured_from_positions(p)
        ctrl.step(dt, g, valid, v_rep, np.zeros((2, 3)))
        p[fi] += dt * v_true
    assert np.allclose(ctrl.w_hat[0], v_true[0] - v_rep[0], atol=0.02)
    assert np.linalg.norm(ctrl.w_hat[1]) < 1e-6  # the still follower ignores its moving neighbour


def test_acceleration_mode_with_the_observer_rejects_drag_and_drift():
    px4 = fly("ndo_px4", {"k1": 3.0, "ki": 0.6, "k2": 2.0}, DRIFT, setpoint="acceleration")
    assert np.median(px4[-500:]) < 0.05
    # without the integral and the drift observer, the sinh observer alone still takes out part of
    # SIH's drag: measured 0.44 m with it, 0.59 m without
    bare = {"k1": 3.0, "ki": 0.0, "kw": 0.0, "k2": 2.0}
    with_obs = fly("ndo_px4", bare, DRIFT, setpoint="acceleration")
    without = fly("ndo_px4", dict(bare, use_observer=False), DRIFT, setpoint="acceleration")
    assert np.median(with_obs[-500:]) < 0.85 * np.median(without[-500:])


def test_limits_and_invalid_bearings():
    g_star = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    edges = EdgeSet(np.array([0]), np.zeros(2, int), np.arange(1, 3), g_star)
    ctrl = make_controller("ndo_px4", edges, {"k1": 50.0, "max_speed": 2.0, "max_accel": 1.0, "d_max": 0.02})
    far = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    for _ in range(500):
        u = ctrl.step(0.02, far, np.ones(2, bool), np.zeros((1, 3)), np.zeros((1, 3)))
        assert np.linalg.norm(u) <= 1.0 + 1e-9
        assert np.linalg.norm(ctrl.velocity_command) <= 2.0 + 1e-9
    assert np.allclose(ctrl.d_hat, 0.0)  # far from the formation: no integral wind-up
    near = np.array([[np.cos(0.05), np.sin(0.05), 0.0], [0.0, 1.0, 0.0]])
    for _ in range(500):
        ctrl.step(0.02, near, np.ones(2, bool), np.zeros((1, 3)), np.zeros((1, 3)))
    assert np.linalg.norm(ctrl.d_hat) == pytest.approx(0.02)  # integrates near it, bounded by d_max
    frozen = ctrl.d_hat.copy()
    ctrl.step(0.02, near, np.array([True, False]), np.zeros((1, 3)), np.zeros((1, 3)))
    assert np.allclose(ctrl.d_hat, frozen)  # one valid edge: the integral does not move
    ctrl.step(0.02, np.full((2, 3), np.nan), np.zeros(2, bool), np.full((1, 3), np.nan), np.zeros((1, 3)))
    assert np.all(np.isfinite(ctrl.velocity_command)) and np.all(np.isfinite(ctrl.u))


def test_gains_are_validated():
    with pytest.raises(ValueError, match="tau_loop"):
        PX4LawGains(tau_loop=0.0)
    with pytest.raises(ValueError, match="mode"):
        PX4LawGains(mode="position")
