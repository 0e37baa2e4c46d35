"""The plain bearing-only velocity law (law: bearing_plain), the baseline flown on PX4."""

from pathlib import Path

import numpy as np
import pytest

from offboard.config import config_from_dict
from offboard.control import BearingPlain, EdgeSet, PlainGains, make_controller
from offboard.formation import project
from offboard.formation_file import load_formation

ROOT = Path(__file__).resolve().parents[1]
SQUARE = ROOT / "configs" / "drones" / "px4-sitl" / "square.yaml"


def test_velocity_command_is_v0_plus_k_sum_of_projected_desired_bearings():
    g_star = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    edges = EdgeSet(np.array([0]), np.zeros(2, int), np.arange(1, 3), g_star)
    ctrl = BearingPlain(edges, PlainGains(k=2.5, kv=1.5))
    g = np.array([[0.8, 0.6, 0.0], [0.0, 0.6, 0.8]])
    v0, v = np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.2, 0.0])
    u = ctrl.step(0.02, g, np.ones(2, bool), v[None], v0[None], np.zeros((1, 3)))
    expect = v0 - 2.5 * project(g, g_star).sum(axis=0)
    assert np.allclose(ctrl.velocity_command[0], expect)
    assert np.allclose(u[0], 1.5 * (expect - v))


def test_invalid_edges_contribute_nothing_and_limits_hold():
    g_star = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    edges = EdgeSet(np.array([0]), np.zeros(2, int), np.arange(1, 3), g_star)
    ctrl = BearingPlain(edges, PlainGains(k=100.0, max_speed=2.0, max_accel=1.0))
    g = np.array([[0.0, 1.0, 0.0], [np.nan, np.nan, np.nan]])
    u = ctrl.step(0.02, g, np.array([True, False]), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)))
    assert np.all(np.isfinite(ctrl.velocity_command))
    assert np.linalg.norm(ctrl.velocity_command[0]) == pytest.approx(2.0)
    assert np.linalg.norm(u[0]) == pytest.approx(1.0)
    assert ctrl.velocity_command[0, 1] == pytest.approx(0.0)  # only the valid edge's direction (-x)


def test_single_integrators_converge_to_the_square():
    f = load_formation(SQUARE).embed_3d().to_frame("ned")
    edges = EdgeSet.for_agents(f)
    ctrl = make_controller("bearing_plain", edges, {"k": 3.0})
    target = f.target()
    p = target.copy()
    fi = edges.agent_idx
    p[fi] += np.array([[-3.0, 3.0, 1.0], [-4.0, -3.0, -1.0]])
    for _ in range(3000):
        g, valid = edges.measured_from_positions(p)
        ctrl.step(0.02, g, valid, np.zeros((fi.size, 3)), np.zeros((fi.size, 3)), np.zeros((fi.size, 3)))
        p[fi] += 0.02 * ctrl.velocity_command
    assert np.max(np.linalg.norm(p[fi] - target[fi], axis=1)) < 0.05


def test_drone_config_accepts_bearing_plain_and_names_a_bad_gain(tmp_path):
    doc = {"vehicle": {"id": 3, "sysid": 3, "url": "udpin://127.0.0.1:14542"}, "formation": str(SQUARE),
           "role": "follower", "control": {"law": "bearing_plain", "gains": {"k": 2.0}}}
    cfg = config_from_dict(doc, ".")
    assert cfg.control.controller_gains(cfg.limits)["k"] == 2.0
    doc["control"]["gains"] = {"kp": 1.0}
    with pytest.raises(Exception, match="kp"):
        config_from_dict(doc, ".")
