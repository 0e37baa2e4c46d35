"""The compiled daemon controllers (offboard/control/fast.py) against the numpy classes: every output
equal to 1e-9 over long scripted sequences (jittered dt, random masks, garbage bearings, NaN and
inf ages, NaN velocities, resets, holds, saturation), one compiled signature for daemon inputs,
and the numpy classes' errors."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from offboard.config import DAEMON_GAINS
from offboard.control import EdgeSet, make_controller
from offboard.control import fast_kernels as FK
from offboard.control.fast import FAST_LAWS, FastPX4NDO, make_fast_controller
from offboard.formation_file import load_formation

ROOT = Path(__file__).resolve().parents[1]
CUBE = ROOT / "configs" / "formations" / "cube.yaml"
LIMITS = {"max_speed": 3.0, "max_accel": 3.0}

OUTPUTS = {
    "ndo_px4": ["u", "velocity_command", "v_des", "vdes_dot", "E_hat", "d_hat", "w_hat", "g_dot", "n_valid",
                "saturated"],
    "ndo_backstepping": ["u", "alpha", "alphadot", "s", "u_law", "u_filtered", "velocity_command", "E_hat",
                         "v_hat", "n_valid", "saturated", "alpha_saturated"],
    "bearing_pd": ["u", "u_law", "g_dot", "n_valid", "saturated"],
    "bearing_plain": ["u", "velocity_command", "n_valid", "saturated"],
}

CASES = [
    ("ndo_px4", {}),
    ("ndo_px4", {"mode": "acceleration", "predict_ahead_s": 0.05}),
    ("ndo_px4", {"kw": 0.0, "use_observer": False, "max_speed": None, "observer_arg_limit": None}),
    ("ndo_backstepping", {}),
    ("ndo_backstepping", {"observer_input": "filtered", "observer_hold": "zoh", "filter_order": 3}),
    ("ndo_backstepping", {"max_speed": None, "max_accel": None}),
    ("bearing_pd", {}),
    ("bearing_pd", {"max_accel": None}),
    ("bearing_plain", {}),
    ("bearing_plain", {"max_speed": None}),
]


def daemon_gains(law: str, extra: dict) -> dict:
    g = dict(DAEMON_GAINS[law])
    g.update({k: v for k, v in LIMITS.items() if law != "bearing_pd" or k == "max_accel"})
    g.update(extra)
    return g


def cube_edges(agent: int) -> EdgeSet:
    """A cube follower's edges; agent -8: follower 8 with every neighbour marked a leader (the cube has
    no follower with two leader neighbours, which the ndo_px4 drift estimate needs)."""
    edges = EdgeSet.for_agents(load_formation(CUBE).embed_3d().to_frame("ned"), [abs(agent)])
    return replace(edges, to_leader=np.ones(edges.m, bool)) if agent < 0 else edges


def script(edges: EdgeSet, n: int, seed: int):
    """(kind, args) events: steps with the daemon's argument kinds and resets, as a daemon sees them."""
    rng = np.random.default_rng(seed)
    m = edges.m
    valid = np.ones(m, bool)
    v = np.zeros(3)
    far = 1.0
    bias = np.zeros((m, 3))
    for k in range(n):
        if k % 250 == 120:
            yield "reset", (None if k % 500 == 120 else np.array([v]),)
        if k % 300 == 50:
            far = rng.choice([0.02, 1.0, 4.0])  # near the formation (integration on) or far (saturation)
            bias = rng.normal(scale=0.1, size=(m, 3))
        hold = 400 <= k % 700 < 440  # a bearing hold: nothing valid for a while, then a restart
        flip = rng.random(m) < 0.08
        valid = np.where(flip, ~valid, valid)
        g = edges.g_star + bias + far * rng.normal(size=(m, 3)) * np.array([1.0, 1.0, 0.5])
        g = g / np.linalg.norm(g, axis=1, keepdims=True)
        bad = rng.random(m)
        g[bad < 0.02] = np.nan
        g[(bad >= 0.02) & (bad < 0.04)] *= 3.0  # far from unit length: sanitised away
        age = rng.uniform(-0.05, 0.6, m)
        age[rng.random(m) < 0.1] = np.nan
        age[rng.random(m) < 0.05] = np.inf
        v = 0.95 * v + rng.normal(scale=0.15, size=3)
        v_in = v.copy()
        if rng.random() < 0.01:
            v_in[rng.integers(3)] = np.nan
        v0 = np.array([0.5 * np.sin(0.01 * k), 0.3, 0.0])
        v0_dot = np.array([0.005 * np.cos(0.01 * k), 0.0, 0.0])
        base = (0.02, 0.01, 0.04)[(k // 500) % 3]  # lasting changes of rate: the filter re-designs
        dt = base * rng.uniform(0.5, 2.0) if k % 40 else base
        yield "step", (dt, g, (valid & ~hold) if k % 97 else None, v_in[None], v0[None], v0_dot[None],
                       age if k % 89 else None)


@pytest.mark.parametrize("law,extra,agent", [c + (8,) for c in CASES] + [
    ("ndo_px4", {}, 5), ("ndo_backstepping", {}, 5), ("ndo_px4", {}, -8), ("ndo_px4", {"mode": "acceleration"}, -8)])
def test_fast_equals_numpy(law, extra, agent):
    edges = cube_edges(agent)
    gains = daemon_gains(law, extra)
    ref = make_controller(law, edges, gains)
    fast = make_fast_controller(law, edges, gains)
    assert type(fast) is FAST_LAWS[law][0]
    got = {name: ([], []) for name in ["returned"] + OUTPUTS[law]}
    for kind, args in script(edges, 2100, seed=abs(agent)):
        if kind == "reset":
            ref.reset(*args)
            fast.reset(*args)
            continue
        dt, g, valid, v, v0, v0_dot, age = args
        got["returned"][0].append(fast.step(dt, g, valid, v, v0, v0_dot, age=age).copy())
        got["returned"][1].append(ref.step(dt, g, valid, v, v0, v0_dot, age=age).copy())
        for name in OUTPUTS[law]:
            got[name][0].append(np.array(getattr(fast, name)))
            got[name][1].append(np.array(getattr(ref, name)))
    for name, (a, b) in got.items():
        a, b = np.array(a, float), np.array(b, float)
        assert a.shape == b.shape == (2100,) + b.shape[1:], name
        bad = ~np.isclose(a, b, rtol=0, atol=1e-9, equal_nan=True)
        assert not bad.any(), f"{law} {name}: first differs at step {np.argwhere(bad)[0][0]}, max |diff| {np.nanmax(np.abs(a - b)):.3g}"
    sat = np.array(got["saturated"][1]).any(axis=-1)
    if gains.get("max_accel") is not None:
        assert 0 < sat.sum() < sat.size  # the limit was reached, and not always
    if law == "ndo_px4":  # the integral was active, and saturated at times
        d_hat = np.linalg.norm(np.array(got["d_hat"][1])[:, 0], axis=-1)
        assert d_hat.max() > 0.03
        w_hat = np.linalg.norm(np.array(got["w_hat"][1])[:, 0], axis=-1)
        assert (agent < 0) == (w_hat.max() > 0.1)  # the drift estimate ran where two leaders are seen


@pytest.mark.parametrize("law", list(FAST_LAWS))
def test_daemon_attributes_match(law):
    """The daemon reads E_hat, velocity_command and alpha only where they exist (hasattr)."""
    edges = cube_edges(8)
    ref, fast = make_controller(law, edges, daemon_gains(law, {})), make_fast_controller(law, edges, daemon_gains(law, {}))
    for name in ("E_hat", "velocity_command", "alpha"):
        assert hasattr(fast, name) == hasattr(ref, name), name


@pytest.mark.parametrize("law", list(FAST_LAWS))
def test_one_compiled_signature_for_daemon_inputs(law):
    """Whatever the daemon passes (valid or not, age or none, views, read-only arrays), the kernel
    is never compiled again in flight: one signature."""
    edges = cube_edges(8)
    fast = make_fast_controller(law, edges, daemon_gains(law, {}))
    kernel = {"ndo_px4": FK.px4_step, "ndo_backstepping": FK.backstepping_step, "bearing_pd": FK.pd_step,
              "bearing_plain": FK.plain_step}[law]
    before = len(kernel.signatures)
    g = np.broadcast_to(edges.g_star, edges.g_star.shape)  # read-only
    v = np.zeros((4, 3))[1:2]
    fast.step(0.02, g, None, v, [[0.0, 0.0, 0.0]], np.zeros((1, 3)), age=None)
    fast.step(0.02, list(map(list, edges.g_star)), [True] * edges.m, v, v, v, age=[0.1] * edges.m)
    fast.step(0.02, edges.g_star.astype(np.float32), np.ones(edges.m, int), v, v, v, age=np.zeros(edges.m, int))
    assert len(kernel.signatures) == before == 1


def test_errors_as_numpy():
    edges = cube_edges(8)
    fast = make_fast_controller("ndo_px4", edges, daemon_gains("ndo_px4", {}))
    g = edges.g_star.copy()
    with pytest.raises(ValueError, match="dt: must be > 0"):
        fast.step(0.0, g, None, np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"v: cannot broadcast shape \(2, 3\)"):
        fast.step(0.02, g, None, np.zeros((2, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="no batch axes"):
        FastPX4NDO(edges, batch_shape=(4,))
    # batch axes or a law without a compiled twin: the numpy class
    assert type(make_fast_controller("ndo_px4", edges, {}, batch_shape=(4,))).__name__ == "PX4NDOController"
    assert type(make_fast_controller("bearing_based_reference", edges)).__name__ == "BearingBasedReference"
    with pytest.raises(ValueError, match="unknown gain 'k9'"):
        make_fast_controller("ndo_px4", edges, {"k9": 1.0})


def test_butterworth_designs_bounded_over_rate_changes():
    """A filter whose rate keeps changing (100 rates, each long enough to re-design) keeps at most
    MAX_DESIGNS designs."""
    from offboard.control.filters import MAX_DESIGNS

    edges = cube_edges(8)
    ref = make_controller("ndo_backstepping", edges, daemon_gains("ndo_backstepping", {}))
    z = np.zeros((1, 3))
    for rate in range(100):
        for _ in range(150):
            ref.step(0.05 + 1e-3 * rate if rate % 2 else 0.02, edges.g_star, None, z, z, z)
    assert len(ref.filter._designs) == MAX_DESIGNS


@pytest.mark.parametrize("order", range(1, 9))
def test_compiled_butterworth_design(order):
    """The compiled design (re-run at every new dt) equals filters.butter_lowpass_sos (itself
    scipy.signal.butter's, tests/test_control_filters.py), steady state included."""
    from offboard.control.filters import butter_lowpass_sos, sos_steady_state

    for fs in (20.0, 50.0, 1000.0):
        for cutoff in (0.1, 2.0, 0.2 * fs, 0.45 * fs):
            ref = butter_lowpass_sos(order, cutoff, fs)
            sos, zi = np.zeros(ref.shape), np.zeros((ref.shape[0], 2))
            FK.butter_lowpass_sos(order, cutoff, fs, sos)
            FK.sos_steady_state(sos, zi)
            np.testing.assert_allclose(sos, ref, rtol=1e-12, atol=1e-14, err_msg=f"{order} {cutoff} {fs}")
            np.testing.assert_allclose(zi, sos_steady_state(ref), rtol=1e-10, atol=1e-12)
