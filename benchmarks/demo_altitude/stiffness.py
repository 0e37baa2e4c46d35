"""Why the demo cube's lower layer sags: the bearing-only stiffness of the cube's edge set.

    python benchmarks/demo_altitude/stiffness.py [--duration 40] [--bias 0.05]

Prints, for each formation file:
1. the linearised stiffness of the bearing term b_i = sum_j P_gij (g_ij - g*_ij) at the target
   (db/dp_f = -K, K = sum over edges of P_g*ij / rho*_ij, i.e. the distance-weighted bearing
   Laplacian's follower block), its smallest eigenvalues and the weakest mode;
2. the static compliance: the displacement a constant velocity bias d on every follower causes
   with the plain law (k1 K delta = d), for a 0.05 m/s vertical bias;
3. a closed loop of the demo's followers as the daemons fly them (50 Hz, the real controllers,
   PX4's velocity loop as a 0.5 s first-order lag, leaders at v0 = 0.5 m/s north, demo start:
   followers at 5 m, 2-4 m off, the shape's lowest vehicle at 3 m), with and without a
   constant hidden vertical velocity bias (PX4's estimate error: the vehicle flies its estimate);
   the lower layer's altitude error after --duration s.
Noise-free, no I/O; a few seconds of CPU.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from offboard.control import EdgeSet, make_controller
from offboard.core.layout import lift
from offboard.formation import bearings
from offboard.formation_file import load_formation

ROOT = Path(__file__).resolve().parents[2]


def stiffness(f_ned):
    """(3 nf, 3 nf) K with db_f = -K dp_f at the target (leaders fixed)."""
    p = f_ned.target()
    pairs, g_star = f_ned.directed()
    fidx = list(f_ned.follower_idx)
    K = np.zeros((3 * len(fidx), 3 * len(fidx)))
    for (i, j), g in zip(pairs, g_star):
        if i not in fidx:
            continue
        P = (np.eye(3) - np.outer(g, g)) / np.linalg.norm(p[j] - p[i])
        a = fidx.index(i)
        K[3 * a:3 * a + 3, 3 * a:3 * a + 3] += P
        if j in fidx:
            c = fidx.index(j)
            K[3 * a:3 * a + 3, 3 * c:3 * c + 3] -= P
    return K


def closed_loop(f_ned, law, duration, bias_down, lowest=3.0, seed=1, tau=0.5, dt=0.02, leader_dz=0.0,
                estimate=None, gains=None, layer_start=False):
    """Followers' final altitude error (m, + = too low) vs the shape lifted to ``lowest`` (the
    leaders' reference); ``leader_dz``: the second leader flies that much lower (m), as PX4's
    per-vehicle height-estimate error makes it. ``estimate``: a sim_bridge EstimateParams: every
    vehicle flies its estimate as in the built-in simulator (followers' true velocity = reported -
    velocity bias; leaders hold their reference in estimate, so truly sit off by the position
    bias incl. the EKF origin error)."""
    shape = lift(f_ned.target(), lowest)
    rng = np.random.default_rng(seed)
    p = shape.copy()
    fidx, lidx = f_ned.follower_idx, f_ned.leader_idx
    for k in fidx:  # the demo's start: at 5 m, 2-4 m off horizontally
        r, phi = rng.uniform(2, 4), rng.uniform(0, 2 * math.pi)
        p[k] = shape[k] + [r * math.cos(phi), r * math.sin(phi), 0.0]
        p[k, 2] = shape[k, 2] - rng.uniform(0.0, 1.0) if layer_start else -5.0
    p[lidx[-1], 2] += leader_dz
    edges = EdgeSet.for_agents(f_ned)
    ctrl = make_controller(law, edges, gains)
    model = None
    if estimate is not None:
        from sim_bridge.estimator import EstimateModel
        model = EstimateModel(f_ned.n, estimate, np.random.default_rng(seed))
    ref = shape[lidx].copy()
    pairs = np.stack([edges.agent_idx[edges.observer], edges.neighbour], axis=1)
    v0 = np.array([0.5, 0.0, 0.0])
    v_rep = np.zeros((len(fidx), 3))                      # PX4's reported (estimated) velocity
    bias = np.zeros((len(fidx), 3))
    bias[:, 2] = bias_down                                # true = reported + bias (NED, + = down)
    lowest_alt = np.inf
    for _ in range(int(round(duration / dt))):
        g, _ = bearings(p, pairs)
        ctrl.step(dt, g, np.ones(len(pairs), bool), v_rep, v0, np.zeros(3))
        sp = ctrl.velocity_command
        v_rep = v_rep + (dt / tau) * (sp - v_rep)
        ref += dt * v0
        if model is not None:
            model.update(dt)
            pb, vb = model.bias()
            p[fidx] += dt * (v_rep + bias - vb[fidx])
            p[lidx] = ref - pb[lidx]
        else:
            p[fidx] += dt * (v_rep + bias)
            p[lidx] = ref
        lowest_alt = min(lowest_alt, float(-p[fidx, 2].max()))
    target = shape + (ref[0] - shape[lidx[0]])
    if estimate is not None:
        return p[fidx, 2] - target[fidx, 2], lowest_alt
    return p[fidx, 2] - target[fidx, 2], np.abs(p[fidx] - target[fidx]).max()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--bias", type=float, default=0.05, help="hidden vertical velocity bias, m/s down")
    ap.add_argument("--seeds", type=int, default=0, help="also fly this many seeds with the estimate model")
    ap.add_argument("--leader-dz", type=float, default=1.0, help="second leader this much lower, m")
    ap.add_argument("formations", nargs="*", default=["configs/formations/cube.yaml",
                                                        "configs/formations/cube_braced.yaml"])
    a = ap.parse_args()
    for path in a.formations:
        path = ROOT / path
        if not path.is_file():
            continue
        f = load_formation(path).to_frame("ned")
        ids = [f.ids[k] for k in f.follower_idx]
        K = stiffness(f)
        w, V = np.linalg.eigh(0.5 * (K + K.T))
        print(f"\n== {path.relative_to(ROOT)}: {f.m} edges; followers {ids}")
        print(f"eigenvalues of K (1/m): {np.round(w[:4], 4)} ... {w[-1]:.3f}")
        mode = V[:, 0].reshape(-1, 3)
        mode *= np.sign(mode[np.abs(mode).argmax() // 3, np.abs(mode).argmax() % 3])
        print("weakest mode (n, e, d per follower): " + ", ".join(
            f"{i}: {np.round(m, 2).tolist()}" for i, m in zip(ids, mode)))
        k1 = 3.0
        print(f"slowest bearing mode with k1 = {k1:g}: time constant 1/(k1 lambda_min) = {1 / (k1 * w[0]):.1f} s")
        for ax, name in enumerate(("north", "east", "down")):
            d = np.tile(np.eye(3)[ax] * a.bias, len(ids))
            delta = np.linalg.solve(k1 * K, d).reshape(-1, 3)
            print(f"static offset for {a.bias:g} m/s {name:5s} on every follower (linear, plain law k1 = 3): "
                  f"down " + ", ".join(f"{i}: {x:+.2f}" for i, x in zip(ids, delta[:, 2]))
                  + f" m; largest |offset| {np.abs(delta).max():.2f} m")
        for law in ("bearing_plain", "ndo_px4"):
            for b in (0.0, a.bias, -a.bias):
                dz, worst = closed_loop(f, law, a.duration, b)
                print(f"closed loop {law:13s} bias {b:+.2f} m/s down, t = {a.duration:g} s: altitude error "
                      f"(+ = low) " + ", ".join(f"{i}: {x:+.2f}" for i, x in zip(ids, dz)) + f" m; worst |dp| {worst:.2f} m")
            for dz in (a.leader_dz, -a.leader_dz):
                dzs, worst = closed_loop(f, law, a.duration, 0.0, leader_dz=dz)
                print(f"closed loop {law:13s} leader {ids and f.ids[f.leader_idx[-1]]} {dz:+.1f} m lower: altitude error "
                      f"(+ = low) " + ", ".join(f"{i}: {x:+.2f}" for i, x in zip(ids, dzs)) + f" m; worst |dp| {worst:.2f} m")

    if a.seeds:
        from sim_bridge.estimator import EstimateParams
        print(f"\n== with the built-in simulator's estimate-error model (EstimateParams()), {a.seeds} seeds, "
              f"{a.duration:g} s: lower layer's altitude error (mean of its 4, + = low) per seed; lowest altitude")
        for path in a.formations:
            f = load_formation(ROOT / path).to_frame("ned")
            low = [k for k, i in enumerate(f.ids[j] for j in f.follower_idx) if i in (5, 6, 7, 8)]
            for law, gains in (("bearing_plain", None), ("ndo_px4", None), ("ndo_px4", {"kw": 0.0})):
                errs, lows = [], []
                for seed in range(a.seeds):
                    dz, lo = closed_loop(f, law, a.duration, 0.0, seed=seed, estimate=EstimateParams(), gains=gains)
                    errs.append(float(np.mean(dz[low])))
                    lows.append(lo)
                tag = law + ("" if not gains else " " + ",".join(f"{k}={v:g}" for k, v in gains.items()))
                print(f"{path:38s} {tag:18s} error " + " ".join(f"{e:+.2f}" for e in errs)
                      + f" m (mean {np.mean(errs):+.2f}, worst {max(errs):+.2f}); lowest {min(lows):.2f} m")


if __name__ == "__main__":
    main()
