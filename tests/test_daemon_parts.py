"""Daemon parts without a simulator: reference trajectories, the leader tracker, setpoint
conversion, the summary, and `offboard run` refusing a bad config."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from offboard.core.setpoint import Setpoint, SetpointError
from offboard.daemon import Daemon, Outcome, summary_line
from offboard.mavlink.setpoints import type_mask
from offboard.core.rotation import ENU_TO_NED
from offboard.reference import LeaderTracker, Reference


def test_sinusoid_reference_integrates_in_closed_form():
    # the paper's Case 1c in ENU: v0 = [3 sin(2 pi t / 20), 0, 1]
    ref = Reference("sinusoid", (0.0, 0.0, 1.0), (3.0, 0.0, 0.0), 20.0)
    t = np.linspace(0.0, 37.0, 37001)
    v = np.array([ref.v0(x) for x in t])
    numeric = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:, 0] + v[:-1, 0]) * np.diff(t))])
    assert ref.displacement(37.0)[0] == pytest.approx(numeric[-1], abs=1e-6)
    assert ref.displacement(37.0)[2] == pytest.approx(37.0)
    h = 1e-6
    assert ref.v0_dot(3.0) == pytest.approx((ref.v0(3.0 + h) - ref.v0(3.0 - h)) / (2 * h), abs=1e-5)
    assert np.all(ref.v0(-1.0) == 0) and np.all(ref.displacement(-5.0) == 0)  # at rest before the start
    ned = ref.transformed(ENU_TO_NED)
    assert ned.v0(5.0) == pytest.approx([0.0, 3.0, -1.0])  # ENU x (east) -> NED y, up -> -z
    assert ref.max_speed() == pytest.approx(math.hypot(3.0, 1.0))


def test_static_and_constant_profiles():
    assert np.all(Reference("static", (1, 2, 3)).v0(4.0) == 0)
    c = Reference("constant", (0.5, 0.0, 0.0))
    assert c.displacement(4.0) == pytest.approx([2.0, 0.0, 0.0]) and np.all(c.v0_dot(1.0) == 0)
    with pytest.raises(ValueError, match="reference.profile"):
        Reference("spiral")


def test_leader_tracker_corrects_drift():
    ref = Reference("constant", (1.0, 0.0, 0.0))
    tr = LeaderTracker(ref, np.array([0.0, 0.0, -5.0]), kp=0.8)
    # on the reference: pure feed-forward; 1 m behind: 0.8 m/s extra towards p_ref
    assert tr.velocity_setpoint(2.0, np.array([2.0, 0.0, -5.0])) == pytest.approx([1.0, 0.0, 0.0])
    assert tr.velocity_setpoint(2.0, np.array([1.0, 0.0, -5.0])) == pytest.approx([1.8, 0.0, 0.0])
    # closed loop against a vehicle with a velocity bias still tracks p_ref (no drift)
    p = np.array([0.0, 0.0, -5.0])
    for k in range(2000):
        t = k * 0.02
        p = p + 0.02 * (tr.velocity_setpoint(t, p) + np.array([0.0, 0.3, 0.0]))
    assert np.linalg.norm(p - tr.p_ref(40.0)) < 0.4


def test_one_setpoint_type_from_the_envelope_to_the_mask():
    """The envelope's setpoint is the one the link encodes: no converter between them."""
    from offboard.safety import Setpoint as SafetySetpoint

    assert SafetySetpoint is Setpoint
    assert type_mask(Setpoint.vel([1, 2, 3])) == 3527
    assert type_mask(Setpoint.acc([1, 2, 3])) == 3135
    assert type_mask(Setpoint.pos([1, 2, 3])) == 3576
    assert type_mask(Setpoint.pos_vel([1, 2, 3], [0, 0, 0])) == 3520
    with pytest.raises(SetpointError, match="non-finite"):
        Setpoint.vel([math.nan, 0, 0]).check()
    with pytest.raises(SetpointError, match="position missing"):
        Setpoint("position_velocity", velocity=np.zeros(3)).check()


