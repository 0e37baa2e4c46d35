"""World and paper-scenario files in the simulator: every shipped file loads as a world, plant terms
(d(t)) act on a vehicle flown over real UDP, a paper scenario spawns airborne at its start positions,
offboard loss with COM_OBL_RC_ACT = 4 lands, DO_SET_MODE POSCTL shows in the HEARTBEAT."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import struct
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from test_sim_bridge_client import Client, main_mode, trio

from offboard.formation_file import load_formation
from offboard.offline.scenario import load_scenario
from offboard.configfile import ConfigError
from sim_bridge.server import SimBridge
from offboard.offline.world_adapter import is_paper_scenario, load_world, world_from_scenario
from sim_bridge.world_config import WorldConfig, geodetic_to_ned

ROOT = Path(__file__).resolve().parents[1]
CUBE = ROOT / "configs" / "formations" / "cube.yaml"
WORLDS = sorted((ROOT / "configs" / "worlds").glob("*.yaml"))
SCENARIOS = sorted((ROOT / "configs" / "scenarios").glob("*.yaml"))
VEL_NO_YAW = 3527
LAND_MODE = (4 << 16) | (6 << 24)
POSCTL_MODE = 196608


# ---------------------------------------------------------------------- loading

def test_world_examples_are_shipped():
    assert {p.name for p in WORLDS} >= {"cube-airborne.yaml", "cube-wind.yaml", "cube-disturbance.yaml"}


@pytest.mark.parametrize("path", WORLDS + SCENARIOS, ids=lambda p: p.name)
def test_every_world_and_scenario_file_loads_as_a_world(path):
    # a paper scenario names its own formation; world files here are for the cube
    formation = load_scenario(path).formation if is_paper_scenario(path) else load_formation(CUBE)
    w = load_world(path, formation)
    assert w.ids == tuple(formation.ids) and w.spawn_ned.shape == (formation.n, 3)
    assert np.all(np.isfinite(w.spawn_ned))
    assert np.all(w.spawn_ned[w.airborne_mask, 2] < 0) and np.all(w.spawn_ned[~w.airborne_mask, 2] == 0)
    w.make_fleet()  # plants build, wind builds


def test_example_world_contents():
    cube = load_formation(CUBE)
    air = load_world(ROOT / "configs/worlds/cube-airborne.yaml", cube)
    assert air.airborne_mask.all() and abs(-air.spawn_ned[:, 2].max() - 10.0) < 1e-9
    wind = load_world(ROOT / "configs/worlds/cube-wind.yaml", cube)
    assert wind.wind.velocity_ned == (0.0, 3.0, 0.0) and wind.wind.gust_sigma == 0.8 and not wind.airborne_mask.any()
    dist = load_world(ROOT / "configs/worlds/cube-disturbance.yaml", cube)
    plants = dist.plants()
    k3 = cube.index(3)
    assert [k for k, p in enumerate(plants) if p is not None] == [k3, cube.index(4)]
    z = np.zeros((1, 3))
    # d(t) = 10 sin t on every axis, only after t0 = 10 s
    assert np.allclose(plants[k3].acceleration(9.0, z, z, z), 0.0)
    assert np.allclose(plants[k3].acceleration(11.0, z, z, z), 10 * np.sin(11.0))


def test_paper_scenario_spawn_is_its_start_in_ned():
    """case1_static: leader 1 at ENU [4, 0, 4], follower 3 at ENU [3, 7, 6] (lowest vehicle 2 m up:
    kept as they are) -> NED [0, 4, -4] and [7, 3, -6]; the scenario's plant is on the followers."""
    path = ROOT / "configs/scenarios/case1_static.yaml"
    cube = load_formation(CUBE)
    assert is_paper_scenario(path) and not is_paper_scenario(WORLDS[0])
    w = load_world(path, cube)
    assert w.airborne_mask.all()
    assert np.allclose(w.spawn_ned[cube.index(1)], [0, 4, -4]) and np.allclose(w.spawn_ned[cube.index(3)], [7, 3, -6])
    assert w.plant_specs[cube.index(1)] is None and w.plant_specs[cube.index(3)]["model"] == "paper"


