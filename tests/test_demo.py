"""``offboard demo`` end to end, as a user runs it: a subprocess that starts the simulator and one
daemon process per vehicle over real UDP MAVLink, and writes its table and figures.
Plus the port check: a forced, busy port offset fails at once with a message naming the port."""

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from offboard.core.ports import PortPlan
from offboard.ports import find_free_offset

ROOT = Path(__file__).resolve().parents[1]


def _demo(args, timeout):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "offboard.cli", "demo", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_demo_pentagon_converges_and_writes_report(tmp_path):
    out = tmp_path / "demo"
    r = _demo(["--formation", "pentagon", "--duration", "35", "--out", str(out)], timeout=140)
    assert r.returncode == 0, f"demo failed ({r.returncode}):\nSTDOUT\n{r.stdout[-3000:]}\nSTDERR\n{r.stderr[-3000:]}"
    assert "CONVERGED" in r.stdout
    for name in ("trajectories_3d.png", "bearing_error.png", "velocity_error.png", "followers.csv",
                 "followers.md", "truth.csv", "summary.json"):
        p = out / name
        assert p.is_file() and p.stat().st_size > 0, name
    for name in ("trajectories_3d.png", "bearing_error.png", "velocity_error.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "followers.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted(int(r["follower"]) for r in rows) == [3, 4, 5, 6]  # pentagon followers, one row each
    assert all(r["converged"] == "1" for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] is True and summary["crashed"] == []
    assert len(summary["daemons"]) == 6 and all(d["exit"] == "exit status 0" for d in summary["daemons"])
    # the live status was printed while flying (one line per second when not on a terminal)
    assert sum(line.startswith("t=") for line in r.stdout.splitlines()) >= 20


def test_chosen_port_offsets_stay_below_the_ephemeral_range():
    """Every port of a chosen plan is below the kernel's automatic range: another program's
    outgoing socket cannot take one between the probe and our bind."""
    import random

    from offboard.ports import ephemeral_ports

    lo, _ = ephemeral_ports()
    rng = random.Random(5)
    for n in (1, 8, 32):
        for _ in range(40):
            assert max(PortPlan(find_free_offset(n, rng=rng)).all_ports(n)) < lo


def test_forced_busy_port_offset_fails_with_a_clear_message(tmp_path):
    offset = find_free_offset(8)
    busy = PortPlan(offset).client_offboard(3)  # the port the 4th daemon would listen on
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", busy))
        r = _demo(["--port-offset", str(offset), "--out", str(tmp_path / "x")], timeout=60)
    assert r.returncode != 0
    assert f"UDP port {busy}" in r.stderr and "busy" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1  # one clear line, no traceback
    assert not (tmp_path / "x").exists()             # failed before creating anything


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.timeout(90)
def test_ctrl_c_stops_daemons_and_simulator_without_orphans(tmp_path):
    out = tmp_path / "demo"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "offboard.cli", "demo", "--formation", "pentagon", "--out", str(out)],
                         cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and "daemons started" not in (p.stdout.readline() or ""):
            pass
        time.sleep(3.0)                       # daemons up and connecting
        p.send_signal(signal.SIGINT)          # what Ctrl-C sends
        stdout, stderr = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr[-2000:]
    assert "interrupted" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and len(summary["daemons"]) == 6
    pids = [d["pid"] for d in summary["daemons"]]
    assert all(isinstance(x, int) for x in pids)
    assert not [x for x in pids if _alive(x)]  # every daemon is gone: no orphans