def test_summary_convergence_time():
    from offboard.config import load_config

    cfg = load_config("configs/drones/sim-cube/drone3.yaml")
    d = Daemon(cfg, log_path="/dev/null")
    d.outcome = Outcome(history=[(t * 0.5, 1.0 / (1 + t), 0.1, ) for t in range(40)])
    s = d.summary()
    # 1 / (1 + t) < 0.1 from t = 10 on (mission time 5.0 s)
    assert s["convergence_time_s"] == pytest.approx(5.0)
    assert s["bearing_error"] == pytest.approx(np.mean([1.0 / (1 + t) for t in range(40) if t * 0.5 >= 17.5]), rel=1e-4)
    line = summary_line(s)
    assert line.startswith('{"vehicle":3,') and "\n" not in line
    d.outcome = Outcome(history=[(0.0, 0.5, 0.1), (1.0, 0.3, 0.1)])
    assert d.summary()["convergence_time_s"] is None


def test_offboard_run_refuses_a_bad_config(tmp_path, capsys):
    from offboard.daemon_cli import add_arguments, run

    bad = tmp_path / "d.yaml"
    bad.write_text("vehicle:\n  id: 3\n  sysid: 3\n  url: udpin://0.0.0.0:14540\nformation: nowhere.yaml\n")
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert run(p.parse_args([str(bad)])) == 2
    err = capsys.readouterr().err
    assert f"{bad}:5: formation: cannot use nowhere.yaml" in err


async def test_sitl_camera_source_is_built_from_the_config(tmp_path):
    import socket

    from offboard.bearings.virtual_camera import SitlVirtualCamera
    from offboard.config import config_from_dict
    from offboard.demo.setup import swarm_documents

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    doc = swarm_documents("configs/drones/px4-sitl/square.yaml")[2]
    doc["bearings"] = {"source": "sitl_camera", "gcs_url": f"udpin://127.0.0.1:{port}", "share": True}
    d = Daemon(config_from_dict(doc), log_path=tmp_path / "x.csv")
    src = d._make_source()
    assert isinstance(src, SitlVirtualCamera) and src.observer == 3 and src.send
    await src.start()
    try:
        assert src.gcs_port == port
    finally:
        await src.close()


def test_offboard_run_reports_a_taken_port(tmp_path, capsys):
    import socket

    import yaml

    from offboard.demo.setup import swarm_documents
    from offboard.daemon_cli import add_arguments, run

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        doc = swarm_documents("configs/drones/px4-sitl/square.yaml", log_dir=str(tmp_path))[0]
        doc["formation"] = str(Path("configs/drones/px4-sitl/square.yaml").resolve())
        doc["vehicle"]["url"] = f"udpin://127.0.0.1:{port}"
        cfg = tmp_path / "d1.yaml"
        cfg.write_text(yaml.safe_dump(doc))
        p = argparse.ArgumentParser()
        add_arguments(p)
        assert run(p.parse_args([str(cfg)])) == 1
    assert f"vehicle 1: cannot open udpin://127.0.0.1:{port}" in capsys.readouterr().err


async def test_first_of_runs_children_and_cancels_the_rest():
    """The daemon's races (handshake vs link loss vs stop) are children of one TaskGroup: the
    first to finish wins, the others are cancelled before first_of returns, errors come back."""
    import asyncio

    from offboard.daemon.service import first_of

    cancelled = []

    async def slow():
        try:
            await asyncio.sleep(30)
        except asyncio.CancelledError:
            cancelled.append("slow")
            raise

    async def fails():
        raise ValueError("refused")

    done = await first_of({"slow": slow, "fast": lambda: asyncio.sleep(0, result=7)})
    assert done == {"fast": (7, None)} and cancelled == ["slow"]
    done = await first_of({"slow": slow, "fails": fails})
    assert list(done) == ["fails"] and isinstance(done["fails"][1], ValueError)
    assert await first_of({"slow": slow}, timeout=0.01) == {}
    assert cancelled == ["slow"] * 3
