"""``engine: batch``: a task through the compiled batch simulator (offboard/batch, numba).

The compiled kernel computes its own bearings, so only what it models is accepted: the laws
ndo_backstepping and bearing_pd, and bearing noise as offboard.batch draws it (g + sigma z,
renormalised; z counter-based normals from the task's seed: to first order the same per-axis
tangent noise as the camera model's). Dropout, field of view, range and a slower camera need the
numpy engine (``BATCH_UNSUPPORTED``); the spec loader rejects them with the field's line.
"""

from __future__ import annotations

import importlib

import numpy as np

BATCH_LAWS = ("ndo_backstepping", "bearing_pd")
# parameter -> the only value the compiled engine models
BATCH_UNSUPPORTED = {"dropout": 0.0, "fov_half_angle_deg": None, "range_m": None, "camera_rate_hz": None}


def batch_available() -> str | None:
    """None if offboard.batch imports, else why not."""
    try:
        importlib.import_module("offboard.batch")
    except Exception as exc:  # numba missing or broken: say so in the spec error
        return f"{type(exc).__name__}: {exc}"
    return None


def task_noise_seed(seeds) -> int:
    """One noise seed per task, from its runs' seeds (the partition is the spec's, so fixed)."""
    state = np.random.SeedSequence([int(s) for s in seeds]).generate_state(2, np.uint32)
    return (int(state[0]) << 32) | int(state[1])


def simulate_batch(task):
    """The task through offboard.batch.simulate: (SimResult, valid fraction (B,) = 1)."""
    from ..batch import BearingNoise, NoisyBearings, simulate
    from ..control import EdgeSet, make_controller
    from ..core.motion import LeaderVelocity
    from ..core.plants import build_plant
    from .task import random_start

    f = task.formation
    edges = EdgeSet.for_agents(f)
    B = task.size
    sigma = {float(s) for s in task.camera["noise_deg"]}
    if len(sigma) != 1:  # group_key puts one noise level in a batch task
        raise ValueError(f"engine batch: one noise level per task, got {sorted(sigma)}")
    p0 = np.stack([random_start(f, s, task.spread, task.min_separation) for s in task.seeds])
    ctrl = make_controller(task.law, edges, task.gains, batch_shape=(B,))
    noise = float(np.radians(sigma.pop()))
    if noise > 0:
        ctrl = NoisyBearings(ctrl, BearingNoise(noise, task_noise_seed(task.seeds)))
    plant = build_plant({**task.plant, "disturbance": None if task.disturbance == "none" else task.disturbance})
    v0 = LeaderVelocity(tuple([task.leader_speed / np.sqrt(f.dim)] * f.dim))
    res = simulate(f, plant, ctrl, edges, v0, p0, None, dt=task.dt, duration=task.duration,
                   control_period=task.control_period, log_interval=task.log_interval, parallel=False)
    return res, np.ones(B)
