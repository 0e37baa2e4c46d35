"""offboard.demo's pure parts: per-follower metrics and the convergence criterion on synthetic
truth traces, the port check and the formation lookup (no processes, no sockets beyond a bind)."""

import math
import socket

import numpy as np
import pytest

from offboard.demo.setup import LOWEST_ALTITUDE_M
from offboard.demo import (DemoError, Trace, agent_bearing_errors, choose_port_offset, convergence_time,
                           follower_table, formation_targets, resolve_formation, spawn_positions, table_text,
                           write_figures, write_table_csv)
from offboard.formation_file import load_formation
from offboard.core.ports import PortPlan
from offboard.ports import find_free_offset


def _cube():
    return load_formation(resolve_formation("cube")).to_frame("ned")


def _trace(f, start, end, T=101, duration=10.0):
    """Positions moving linearly from ``start`` to ``end`` over t in [-2, duration]."""
    t = np.linspace(-2.0, duration, T)
    s = np.clip((t - t[0]) / (duration / 2 - t[0]), 0, 1)[:, None, None]
    pos = start[None] + s * (end - start)[None]
    vel = np.gradient(pos, t, axis=0)
    return Trace(t, pos, vel, np.zeros((T, 3)))


def test_followers_that_reach_the_target_converge_and_a_stray_one_does_not():
    f = _cube()
    target = formation_targets(f)
    start = spawn_positions(f, target, seed=3)
    start[:, 2] = -5.0
    tr = _trace(f, start, target)
    rows = follower_table(f, tr, 0.05, 2.0)
    assert [r.id for r in rows] == list(f.followers)
    assert all(r.converged for r in rows)
    assert all(r.final_bearing_error < 1e-9 and r.final_velocity_error < 1e-9 for r in rows)
    assert all(0.0 < r.convergence_time <= 5.0 for r in rows)  # reached the target at t = 5 s
    # follower 8 (4 edges) ends 1 m off its place: it and only followers sharing an edge with it fail
    k8 = f.index(8)
    end = target.copy()
    end[k8] += (1.0, 0.0, 0.0)
    rows = {r.id: r for r in follower_table(f, _trace(f, start, end), 0.05, 2.0)}
    assert not rows[8].converged and rows[8].edges == 4 and math.isinf(rows[8].convergence_time)
    assert rows[8].worst_per_edge > 0.05
    for a, r in rows.items():
        if a != 8 and a not in f.neighbours(8):
            assert r.converged


def test_agent_bearing_errors_sum_over_incident_edges():
    f = _cube()
    p = formation_targets(f)
    assert np.allclose(agent_bearing_errors(f, p[None]), 0.0)
    q = p.copy()
    q[f.index(6)] += (0.7, 0.3, 0.0)            # move follower 6 sideways (across both its edges)
    e = agent_bearing_errors(f, q[None])[0]
    touching = {a for i, j in f.edges for a in (f.ids[i], f.ids[j]) if 6 in (f.ids[i], f.ids[j])}
    assert e[f.index(6)] > 0
    for a in f.ids:
        assert (e[f.index(a)] > 1e-6) == (a in touching)


def test_convergence_time_semantics():
    t = np.arange(6.0)
    err = np.array([[1.0, 1.0], [0.5, 0.0], [0.05, 0.0], [0.2, 0.0], [0.01, 0.0], [0.01, 0.5]])
    ct = convergence_time(t, err, 0.1)
    assert ct[0] == 4.0 and math.isinf(ct[1])   # back above at the very end: never


def test_report_files(tmp_path):
    f = _cube()
    target = formation_targets(f)
    start = spawn_positions(f, target, seed=1)
    tr = _trace(f, start, target)
    rows = follower_table(f, tr, 0.3, 2.0)
    write_table_csv(tmp_path / "t.csv", rows)
    assert len((tmp_path / "t.csv").read_text().strip().splitlines()) == 1 + 6
    assert table_text(rows, 0.3, 2.0).count("\n") == 2 + 6
    for p in write_figures(tmp_path, f, tr, 0.3, "test"):
        assert p.read_bytes()[:4] == b"\x89PNG"


def test_spawn_keeps_followers_off_target_and_apart():
    f = _cube()
    target = formation_targets(f)
    sp = spawn_positions(f, target, seed=7)
    assert np.all(sp[:, 2] == 0.0)
    d = np.linalg.norm(sp[f.follower_idx, :2] - target[f.follower_idx, :2], axis=1)
    assert np.all((d >= 2.0 - 1e-9) & (d <= 4.0 + 1e-9))
    xy = sp[:, :2]
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 99
    assert gaps.min() >= 2.0 - 1e-9
    assert target[:, 2].max() == pytest.approx(-LOWEST_ALTITUDE_M)  # lowest vehicle LOWEST_ALTITUDE_M up


