"""The model the PX4 law's gains were chosen with (docs/algorithm.md C9b): the square's followers
behind PX4's velocity loop (0.15 s transport delay + 0.35 s first-order lag: the identified 0.5-0.55 s
horizontally), every vehicle's true velocity = reported + an Ornstein-Uhlenbeck drift (0.2 m/s,
4 s: what PX4 SIH's estimate does in flight), leaders holding their estimate. Prints the median
follower-edge error over the second half and the minimum separation for each law/gain set.

    python benchmarks/px4_sitl/tune_model.py '[["bearing_plain", {"k": 3}], ["ndo_px4", {}]]'
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from offboard.control import EdgeSet, make_controller  # noqa: E402
from offboard.formation_file import load_formation  # noqa: E402

SQUARE = ROOT / "configs" / "drones" / "px4-sitl" / "square.yaml"


def run(law: str, gains: dict, seed: int = 0, T: float = 120.0, dt: float = 0.02, delay: float = 0.15,
        tau: float = 0.35, sig_v: float = 0.2, tau_d: float = 4.0) -> tuple[float, float]:
    f = load_formation(SQUARE).embed_3d().to_frame("ned")
    rng = np.random.default_rng(seed)
    edges = EdgeSet.for_agents(f)
    g = dict(gains)
    if law == "ndo_px4":
        g["mode"] = "velocity"
    ctrl = make_controller(law, edges, g)
    target = f.target()
    fi, li = edges.agent_idx, np.asarray(f.leader_idx)
    p = target.copy()
    p[fi] += np.array([[-3.0, 3.0, 0.0], [-4.0, -3.0, 0.0]])
    v_rep, d = np.zeros((f.n, 3)), np.zeros((f.n, 3))
    buf = [np.zeros((fi.size, 3))] * (int(delay / dt) + 1)
    a = np.exp(-dt / tau_d)
    e0 = target[f.edges[:, 1]] - target[f.edges[:, 0]]
    g0 = e0 / np.linalg.norm(e0, axis=1, keepdims=True)
    fe = ~(np.isin(f.edges[:, 0], li) & np.isin(f.edges[:, 1], li))
    errs, minsep = [], np.inf
    for k in range(int(T / dt)):
        d = a * d + np.sqrt(1 - a * a) * sig_v * rng.standard_normal((f.n, 3))
        gm, valid = edges.measured_from_positions(p)
        ctrl.step(dt, gm, valid, v_rep[fi], np.zeros((fi.size, 3)), np.zeros((fi.size, 3)))
        buf.append(np.asarray(ctrl.velocity_command).copy())
        v_rep[fi] += dt / tau * (buf.pop(0) - v_rep[fi])
        v_rep[li] += dt / tau * (-(p[li] - target[li]) - v_rep[li])
        p += dt * (v_rep + d)
        iu = np.triu_indices(f.n, 1)
        minsep = min(minsep, float(np.min(np.linalg.norm(p[iu[0]] - p[iu[1]], axis=1))))
        if k * dt >= T / 2:
            e = p[f.edges[:, 1]] - p[f.edges[:, 0]]
            gg = e / np.linalg.norm(e, axis=1, keepdims=True)
            errs.append(float(np.linalg.norm(gg - g0, axis=1)[fe].sum()))
    return float(np.median(errs)), minsep


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    cands = json.loads(argv[0]) if argv else [["bearing_plain", {"k": 3}], ["ndo_px4", {}]]
    for law, gains in cands:
        res = [run(law, gains, seed=s) for s in range(3)]
        print(f"{law} {gains}: follower-edge error {[round(r[0], 3) for r in res]}, "
              f"min separation {[round(r[1], 2) for r in res]}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
