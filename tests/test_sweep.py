"""offboard sweep: the same table from local processes and from a Dask cluster, runs independent of
their batch, the camera model against the simulator's own bearings, spec errors naming
file:line: field, and the rich progress/status helpers."""

from __future__ import annotations

import io
import textwrap

import numpy as np
import pytest

from offboard.configfile import ConfigError
from offboard.sweep.run import run_sweep
from offboard.sweep.spec import expand, load_spec
from offboard.sweep.task import Task, make_tasks, simulate_task

SMALL = """\
name: small
seed: 7
starts: 2
batch_size: 4
formations: [pentagon]
laws:
  ndo_backstepping: {}
  bearing_pd: {kp: [98.7, 60]}
parameters:
  noise_deg: [0, 2]
  dropout: 0.5
  fov_half_angle_deg: [null, 60]
  leader_speed: 0.5
start: {spread: 0.6, min_separation: 0.5}
sim: {dt: 1.0e-3, duration: 0.6}
metrics: {threshold: 0.05, steady_window: 0.2}
"""


def write(tmp_path, text: str, name: str = "spec.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


@pytest.fixture(scope="module")
def small_spec(tmp_path_factory):
    return load_spec(write(tmp_path_factory.mktemp("sweep"), SMALL))


@pytest.fixture(scope="module")
def local_table(small_spec):
    return run_sweep(small_spec, workers=2, progress=False)


def test_grid_expansion_and_seeds(small_spec):
    runs = expand(small_spec)
    # ndo: 2 noise x 2 fov; pd: 2 kp x 2 noise x 2 fov; 2 starts each
    assert len(runs) == (4 + 8) * 2
    assert [r.run for r in runs] == list(range(len(runs)))
    # common random numbers: start s has the same seed at every point, different seeds per start
    by_start = {s: {r.seed for r in runs if r.start == s} for s in (0, 1)}
    assert all(len(v) == 1 for v in by_start.values()) and by_start[0] != by_start[1]
    assert sum(t.size for t in make_tasks(small_spec)) == len(runs)


def test_dask_cluster_gives_the_local_table(small_spec, local_table):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster:
        dask_table = run_sweep(small_spec, scheduler=cluster.scheduler_address, progress=False)
    assert dask_table.num_rows == local_table.num_rows == 24
    assert dask_table.equals(local_table)
    # and the table says something: noise raises the steady error of the same start
    noise = np.asarray(local_table.column("noise_deg").to_pylist())
    err = np.asarray(local_table.column("steady_bearing_error").to_pylist())
    fov = np.asarray(local_table.column("fov_half_angle_deg").to_pylist())
    ndo = np.asarray(local_table.column("law").to_pylist()) == "ndo_backstepping"  # near its target by 0.6 s
    quiet, noisy = ndo & (noise == 0) & (fov == 180), ndo & (noise == 2) & (fov == 180)
    assert np.all(err[noisy] > err[quiet])
    valid = np.asarray(local_table.column("valid_fraction").to_pylist())
    assert valid[fov == 60].mean() < valid[fov == 180].mean()


def test_in_process_run_equals_process_pool(small_spec, local_table):
    assert run_sweep(small_spec, workers=1, progress=False).equals(local_table)


def test_a_run_does_not_depend_on_its_batch(tmp_path, local_table):
    spec = load_spec(write(tmp_path, SMALL.replace("batch_size: 4", "batch_size: 3")))
    assert len(make_tasks(spec)) != 6
    other = run_sweep(spec, workers=1, progress=False)
    for col in ("seed", "success", "collided"):
        assert other.column(col).to_pylist() == local_table.column(col).to_pylist()
    for col in ("steady_bearing_error", "min_separation", "valid_fraction"):
        np.testing.assert_allclose(other.column(col).to_pylist(), local_table.column(col).to_pylist(), rtol=1e-9)


def test_perfect_camera_is_the_simulators_own_bearings(small_spec):
    from offboard.control import EdgeSet, make_controller
    from offboard.core.motion import LeaderVelocity
    from offboard.core.plants import DoubleIntegrator
    from offboard.offline.simulator import simulate
    from offboard.sweep.task import random_start

    task = make_tasks(small_spec)[0]
    perfect = {"noise_deg": (0.0,) * task.size, "dropout": (0.0,) * task.size,
               "fov_half_angle_deg": (None,) * task.size, "range_m": (None,) * task.size,
               "camera_rate_hz": (None,) * task.size, "max_age_s": (0.5,) * task.size}
    task = Task(**{**task.__dict__, "camera": perfect})
    res, camera = simulate_task(task)
    f = task.formation
    edges = EdgeSet.for_agents(f)
    p0 = np.stack([random_start(f, s, task.spread, task.min_separation) for s in task.seeds])
    ref = simulate(f, DoubleIntegrator(), make_controller(task.law, edges, task.gains, (task.size,)), edges,
                   LeaderVelocity(tuple([task.leader_speed / np.sqrt(f.dim)] * f.dim)), p0, None,
                   dt=task.dt, duration=task.duration)
    np.testing.assert_allclose(res.p, ref.p, rtol=0, atol=1e-12)  # perturb renormalises: ulps
    assert np.all(camera.valid_fraction == 1.0)


@pytest.mark.parametrize("edit, line, field, what", [
    (("  bearing_pd: {kp: [98.7, 60]}", "  bearing_pid: {}"), 8, "laws.bearing_pid", "unknown law"),
    (("  bearing_pd: {kp: [98.7, 60]}", "  bearing_pd: {kq: 3}"), 8, "laws.bearing_pd", "unknown gain 'kq'"),
    (("noise_deg: [0, 2]", "noise_deg: [0, -2]"), 10, "parameters.noise_deg[1]", "must be >= 0"),
    (("noise_deg: [0, 2]", "noise_deg: {low: 0, high: 2}"), 10, "parameters.noise_deg", "needs mode: random"),
    (("dropout: 0.5", "dropout: 1"), 11, "parameters.dropout", "[0, 1)"),
    (("dropout: 0.5", "dropuot: 0.5"), 11, "parameters.dropuot", "unknown parameter"),
    (("formations: [pentagon]", "formations: [pentagram]"), 5, "formations[0]", "no formation 'pentagram'"),
    (("duration: 0.6", "duration: 0.6005"), 15, "sim.duration", "whole multiple"),
    (("starts: 2", "starts: 0"), 3, "starts", "integer >= 1"),
    (("leader_speed: 0.5", "disturbance: {kind: step, t0: 1, value: [1, 1, 1]}"), 13,
     "parameters.disturbance.value", "needs 1 or 2 numbers"),
])
def test_spec_errors_name_file_line_field(tmp_path, edit, line, field, what):
    old, new = edit
    assert old in SMALL
    path = write(tmp_path, SMALL.replace(old, new))
    with pytest.raises(ConfigError) as exc:
        load_spec(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}:{line}: {field}:"), msg
    assert what in msg


def test_cli_reports_a_bad_spec_in_one_line(tmp_path, capsys):
    from offboard.cli import main

    path = write(tmp_path, SMALL.replace("dropout: 0.5", "dropout: 1"))
    assert main(["sweep", str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"offboard sweep: {path}:11: parameters.dropout:") and "\n" not in err


def test_progress_and_status_line_off_a_terminal():
    from offboard.offline.progress import Progress, StatusLine

    s = io.StringIO()
    bar = Progress("case3 [bearing_pd]", 1, stream=s)  # brackets are text, not rich markup
    bar.total = 8                      # the callers in offboard/offline reassign total
    for k in range(9):
        bar.update(k)
    assert bar.close() >= 0
    lines = s.getvalue().splitlines()
    assert [ln.split(": ")[1].split("%")[0] for ln in lines] == ["25", "50", "75", "100"]
    assert all(ln.startswith("case3 [bearing_pd]: ") for ln in lines)
    s = io.StringIO()
    with StatusLine(stream=s) as st:
        st.show(["t = 1.0 s", "  follower 3  err 0.1"], plain="t=1.0 3:e0.10")
        st.message("all converged")
    assert s.getvalue().splitlines() == ["t=1.0 3:e0.10", "all converged"]


BATCH = SMALL.replace("batch_size: 4", "batch_size: 4\nengine: batch").replace("  dropout: 0.5\n", "").replace(
    "  fov_half_angle_deg: [null, 60]\n", "")


def test_batch_engine_equals_numpy_without_noise(tmp_path):
    pytest.importorskip("numba")
    spec = load_spec(write(tmp_path, BATCH.replace("noise_deg: [0, 2]", "noise_deg: 0")))
    numpy_spec = load_spec(write(tmp_path, BATCH.replace("engine: batch", "engine: numpy").replace(
        "noise_deg: [0, 2]", "noise_deg: 0"), "numpy.yaml"))
    compiled, plain = run_sweep(spec, workers=1, progress=False), run_sweep(numpy_spec, workers=1, progress=False)
    for col in ("steady_bearing_error", "final_bearing_error", "min_separation", "peak_u"):
        np.testing.assert_allclose(compiled.column(col).to_pylist(), plain.column(col).to_pylist(), rtol=1e-7, atol=1e-9)
    assert compiled.column("success").to_pylist() == plain.column("success").to_pylist()


def test_batch_engine_rejects_what_it_does_not_model(tmp_path):
    path = write(tmp_path, BATCH.replace("  leader_speed: 0.5", "  leader_speed: 0.5\n  dropout: [0, 0.5]"))
    with pytest.raises(ConfigError, match=r"spec.yaml:13: parameters.dropout: engine batch models bearing noise only"):
        load_spec(path)