def test_scenario_low_starts_are_lifted_and_mismatch_is_a_located_error(tmp_path):
    sc = load_scenario(ROOT / "configs/scenarios/case1_static.yaml")
    w = world_from_scenario(sc, min_altitude_m=5.0)  # lowest (z = 2 ENU) lifted by 3 m
    base = world_from_scenario(sc)
    assert np.allclose(w.spawn_ned - base.spawn_ned, [0, 0, -3.0])
    with pytest.raises(ConfigError, match=r"case3_comparison\.yaml:\d+: formation: agents"):
        load_world(ROOT / "configs/scenarios/case3_comparison.yaml", load_formation(CUBE))
    bad = tmp_path / "bad.yaml"
    bad.write_text("spawn:\n  airborne: true\n  hover: 3\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml:\d+: spawn\.hover: unknown field"):
        load_world(bad, load_formation(CUBE))


def test_2d_step_disturbance_becomes_a_ned_vector(tmp_path):
    """case3 (2D pentagon, ENU): d = [1, 1] (e, n) after 10 s -> NED [1, 1, 0] on the followers; a
    2-vector step in a world file (3D NED state) is a located error, not a mid-flight crash."""
    pent = load_formation(ROOT / "configs/formations/pentagon.yaml")
    w = load_world(ROOT / "configs/scenarios/case3_comparison.yaml", pent)
    k = int(pent.follower_idx[0])
    z = np.zeros((1, 3))
    assert np.allclose(w.plants()[k].acceleration(11.0, z, z, z), [[1, 1, 0]])
    assert np.allclose(w.spawn_ned[:, 2], -2.0)  # 2D: flown in the plane 2 m up
    bad = tmp_path / "w.yaml"
    bad.write_text("plants:\n  3: {model: double_integrator, disturbance: {kind: step, t0: 1, value: [1, 1]}}\n")
    with pytest.raises(ConfigError, match=r"w\.yaml:2: plants\.3\.disturbance\.value: must be a number or 3"):
        load_world(bad, load_formation(CUBE))


# ---------------------------------------------------------------------- over UDP

def _airborne_trio(tmp_path, plants: str = "", altitude: float = 5.0):
    f = trio(tmp_path)
    p = tmp_path / "world.yaml"
    p.write_text(f"seed: 0\nspawn: {{airborne: true, altitude_m: {altitude}}}\n{plants}")
    return f, load_world(p, f)


async def _offboard(sim, clients, ks):
    """Stream zero-velocity setpoints to vehicles ``ks`` and switch them to OFFBOARD."""
    tasks = [asyncio.create_task(clients[k].stream(VEL_NO_YAW, 0.02, target=k + 1)) for k in ks]
    await sim.wait_sim(1.2)
    for k in ks:
        assert await clients[k].command(176, 1, 6, 0, target=k + 1) == 0
    assert all(sim.mode(k) == "OFFBOARD" for k in ks)
    return tasks


async def test_disturbance_plant_acts_through_mavlink(tmp_path, port_plan):
    """Follower 3 carries d(t) = 5 sin t (t > 0), leader 1 nothing; both hover on a zero-velocity
    setpoint in OFFBOARD. Over MAVLink, 3 swings measurably, 1 stays put."""
    f, world = _airborne_trio(tmp_path, "plants:\n  3: {model: double_integrator, "
                                        "disturbance: {kind: sinusoid, t0: 0, amplitude: 5}}\n")
    async with SimBridge(f, world, port_plan, speed=4.0, camera=False, estimate_error=False) as sim:
        clients = {k: Client(port_plan.client_offboard(k)) for k in (0, 2)}
        try:
            for c in clients.values():
                await c.connect()
            tasks = await _offboard(sim, clients, [0, 2])
            mark = {k: c.mark() for k, c in clients.items()}
            await sim.wait_sim(6.5)
            spread = {}
            for k, c in clients.items():
                c.pump()
                lp = np.array([[m.x, m.y, m.z] for _, m in c.log[mark[k]:] if m.get_type() == "LOCAL_POSITION_NED"])
                assert len(lp) > 50
                spread[k] = float(np.ptp(lp, axis=0).max())
            for t in tasks:
                t.cancel()
        finally:
            for c in clients.values():
                c.close()
    assert spread[0] < 0.05, spread
    assert spread[2] > 0.3, spread


