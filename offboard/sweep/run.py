"""Execute a sweep: its tasks on local processes (default) or on a Dask cluster, one table back.

The tasks are the same either way (``make_tasks``: the partition depends on the spec only) and
each is a pure function of its inputs, so the local and the Dask run give the same table.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np
import pyarrow as pa

from ..offline.progress import Progress
from .spec import PARAMETERS, RunPoint, SweepSpec, disturbance_label, expand
from .task import METRICS, Task, gains_label, make_tasks, run_task


def _local(tasks: list[Task], workers: int, bar: Progress) -> list[dict]:
    if workers <= 1:
        out = []
        for t in tasks:
            out.append(run_task(t))
            bar.advance(t.size)
        return out
    # spawn: a fresh interpreter per worker (no forked rich/Dask threads), the same code as Dask's
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(run_task, t): t for t in tasks}
        out = []
        for fut in as_completed(futures):
            out.append(fut.result())
            bar.advance(futures[fut].size)
        return out


def _dask(tasks: list[Task], scheduler: str, bar: Progress) -> list[dict]:
    from distributed import Client
    from distributed import as_completed as dask_completed

    with Client(scheduler) as client:
        futures = client.map(run_task, tasks, pure=False)
        size = {f.key: t.size for f, t in zip(futures, tasks)}
        out = []
        for fut in dask_completed(futures):
            out.append(fut.result())
            bar.advance(size[fut.key])
        return out


def run_sweep(spec: SweepSpec, *, scheduler: str | None = None, workers: int | None = None,
              progress: bool = True) -> pa.Table:
    """Every run of ``spec`` -> the results table (one row per run, in run order).

    ``scheduler``: a Dask scheduler address (``tcp://host:8786``); otherwise ``workers`` local
    processes (default: the machine's CPU count; 1 runs in this process)."""
    runs = expand(spec)
    tasks = make_tasks(spec, runs)
    n_local = workers or os.cpu_count() or 1
    where = scheduler or ("this process" if n_local == 1 else f"{n_local} local processes")
    bar = Progress(f"sweep {spec.name}: {len(runs)} runs, {len(tasks)} tasks", len(runs), enabled=progress, counts=True)
    try:
        if scheduler:
            results = _dask(tasks, scheduler, bar)
        else:
            results = _local(tasks, workers or os.cpu_count() or 1, bar)
    finally:
        elapsed = bar.close()
    table = results_table(spec, runs, results)
    meta = dict(table.schema.metadata or {})
    meta.update({b"offboard.sweep.spec": spec.text.encode(), b"offboard.sweep.name": spec.name.encode()})
    if progress:
        print(f"sweep {spec.name}: {len(runs)} runs in {elapsed:.1f} s on {where}")
    return table.replace_schema_metadata(meta)


def results_table(spec: SweepSpec, runs: list[RunPoint], results: list[dict]) -> pa.Table:
    """Parameters of every run (from the spec) joined with its metrics (from the tasks)."""
    n = len(runs)
    metric = {k: np.zeros(n, bool if results and results[0][k].dtype == bool else float) for k in METRICS}
    for res in results:
        idx = res["run"]
        for k in METRICS:
            metric[k][idx] = res[k]
    numeric = [k for k, p in PARAMETERS.items() if p.numeric]
    fill = {"fov_half_angle_deg": 180.0, "range_m": np.inf, "camera_rate_hz": 1.0 / spec.sim.tc}
    cols: dict[str, object] = {
        "run": pa.array([r.run for r in runs], pa.int64()),
        "point": pa.array([r.point for r in runs], pa.int64()),
        "start": pa.array([r.start for r in runs], pa.int64()),
        "seed": pa.array([r.seed for r in runs], pa.int64()),
        "formation": pa.array([spec.formations[r.formation].name for r in runs], pa.string()),
        "law": pa.array([r.law for r in runs], pa.string()),
    }
    for col in spec.swept_gains:
        law, gain = col.split(".", 1)
        cols[col] = pa.array([float(r.gains[gain]) if r.law == law else None for r in runs], pa.float64())
    cols["gains"] = pa.array([gains_label(r.gains) for r in runs], pa.string())
    for k in numeric:
        cols[k] = pa.array([fill.get(k, np.nan) if r.params[k] is None else float(r.params[k]) for r in runs],
                           pa.float64())
    cols["disturbance"] = pa.array([disturbance_label(r.params["disturbance"]) for r in runs], pa.string())
    for k in METRICS:
        cols[k] = pa.array(metric[k])
    return pa.table(cols)
