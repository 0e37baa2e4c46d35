"""``offboard sim`` as a subprocess: port table, serving MAVLink, clean exit on SIGTERM / --duration."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import sys
from pathlib import Path

import pytest
from test_sim_bridge_client import Client

ROOT = Path(__file__).resolve().parents[1]
CUBE = ROOT / "configs" / "formations" / "cube.yaml"


async def _start(*args):
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "offboard.cli", "sim", "--formation", str(CUBE), *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
async def test_cli_prints_ports_serves_and_exits_on_signal(port_plan, sig):
    proc = await _start("--port-offset", str(port_plan.offset), "--no-camera")
    lines = []
    try:
        while True:
            line = (await asyncio.wait_for(proc.stdout.readline(), 20)).decode()
            assert line, "simulator exited early: " + (await proc.stderr.read()).decode()
            lines.append(line)
            if "running" in line:
                break
        table = "".join(lines)
        for k in range(8):
            assert str(port_plan.vehicle_offboard(k)) in table and str(port_plan.client_offboard(k)) in table
        assert str(port_plan.gcs()) in table
        c = Client(port_plan.client_offboard(7))
        try:
            hb = await c.connect(10)
            assert hb.get_srcSystem() == 8 and hb.autopilot == 12
        finally:
            c.close()
        proc.send_signal(sig)
        assert await asyncio.wait_for(proc.wait(), 10) == 0
        assert b"stopped" in await proc.stdout.read()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def test_cli_duration_and_bad_formation(port_plan, tmp_path):
    proc = await _start("--port-offset", str(port_plan.offset), "--duration", "1", "--speed", "4")
    out, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 0, err.decode()
    t_stop = float(re.search(rb"stopped at t=([0-9.]+)", out).group(1))
    assert 1.0 <= t_stop < 1.5
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nframe: up\n")
    p2 = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "offboard.cli", "sim", "--formation", str(bad), cwd=ROOT,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(p2.communicate(), 30)
    assert p2.returncode != 0
    assert "bad.yaml" in err.decode() and "Traceback" not in err.decode()