async def test_paper_scenario_spawns_airborne_at_its_start_positions(port_plan):
    cube = load_formation(CUBE)
    world = load_world(ROOT / "configs/scenarios/case1_static.yaml", cube)
    assert world.plant_specs[cube.index(3)] is not None
    # the paper's f (2 p, ~20 m/s^2 here) would move the followers before their first GCS-rate
    # message; the plant's effect over UDP is the test above, this one checks where they start
    world = dataclasses.replace(world, plant_specs=())
    expect = world.spawn_ned
    gcs = Client(port_plan.gcs())
    try:
        async with SimBridge(cube, world, port_plan, speed=1.0, camera=False, estimate_error=False):
            first, landed = {}, {}
            for _ in range(1500):  # <= ~3 s wall
                gcs.pump()
                for _, m in gcs.log:
                    s = m.get_srcSystem()
                    if m.get_type() == "GLOBAL_POSITION_INT":
                        first.setdefault(s, (m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
                    elif m.get_type() == "EXTENDED_SYS_STATE":
                        landed.setdefault(s, m.landed_state)
                if len(first) == 8 and len(landed) == 8:
                    break
                await asyncio.sleep(0.002)
    finally:
        gcs.close()
    got = np.array([geodetic_to_ned(*first[k + 1], origin=world.origin) for k in range(8)])
    assert np.abs(got - expect).max() < 0.15, got - expect
    assert set(landed.values()) == {2}  # MAV_LANDED_STATE_IN_AIR
    assert np.allclose(expect[cube.index(3)], [7, 3, -6])


async def test_offboard_loss_with_land_action_lands(tmp_path, port_plan):
    f, world = _airborne_trio(tmp_path, altitude=2.0)
    async with SimBridge(f, world, port_plan, speed=5.0, camera=False, estimate_error=False) as sim:
        c = Client(port_plan.client_offboard(0))
        try:
            await c.connect()
            pv = await c.param_set("COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 4))[0], 6)
            assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
            (task,) = await _offboard(sim, {0: c}, [0])
            task.cancel()  # setpoints stop: COM_OF_LOSS_T (1 s) later -> LAND
            assert await sim.wait_for(lambda: sim.mode(0) == "LAND", 2.0)
            hb = await c.wait_type("HEARTBEAT", 3, custom_mode=LAND_MODE)
            assert main_mode(hb) == 4 and hb.base_mode & 128
            assert await sim.wait_for(lambda: bool(sim.fleet.landed[0]), 8.0)
            ess = await c.wait_type("EXTENDED_SYS_STATE", 3, landed_state=1)
            lp = await c.wait_type("LOCAL_POSITION_NED", 3)
            assert ess.landed_state == 1 and abs(lp.z) < 0.1
        finally:
            c.close()


async def test_do_set_mode_posctl_shows_in_heartbeat(tmp_path, port_plan):
    f, world = _airborne_trio(tmp_path)
    async with SimBridge(f, world, port_plan, speed=3.0, camera=False) as sim:
        c = Client(port_plan.client_offboard(1))
        try:
            await c.connect()
            assert await c.command(176, 1, 3, 0, target=2) == 0
            hb = await c.wait_type("HEARTBEAT", 3, custom_mode=POSCTL_MODE)
            assert hb.get_srcSystem() == 2 and sim.mode(1) == "POSCTL" and sim.mode(0) != "POSCTL"
        finally:
            c.close()


# ---------------------------------------------------------------------- the CLI

async def _cli(*args):
    import sys
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "offboard.cli", "sim", "--formation", str(CUBE), *args, cwd=ROOT,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 30)
    return proc.returncode, out.decode(), err.decode()


async def test_cli_runs_a_paper_scenario_and_a_world_file(port_plan, tmp_path):
    for scenario in ("configs/scenarios/case2_external_disturbance.yaml", "configs/worlds/cube-disturbance.yaml"):
        rc, out, err = await _cli("--scenario", scenario, "--port-offset", str(port_plan.offset),
                                  "--duration", "0.5", "--speed", "4", "--no-camera")
        assert rc == 0 and "stopped at" in out, err
    bad = tmp_path / "w.yaml"
    bad.write_text("wind:\n  velocity_ned: [0, 3]\n")
    rc, out, err = await _cli("--scenario", str(bad), "--port-offset", str(port_plan.offset))
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and "w.yaml:2: wind.velocity_ned: must be a list of 3" in lines[0], err
