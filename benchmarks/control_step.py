"""CPU per control step of one follower, as the daemon calls it (offboard/daemon/flight.py ``tick``:
``step`` then ``E_hat``, ``velocity_command``, ``alpha``), for each law: the numpy class
(offboard/control/) against its compiled twin (offboard/control/fast.py), same inputs, same run.

Inputs: a cube follower's edges, the daemon's gains and limits, a recorded-like sequence of
bearings near the formation (noise, a few invalid edges, camera ages up to 40 ms), a reported
velocity, and a tick interval jittered around 20 ms as the daemon measures it (so ndo_backstepping's
Butterworth is re-designed at every step on both sides, as in the daemon). Interleaved
repeats, best of them, CPU time (time.process_time), so the load of a shared machine inflates
both sides alike. Also prints the compile or cache-load time of each kernel in this process.

    python benchmarks/control_step.py [--steps 2000] [--repeats 5] [--agent 8]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from offboard.config import DAEMON_GAINS  # noqa: E402
from offboard.control import EdgeSet, make_controller  # noqa: E402
from offboard.control.fast import FAST_LAWS, make_fast_controller  # noqa: E402
from offboard.formation_file import load_formation  # noqa: E402

LIMITS = {"max_speed": 3.0, "max_accel": 3.0}


def gains(law: str) -> dict:
    g = dict(DAEMON_GAINS[law])
    g.update({"max_accel": LIMITS["max_accel"]} if law == "bearing_pd" else LIMITS)
    return g


def inputs(edges: EdgeSet, n: int, seed: int = 1) -> list[tuple]:
    rng = np.random.default_rng(seed)
    m = edges.m
    out = []
    v = np.zeros(3)
    for k in range(n):
        g = edges.g_star + rng.normal(scale=0.03, size=(m, 3))
        g = g / np.linalg.norm(g, axis=1, keepdims=True)
        valid = rng.random(m) > 0.05
        age = rng.uniform(0.0, 0.04, m)
        v = 0.95 * v + rng.normal(scale=0.05, size=3)
        v0 = np.array([0.3, 0.1 * np.sin(0.01 * k), 0.0])
        out.append((0.02 * rng.uniform(0.9, 1.1), g, valid, v[None], v0[None], np.zeros((1, 3)), age))
    return out


def run(ctrl, seq) -> float:
    """CPU seconds for the daemon's calls over the sequence."""
    ctrl.reset(None)
    if hasattr(ctrl, "filter"):  # the daemon's tick interval never repeats: no design comes from the cache
        ctrl.filter._designs.clear()
    t0 = time.process_time()
    for dt, g, valid, v, v0, v0_dot, age in seq:
        ctrl.step(dt, g, valid, v, v0, v0_dot, age=age)
        getattr(ctrl, "E_hat", None)
        if hasattr(ctrl, "velocity_command"):
            getattr(ctrl, "alpha", None)
            ctrl.velocity_command
    return time.process_time() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--agent", type=int, default=8, help="cube follower id (8 has the most edges)")
    a = ap.parse_args()
    f = load_formation(ROOT / "configs" / "formations" / "cube.yaml").embed_3d().to_frame("ned")
    edges = EdgeSet.for_agents(f, [a.agent])
    seq = inputs(edges, a.steps)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; cube follower {a.agent}, "
          f"{edges.m} edges, {a.steps} steps x {a.repeats} repeats (best), CPU time")
    print(f"{'law':>17} {'numpy us/step':>14} {'compiled us/step':>17} {'ratio':>7} {'kernel ready s':>15}")
    for law in FAST_LAWS:
        ref = make_controller(law, edges, gains(law))
        t0 = time.process_time()
        fast = make_fast_controller(law, edges, gains(law))
        ready = time.process_time() - t0
        best_ref = best_fast = np.inf
        for _ in range(a.repeats):
            best_ref = min(best_ref, run(ref, seq))
            best_fast = min(best_fast, run(fast, seq))
        us_ref, us_fast = 1e6 * best_ref / a.steps, 1e6 * best_fast / a.steps
        print(f"{law:>17} {us_ref:14.1f} {us_fast:17.2f} {us_ref / us_fast:6.1f}x {ready:15.2f}")
    print(f"load average {os.getloadavg()[0]:.1f} at end; 'kernel ready': CPU to build the compiled "
          "controller (compile on a cold numba cache, load on a warm one)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
