"""One task of a sweep: a batch of runs sharing a formation, a law, its gains, a disturbance and the
leaders' speed, simulated in one call, reduced to one row of metrics per run. Pure computation:
a task and its result are plain picklable values, so a local process or a Dask worker runs it alike.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ..formation import Formation
from .spec import PER_RUN, RunPoint, SweepSpec, disturbance_label, expand, group_key

METRICS = ("success", "converged", "diverged", "collided", "settle_time", "steady_bearing_error",
           "final_bearing_error", "steady_velocity_error", "min_separation", "peak_u", "valid_fraction")


@dataclass(frozen=True)
class Task:
    formation: Formation
    law: str
    gains: dict
    disturbance: object                 # "none" or a disturbance mapping
    leader_speed: float
    plant: dict
    runs: tuple[int, ...]               # run indices (table rows)
    seeds: tuple[int, ...]
    camera: dict                        # PER_RUN name -> tuple of per-run values (None: unlimited/default)
    spread: float
    min_separation: float
    dt: float
    control_period: float
    duration: float
    log_interval: float
    threshold: float
    steady_window: float
    collision_distance: float
    engine: str = "numpy"

    @property
    def size(self) -> int:
        return len(self.runs)


def make_tasks(spec: SweepSpec, runs: list[RunPoint] | None = None) -> list[Task]:
    """Runs grouped by ``group_key`` (in table order) and cut into batches of ``batch_size``: the
    partition depends on the spec only, so every executor computes exactly the same batches."""
    runs = expand(spec) if runs is None else runs
    groups: dict[str, list[RunPoint]] = {}
    for r in runs:
        groups.setdefault(group_key(r, spec.engine), []).append(r)
    tasks = []
    for members in groups.values():
        for a in range(0, len(members), spec.batch_size):
            chunk = members[a:a + spec.batch_size]
            r0 = chunk[0]
            tasks.append(Task(
                spec.formations[r0.formation], r0.law, dict(r0.gains), r0.params["disturbance"],
                float(r0.params["leader_speed"]), dict(spec.plant), tuple(r.run for r in chunk),
                tuple(r.seed for r in chunk), {k: tuple(r.params[k] for r in chunk) for k in PER_RUN},
                spec.start.spread, spec.start.min_separation, spec.sim.dt, spec.sim.tc, spec.sim.duration,
                spec.sim.log_interval, spec.metrics.threshold, spec.metrics.steady_window,
                spec.metrics.collision_distance, spec.engine))
    return tasks


def random_start(f: Formation, seed: int, spread: float, min_separation: float, tries: int = 1000) -> np.ndarray:
    """Leaders at their positions, followers at the target + U(-spread, spread) per axis, every two
    agents ``min_separation`` apart (resampled): (n, d), from the run's own generator."""
    rng = np.random.default_rng([int(seed), 0])
    target = f.target()
    for _ in range(tries):
        p = target.copy()
        p[f.follower_idx] += rng.uniform(-spread, spread, (f.follower_idx.size, f.dim))
        dist = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(f.n) * 1e9
        if dist.min() >= min_separation:
            return p
    raise ValueError(f"{f.name}: no start with every two agents {min_separation} m apart "
                     f"in {tries} draws of spread {spread} m")


def _column(values, none: float) -> np.ndarray:
    return np.array([none if v is None else float(v) for v in values])


def camera_columns(task: Task) -> dict[str, np.ndarray]:
    """The per-run camera values as numbers: no FOV limit -> 180, no range -> inf, camera rate
    null -> the control rate."""
    c = task.camera
    return {"noise_deg": _column(c["noise_deg"], 0.0), "dropout": _column(c["dropout"], 0.0),
            "fov_half_angle_deg": _column(c["fov_half_angle_deg"], 180.0), "range_m": _column(c["range_m"], np.inf),
            "camera_rate_hz": _column(c["camera_rate_hz"], 1.0 / task.control_period),
            "max_age_s": _column(c["max_age_s"], 0.5)}


def simulate_task(task: Task):
    """The task's runs through the numpy simulator: (SimResult, SweepCamera)."""
    from ..control import EdgeSet, make_controller
    from ..core.motion import LeaderVelocity
    from ..core.plants import build_plant
    from ..offline.simulator import simulate
    from .camera import SweepCamera

    f = task.formation
    edges = EdgeSet.for_agents(f)
    B = task.size
    p0 = np.stack([random_start(f, s, task.spread, task.min_separation) for s in task.seeds])
    cam = camera_columns(task)
    every = np.maximum(1, np.round((1.0 / cam["camera_rate_hz"]) / task.control_period)).astype(int)
    camera = SweepCamera(edges, task.control_period, noise_deg=cam["noise_deg"], dropout=cam["dropout"],
                         fov_half_angle_deg=cam["fov_half_angle_deg"], range_m=cam["range_m"],
                         frame_every=every, max_age_s=cam["max_age_s"], seeds=task.seeds)
    ctrl = make_controller(task.law, edges, task.gains, batch_shape=(B,))
    plant = build_plant({**task.plant, "disturbance": None if task.disturbance == "none" else task.disturbance})
    v0 = LeaderVelocity(tuple([task.leader_speed / np.sqrt(f.dim)] * f.dim))
    res = simulate(f, plant, ctrl, camera, v0, p0, None, dt=task.dt, duration=task.duration,
                   control_period=task.control_period, log_interval=task.log_interval)
    return res, camera


def run_task(task: Task) -> dict[str, np.ndarray]:
    """Simulate the task's runs; one value per run for every name in METRICS (plus ``run``)."""
    from ..core.metrics import convergence_time, window_mask

    if task.engine == "batch":
        from .engines import simulate_batch
        res, valid_fraction = simulate_batch(task)
    else:
        res, camera = simulate_task(task)
        valid_fraction = camera.valid_fraction
    t, err = res.t, res.bearing_error                                    # (T,), (T, B)
    end = t[-1]
    settle = convergence_time(t, err, window_mask(t, 0.0, end, closed=True), task.threshold)
    steady = window_mask(t, end - task.steady_window, end, closed=True)
    with np.errstate(invalid="ignore", over="ignore"):
        steady_err = np.sqrt(np.mean(err[steady] ** 2, axis=0))
        speed_err = np.linalg.norm(res.velocity_error, axis=-1).mean(axis=-1)   # (T, B)
        steady_v = np.sqrt(np.mean(speed_err[steady] ** 2, axis=0))
    diverged = ~np.isfinite(err[-1])
    converged = np.isfinite(settle) & ~diverged
    collided = res.min_distance < task.collision_distance
    return {
        "run": np.asarray(task.runs, np.int64),
        "success": converged,
        "converged": converged,
        "diverged": diverged,
        "collided": collided,
        "settle_time": settle.astype(float),
        "steady_bearing_error": steady_err,
        "final_bearing_error": err[-1].astype(float),
        "steady_velocity_error": steady_v,
        "min_separation": res.min_distance.astype(float),
        "peak_u": res.peak_u.astype(float),
        "valid_fraction": np.asarray(valid_fraction, float),
    }


def describe(task: Task) -> str:
    return f"{task.formation.name} [{task.law}] {task.size} runs, disturbance {disturbance_label(task.disturbance)}"


def gains_label(gains: dict) -> str:
    return json.dumps(gains, sort_keys=True, separators=(",", ":"))