def test_port_check_names_the_busy_port_and_unknown_formation():
    off = find_free_offset(8)
    busy = PortPlan(off).camera(5)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", busy))
        with pytest.raises(DemoError, match=f"UDP port {busy} on 127.0.0.1 is busy"):
            choose_port_offset(off, 8)
    assert choose_port_offset(off, 8) == off
    with pytest.raises(DemoError, match="--formation: 'hexagon'"):
        resolve_formation("hexagon")


def test_a_crashing_daemon_fails_the_demo_with_its_stderr_tail(tmp_path, monkeypatch, capsys):
    """The demo's own crash path, in-process: daemon 3 dies at once, the others would run for a
    minute; the demo must stop them, show daemon 3's stderr and exit 1."""
    import sys

    import offboard.demo.run as demo_run
    from offboard import cli

    code = ("import sys, time\n"
            "if sys.argv[1].endswith('drone3.yaml'):\n"
            "    sys.stderr.write('Traceback: boom in vehicle 3\\n'); sys.exit(3)\n"
            "time.sleep(60)\n")
    monkeypatch.setattr(demo_run, "DAEMON_COMMAND", [sys.executable, "-c", code])
    monkeypatch.setattr(demo_run, "LAUNCH_STAGGER_S", 0.0)
    monkeypatch.setattr(sys, "argv", list(sys.argv))  # cli.main rewrites sys.argv
    rc = cli.main(["demo", "--formation", "pentagon", "--duration", "20", "--quiet", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "boom in vehicle 3" in err and "daemon3" in err and "FAILED" in err
    import json
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["crashed"] == ["daemon3"]
    exits = {d["name"]: d["exit"] for d in summary["daemons"]}
    assert exits["daemon3"] == "exit status 3"
    assert all(v == "killed by SIGTERM" for k, v in exits.items() if k != "daemon3")


def _report(tmp_path, f, end, capsys):
    import argparse

    from offboard.demo import RunResult, report

    target = formation_targets(f)
    start = spawn_positions(f, target, seed=2)
    tr = _trace(f, start, end, duration=10.0)
    cpu = dict(wall_s=60.0, simulator_percent=20.0, per_daemon_percent=10.0, cores_used=1.0, cpu_count=2,
               simulator_realtime_factor=1.0, simulator_max_lag_s=0.01, load_average_1min_at_end=1.0)
    args = argparse.Namespace(duration=10.0, final_window=2.0, profile="constant", law="ndo_backstepping",
                              setpoint="velocity", noise_deg=0.5)
    res = RunResult(tr, 60.0, cpu, [], [], False)
    code = report(args, f, res, tmp_path, 0.05)
    return code, capsys.readouterr()


def test_demo_exit_status_is_nonzero_when_the_formation_did_not_converge(tmp_path, capsys):
    f = _cube()
    target = formation_targets(f)
    code, out = _report(tmp_path, f, target, capsys)
    assert code == 0 and "CONVERGED" in out.out
    stray = target.copy()
    stray[f.index(8)] += (1.0, 0.0, 0.0)
    code, out = _report(tmp_path, f, stray, capsys)
    assert code == 1
    assert "NOT CONVERGED: followers" in out.err and "8" in out.err.split("followers", 1)[1]
    assert (tmp_path / "followers.md").exists() and (tmp_path / "summary.json").exists()


def test_height_table_measures_altitude_against_the_leaders_true_shape():
    from offboard.demo.report import height_table

    f = _cube()
    target = formation_targets(f)
    end = target.copy()
    end += (0.0, 0.0, 0.5)                          # everyone 0.5 m low: the leaders' shape moves with them
    low = [f.index(a) for a in (5, 6, 7, 8)]
    end[low] += (0.0, 0.0, 1.2)                     # the lower layer 1.2 m below the leaders' shape
    start = end.copy()
    start[:, 2] = -(LOWEST_ALTITUDE_M + 5.0)  # above every end: each one's lowest is where it ends
    rows = {r.id: r for r in height_table(f, _trace(f, start, end), 2.0)}
    assert sorted(rows) == list(f.followers)
    for a in (3, 4):
        assert rows[a].height_error == pytest.approx(0.0, abs=1e-9)
    for a in (5, 6, 7, 8):
        assert rows[a].height_error == pytest.approx(-1.2, abs=1e-9)
        assert rows[a].lowest_altitude == pytest.approx(LOWEST_ALTITUDE_M - 1.7, abs=1e-9)


def test_a_follower_below_the_geofence_floor_is_named_in_a_warning():
    from offboard.demo.report import HeightRow, floor_warning

    rows = [HeightRow(3, 0.1, 4.7), HeightRow(5, -3.0, 0.9), HeightRow(6, -3.3, 0.7), HeightRow(7, 0.2, 1.6)]
    text = floor_warning(rows, 1.5)
    assert text.startswith("offboard demo: WARNING: followers 5, 6 flew below the geofence floor (1.5 m above home)")
    assert "lowest 0.7 m" in text
    assert floor_warning(rows[:1] + rows[3:], 1.5) is None


def test_demo_cube_is_the_papers_cube_braced_and_five_times_stiffer():
    from offboard.formation import partition

    paper = load_formation(resolve_formation("cube"))
    braced = load_formation(resolve_formation("cube_braced"))
    assert np.allclose(paper.target(), braced.target())                      # the same places
    pairs = {tuple(sorted(e)) for e in paper.edges.tolist()}
    assert pairs <= {tuple(sorted(e)) for e in braced.edges.tolist()}          # every paper edge kept
    for a in braced.followers:                                               # each follower sees both leaders
        assert set(braced.leaders) <= set(braced.neighbours(a))

    def lam_min(f):
        B = partition(f.bearing_laplacian(), f.leader_idx, f.follower_idx, 3)[-1]
        return np.linalg.eigvalsh(B)[0]

    assert lam_min(paper) == pytest.approx(0.0454, abs=1e-3)
    assert lam_min(braced) > 5.0 * lam_min(paper)


def test_status_line_without_a_terminal_is_one_line_per_update(capsys):
    import io

    from offboard.demo.status import StatusPrinter

    f = load_formation(resolve_formation("cube"))
    buf = io.StringIO()
    s = StatusPrinter(f, buf)
    s.show(1.5, ["OFFBOARD"] * f.n, [True] * f.n, np.full((f.n, 3), -3.0), np.full(f.n, 0.12), 0.98)
    s.show(2.5, ["HOLD"] * f.n, [False] * f.n, np.full((f.n, 3), -3.0), np.full(f.n, 0.12), 1.0)
    s.message("done")
    s.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 3 and lines[0].startswith("t= +1.5s 1:OFFB+3m") and lines[0].endswith("rt0.98")
    assert "8:HOLD-3m e0.12" in lines[1] and lines[2] == "done"
    quiet = io.StringIO()
    q = StatusPrinter(f, quiet, enabled=False)
    q.show(1.0, ["OFFBOARD"] * f.n, [True] * f.n, np.zeros((f.n, 3)), np.zeros(f.n))
    q.message("still printed")
    assert quiet.getvalue() == "still printed\n"


def test_gain_options_are_parsed_or_refused_with_the_option_named():
    from types import SimpleNamespace

    from offboard.demo.run import parse_gains

    assert parse_gains(SimpleNamespace(gain=["kw=0", "use_observer=false"])) == {"kw": 0.0, "use_observer": False}
    with pytest.raises(DemoError, match="--gain"):
        parse_gains(SimpleNamespace(gain=["kw"]))
    with pytest.raises(DemoError, match="--gain kw=x"):
        parse_gains(SimpleNamespace(gain=["kw=x"]))


def test_demo_configs_carry_a_floor_that_stops_a_sinking_follower(tmp_path):
    """The demo's drone configs set a geofence floor FLOOR_ALTITUDE_M up; a follower commanded down
    inside the band above it is slowed, and at the floor its downward velocity is gone."""
    import argparse

    from offboard.config import load_config
    from offboard.core.setpoint import Setpoint
    from offboard.demo import cli as demo_cli
    from offboard.demo.setup import FLOOR_ALTITUDE_M, config_extra, resolve_formation, write_swarm_configs
    from offboard.safety import Envelope

    ap = argparse.ArgumentParser()
    demo_cli.add_arguments(ap)
    args = ap.parse_args([])
    paths = write_swarm_configs(tmp_path, resolve_formation(args.formation), extra=config_extra(args))
    follower = next(load_config(p) for p in paths if load_config(p).role == "follower")
    assert follower.geofence.max[2] == -FLOOR_ALTITUDE_M
    env = Envelope(follower.limits, follower.geofence)
    down = Setpoint.vel(np.array([0.3, 0.0, 1.0]))
    vz = [env.apply(down, np.array([0.0, 0.0, -alt]), np.zeros(3))[0].velocity[2]
          for alt in (FLOOR_ALTITUDE_M + 3.0, FLOOR_ALTITUDE_M + 0.5, FLOOR_ALTITUDE_M)]
    assert vz[0] == pytest.approx(1.0) and 0.0 < vz[1] < 1.0 and vz[2] <= 1e-9
