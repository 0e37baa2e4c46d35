"""Flight log: header + rows round trip, flush behaviour, swarm bearing error, `offboard plot`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from offboard.flightlog import FlightLog, formation_header, read_log
from offboard.formation import bearings, bearing_error
from offboard.formation_file import load_formation
from offboard.plot import plot_logs, swarm_bearing_error


def square():
    f = load_formation("configs/drones/px4-sitl/square.yaml")
    return f


def fake_swarm(tmp_path, noise: float = 0.0, n_rows: int = 60):
    """Logs of every vehicle of the square flying from a distorted shape into the target."""
    f = square()
    target = f.nominal_positions
    start = target + np.array([[0, 0, 0], [0, 0, 0], [1.5, -1.0, 0.5], [-1.0, 1.2, 0.0]])
    paths = []
    rng = np.random.default_rng(0)
    logs = {a: FlightLog(tmp_path / f"v{a}.csv", {"vehicle": a, "role": "leader" if f.is_leader(a) else "follower",
                                                  "start_time": 1000.0, "formation": formation_header(f)},
                         f.neighbours(a)) for a in f.ids}
    for r in range(n_rows):
        s = r / (n_rows - 1)
        p = (1 - s) * start + s * target + rng.normal(0, noise, start.shape)
        t = 1000.0 + 0.1 * r
        for k, a in enumerate(f.ids):
            nb = f.neighbours(a)
            g = np.array([(p[f.index(j)] - p[k]) / np.linalg.norm(p[f.index(j)] - p[k]) for j in nb])
            logs[a].row(t=t, t_mission=t - 1000.0, mode="OFFBOARD", armed=True, state="flying", pos=p[k],
                        vel=np.zeros(3), g=g, g_ok=np.ones(len(nb), bool), bearing_error=0.0, velocity_error=0.1,
                        v0=np.zeros(3), sp_kind="velocity", sp=np.zeros(3), event="start" if r == 0 else "")
    for a, lg in logs.items():
        lg.close()
        paths.append(lg.path)
    return f, start, target, paths


def test_round_trip_and_header(tmp_path):
    f = square()
    path = tmp_path / "v3.csv"
    log = FlightLog(path, {"vehicle": 3, "config": {"a": 1}, "formation": formation_header(f)}, f.neighbours(3))
    g = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    log.row(t=1.5, t_mission=None, mode="OFFBOARD", armed=True, state="flying", pos=[1, 2, 3], vel=[0.1, 0.2, 0.3],
            g=g, g_ok=[True, False, True], bearing_error=0.25, velocity_error=0.5, v0=[0, 0, 0],
            alpha=[0.1, 0, 0], ehat=None, sp_kind="velocity", sp=[0.1, 0.0, 0.0], event="wait->flying: go, now")
    log.flush()
    # flushed rows are on disk while the log is still open
    assert len(read_log(path)) == 1
    log.row(t=1.6, t_mission=0.1, mode="HOLD", armed=False, state="stopped", pos=None, vel=None, sp_kind="none")
    log.close()
    log.row(t=9.9, t_mission=0.1, mode="X", armed=False, state="x", pos=None, vel=None)  # after close: ignored
    head = json.loads(path.read_text().splitlines()[0][2:])
    assert head["format"] == "offboard-flightlog" and head["neighbours"] == [1, 2, 4] and head["config"] == {"a": 1}
    lg = read_log(path)
    assert len(lg) == 2 and lg.vehicle == 3
    assert lg.vec("")[0] == pytest.approx([1, 2, 3]) and np.isnan(lg.vec("")[1]).all()
    gg, ok = lg.bearings()
    assert ok[0].tolist() == [True, False, True] and gg[0] == pytest.approx(g)
    assert lg.data["event"][0] == "wait->flying: go, now" and lg.data["sp_kind"][1] == "none"
    assert lg.data["n_valid"][0] == 2 and lg.data["armed"][1] == 0


def test_torn_last_line_is_skipped_and_bad_files_are_named(tmp_path):
    f = square()
    path = tmp_path / "v1.csv"
    with FlightLog(path, {"vehicle": 1}, f.neighbours(1)) as log:
        log.row(t=1.0, t_mission=0.0, mode="OFFBOARD", armed=True, state="flying", pos=[0, 0, 0], vel=[0, 0, 0])
    with open(path, "a") as fh:
        fh.write("2.0,1.0,OFFB")  # a crash mid-row
    assert len(read_log(path)) == 1
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x\n1,2\n")
    with pytest.raises(ValueError, match=rf"{bad}:1: not an offboard flight log"):
        read_log(bad)


def test_swarm_bearing_error_from_logged_bearings(tmp_path):
    f, start, target, paths = fake_swarm(tmp_path)
    logs = [read_log(p) for p in paths]
    t, err, m = swarm_bearing_error(logs, dt=0.1)
    assert m == f.m == 6
    g0, _ = bearings(start, f.edges)
    assert err[0] == pytest.approx(bearing_error(g0, f.bearings), rel=1e-4)
    assert err[-1] < 1e-4 and err[0] > 1.0


def test_plot_writes_three_pngs(tmp_path):
    _, _, _, paths = fake_swarm(tmp_path, noise=0.01)
    out = plot_logs(paths, tmp_path / "fig")
    assert [p.name for p in out] == ["swarm-trajectory.png", "swarm-bearing-error.png", "swarm-velocity-error.png"]
    for p in out:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    one = plot_logs(paths[2:3], tmp_path / "fig1")
    assert one[0].name == "vehicle3-trajectory.png"
    assert plot_logs([tmp_path], tmp_path / "fig2")[0].name == "swarm-trajectory.png"  # a directory of logs


def test_plot_cli_errors_are_one_line(tmp_path, capsys):
    import argparse

    from offboard.plot import add_arguments, run

    p = argparse.ArgumentParser()
    add_arguments(p)
    assert run(p.parse_args([str(tmp_path / "missing.csv")])) == 2
    assert "missing.csv" in capsys.readouterr().err
