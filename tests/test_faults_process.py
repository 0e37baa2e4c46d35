"""Process faults on the built-in simulator (real MAVLink over UDP, free ports), square formation:

- a follower's daemon (an `offboard run` process) SIGKILLed mid-flight: the simulator's
  offboard-loss failsafe takes over COM_OF_LOSS_T after the last setpoint (COM_OBL_RC_ACT = 5:
  Hold, as PX4); restarted, it rejoins: its first setpoints are continuous with the vehicle's state
  (no saturation spike) and it flies the formation again;
- the simulator restarted under running daemons: they declare the link lost, wait, re-handshake
  (arm, climb, OFFBOARD) with the new simulator and fly on;
- the camera process (`offboard camera`, the SITL virtual camera) SIGKILLed and restarted: the
  followers hold position (still OFFBOARD), then resume.

Asserted: behaviours (modes, transitions, continuity), with generous time bounds (shared machine).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from offboard.config import config_from_dict
from offboard.demo.setup import swarm_documents
from offboard.daemon import Daemon
from offboard.flightlog import read_log
from offboard.formation_file import load_formation
from offboard.safety import Mode
from sim_bridge.server import SimBridge
from sim_bridge.world_config import WorldConfig

ROOT = Path(__file__).resolve().parents[1]
SQUARE = ROOT / "configs" / "drones" / "px4-sitl" / "square.yaml"
PHYSICS_HZ = 125.0
RATE_HZ = 25.0
EXTRA = {"bearings": {"max_age_s": 1.5}, "timeouts": {"link_loss_s": 3.0, "bearing_loss_s": 1.0}}
SHIFT = [[0, 0, 0], [0, 0, 0], [0.8, -0.6, 0], [-0.7, 0.9, 0]]
VICTIM = 3  # index k of the follower whose daemon is killed (agent 4)


def kill_left(*procs) -> None:
    """Kill and reap the child processes a test left running (None: never started)."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
            p.wait()


def world_of(f):
    w = WorldConfig.default(f)
    return dataclasses.replace(w, spawn=tuple(map(tuple, w.spawn_ned + np.asarray(SHIFT, float))))


def documents(plan, tmp_path, world):
    return swarm_documents(SQUARE, port_offset=plan.offset, homes=world.home_ned, altitude=5.0,
                           log_dir=str(tmp_path / "logs"), extra=EXTRA, rate_hz=RATE_HZ)


def offboard(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "offboard.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})


async def finish(proc: subprocess.Popen, timeout: float = 40.0) -> tuple[str, str]:
    """Wait for a child without blocking the event loop (the simulator runs in it)."""
    end = time.time() + timeout
    while proc.poll() is None and time.time() < end:
        await asyncio.sleep(0.1)
    return proc.communicate(timeout=5)


def states(d) -> list[Mode]:
    return [t.new for t in d.sup.transitions]


async def stop_all(stop, tasks) -> list[dict]:
    stop.set()
    return await asyncio.wait_for(asyncio.gather(*tasks), 30.0)


def flying_rows(log_path):
    """The flight log's rows in FLYING: (t, velocity (n,3), setpoint (n,3), kind)."""
    lg = read_log(log_path)
    d = lg.data
    m = d["state"] == "flying"
    v = np.column_stack([d["vx"], d["vy"], d["vz"]])[m]
    sp = np.column_stack([d["sp_x"], d["sp_y"], d["sp_z"]])[m]
    return d["t"][m], v, sp, d["sp_kind"][m]


@pytest.mark.timeout(150)
async def test_sigkill_failsafe_then_restart_rejoins_without_a_jump(port_plan, tmp_path):
    f = load_formation(SQUARE)
    world = world_of(f)
    docs = documents(port_plan, tmp_path, world)
    cfg_path = tmp_path / "victim.yaml"
    # SIGKILL loses the rows not yet flushed: flush often, the test reads the killed daemon's log
    docs[VICTIM].setdefault("log", {})["flush_s"] = 0.2
    cfg_path.write_text(yaml.safe_dump(docs[VICTIM]))
    cfgs = [config_from_dict(d) for d in docs]
    stop = asyncio.Event()
    async with SimBridge(f, world, port_plan, physics_hz=PHYSICS_HZ) as sim:
        start = time.time() + 14.0
        ds = [Daemon(c, start_at=start, stop=stop) for c in cfgs[:VICTIM]]
        tasks = [asyncio.create_task(d.run()) for d in ds]
        # the recommended COM_OBL_RC_ACT = 5 (docs/field-deployment.md): PX4 holds where it is
        # (the default 0, Return without RC, is the link-loss test in tests/test_daemon_flight.py)
        sim.params[VICTIM].set_local("COM_OBL_RC_ACT", 5)
        proc = offboard("run", cfg_path, "--start-at", f"{start:.3f}")
        proc2 = None
        try:
            assert await sim.wait_for(lambda: all(d.sup.mode == Mode.FLYING for d in ds) and sim.mode(VICTIM) == "OFFBOARD"
                                      and time.time() > start + 3.0, 60.0), (sim.mode(VICTIM), [d.sup.mode for d in ds])
            commander = sim.vehicles[VICTIM]
            losses_before = commander.offboard_losses
            proc.send_signal(signal.SIGKILL)
            await finish(proc)
            t_kill = sim.t
            assert await sim.wait_for(lambda: sim.mode(VICTIM) != "OFFBOARD", 10.0)
            lost = [t for t, e in commander.events if e == "offboard lost"][-1]
            com_of_loss_t = commander.params["COM_OF_LOSS_T"]
            failsafe_mode = sim.mode(VICTIM)
            # the failsafe fired COM_OF_LOSS_T (+ PX4's ~50 ms) after the last setpoint, which came
            # right before the kill (sim time: the simulator's own clock, immune to the loaded machine)
            assert commander.offboard_losses == losses_before + 1
            gap = lost - commander.last_sp_t
            assert gap == pytest.approx(com_of_loss_t + 0.05, abs=0.03)
            assert t_kill - 1.0 < commander.last_sp_t <= t_kill + 0.2
            assert sim.armed(VICTIM) and -sim.fleet.pos[VICTIM, 2] > 2.0  # still flying, under PX4's control

            await asyncio.sleep(1.0)
            proc2 = offboard("run", cfg_path, "--start-at", f"{start:.3f}")
            assert await sim.wait_for(lambda: sim.mode(VICTIM) == "OFFBOARD", 60.0), sim.mode(VICTIM)
            await asyncio.sleep(6.0)  # fly the formation again
            mode_after = sim.mode(VICTIM)
            proc2.send_signal(signal.SIGTERM)
            out, err = await finish(proc2)
            results = await stop_all(stop, tasks)
        finally:
            kill_left(proc, proc2)
    print(f"SIGKILL: failsafe {failsafe_mode} {gap:.3f} s after the last setpoint "
          f"(COM_OF_LOSS_T {com_of_loss_t:g} s); kill at sim t {t_kill:.2f}")
    assert failsafe_mode == "HOLD"  # COM_OBL_RC_ACT = 5 -> Hold (PX4 facts)
    assert mode_after == "OFFBOARD"
    assert proc2.returncode == 0, err[-3000:]
    summary = json.loads(out.strip().splitlines()[-1])
    first_log = next(p for p in (tmp_path / "logs").glob("vehicle4-*.csv") if p != Path(summary["log"]))
    assert [r["exit_code"] for r in results] == [0] * VICTIM
    # the restarted daemon rejoined: handshake with the RTL-flying vehicle, then FLYING (mission time continues)
    lg = read_log(summary["log"])
    assert "flying" in set(lg.data["state"])
    t, v, sp, kind = flying_rows(summary["log"])
    _, _, sp_before, _ = flying_rows(first_log)
    first = slice(0, 10)  # the first setpoints after the rejoin (0.4 s at 25 Hz)
    assert set(kind[first]) == {"velocity"}
    limits = config_from_dict(docs[VICTIM]).limits
    to_state = np.linalg.norm(sp[0] - v[0])  # the first setpoint against the vehicle's velocity
    to_before = np.linalg.norm(sp[0] - sp_before[-1])  # ... against the last one before the kill
    steps = np.linalg.norm(np.diff(sp[first], axis=0), axis=1)
    speed = np.linalg.norm(sp[first], axis=1)
    print(f"rejoin: first setpoint {np.round(sp[0], 2)} vs velocity {np.round(v[0], 2)} ({to_state:.2f} m/s) "
          f"vs the last before the kill {np.round(sp_before[-1], 2)} ({to_before:.2f} m/s); largest step over "
          f"the first 10 ticks {steps.max():.3f} m/s; speed max {speed.max():.2f} m/s (limit {limits.max_speed:g})")
    # continuous: the first command is the law's answer to the error built up while the vehicle held
    # (well under the limit, not a saturated jump) and the stream is smooth from its first tick
    assert to_state < 0.75 * limits.max_speed and to_before < 0.75 * limits.max_speed
    assert speed.max() < 0.9 * limits.max_speed  # no saturation spike
    assert steps.max() < 0.3, steps  # smooth from tick to tick


@pytest.mark.timeout(150)
async def test_simulator_restart_under_running_daemons(port_plan, tmp_path):
    f = load_formation(SQUARE)
    world = world_of(f)
    cfgs = [config_from_dict(d) for d in documents(port_plan, tmp_path, world)]
    stop = asyncio.Event()
    async with SimBridge(f, world, port_plan, physics_hz=PHYSICS_HZ) as sim:
        start = time.time() + 14.0
        ds = [Daemon(c, start_at=start, stop=stop) for c in cfgs]
        tasks = [asyncio.create_task(d.run()) for d in ds]
        assert await sim.wait_for(lambda: all(d.sup.mode == Mode.FLYING for d in ds), 60.0), [d.sup.mode for d in ds]
        await asyncio.sleep(2.0)
    # the simulator is gone: the daemons declare the link lost, stop streaming and wait
    ok = False
    for _ in range(150):
        await asyncio.sleep(0.1)
        if all(d.sup.mode == Mode.LINK_LOST for d in ds):
            ok = True
            break
    assert ok, [d.sup.mode for d in ds]
    sent = [d.sender.counts["sent"] for d in ds]
    await asyncio.sleep(1.0)
    assert [d.sender.counts["sent"] for d in ds] == sent  # nothing streamed into the void
    assert not any(t.done() for t in tasks)
    async with SimBridge(f, world, port_plan, physics_hz=PHYSICS_HZ) as sim2:  # a fresh simulator: on the ground
        assert await sim2.wait_for(lambda: all(d.sup.mode == Mode.FLYING for d in ds)
                                   and all(sim2.mode(k) == "OFFBOARD" for k in range(f.n)), 60.0), \
            ([d.sup.mode for d in ds], [sim2.mode(k) for k in range(f.n)])
        airborne = -sim2.fleet.pos[:, 2]
        results = await stop_all(stop, tasks)
        modes = [sim2.mode(k) for k in range(f.n)]
    for d in ds:
        s = states(d)
        i = s.index(Mode.LINK_LOST)
        assert s[i + 1] == Mode.HANDSHAKE and Mode.FLYING in s[i + 1:], s
    assert np.all(airborne > 3.0), airborne  # re-armed and climbed again
    assert [r["exit_code"] for r in results] == [0] * f.n and modes == ["HOLD"] * f.n


@pytest.mark.timeout(150)
async def test_camera_process_killed_and_restarted(port_plan, tmp_path):
    f = load_formation(SQUARE)
    world = world_of(f)
    cfgs = [config_from_dict(d) for d in documents(port_plan, tmp_path, world)]
    camera_argv = ["camera", "--formation", SQUARE, "--port-offset", port_plan.offset, "--gcs-host", "127.0.0.1",
                   "--rate", "30", "--stats-every", "0"]
    stop = asyncio.Event()
    followers = [k for k, c in enumerate(cfgs) if not c.is_leader]
    cam = cam2 = None
    async with SimBridge(f, world, port_plan, physics_hz=PHYSICS_HZ, camera=False) as sim:
        try:
            cam = offboard(*camera_argv)
            start = time.time() + 14.0
            ds = [Daemon(c, start_at=start, stop=stop) for c in cfgs]
            tasks = [asyncio.create_task(d.run()) for d in ds]
            fl = [ds[k] for k in followers]
            assert await sim.wait_for(lambda: all(d.sup.mode == Mode.FLYING for d in ds) and time.time() > start + 2.0,
                                      60.0), [d.sup.mode for d in ds]
            assert all(d.book.accepted_total > 0 for d in fl)  # the camera process feeds the followers
            cam.send_signal(signal.SIGKILL)
            await finish(cam)
            assert await sim.wait_for(lambda: all(d.sup.mode == Mode.HOLD_BEARINGS for d in fl), 10.0), \
                [d.sup.mode for d in fl]
            # a follower enters the hold at formation speed, brakes past its hold point and comes
            # back within a few seconds (the overshoot varies with its speed and the machine's load):
            # sampled in the daemon's own frame for 10 s
            off_hold = []
            for _ in range(100):
                off_hold.append([np.linalg.norm(d.position()[0] - d.hold_point) for d in fl])
                await asyncio.sleep(0.1)
            off_hold = np.array(off_hold)
            held_modes = [sim.mode(k) for k in followers]
            cam2 = offboard(*camera_argv)
            assert await sim.wait_for(lambda: all(d.sup.mode == Mode.FLYING for d in fl), 40.0), [d.sup.mode for d in fl]
            await asyncio.sleep(2.0)
            resumed = [d.sup.mode for d in fl]
            results = await stop_all(stop, tasks)
        finally:
            kill_left(cam, cam2)
    print(f"camera restart: followers at most {np.round(off_hold.max(0), 3).tolist()} m from their hold points, "
          f"{np.round(off_hold[-50:].mean(0), 3).tolist()} m on average in the last 5 s")
    assert held_modes == ["OFFBOARD"] * len(followers)  # holding inside OFFBOARD, not a failsafe
    # measured on an idle machine: at most 0.6-0.9 m (the braking overshoot), then a slow
    # oscillation of the velocity loop's integrator around the point, 0.1-0.45 m in the last 5 s
    assert np.all(off_hold.max(0) < 2.0), off_hold[::10]
    assert np.all(off_hold[-50:].mean(0) < 0.6), off_hold[::10]
    assert resumed == [Mode.FLYING] * len(followers)
    for d in fl:
        s = states(d)
        assert Mode.LINK_LOST not in s
        i = s.index(Mode.HOLD_BEARINGS)
        assert Mode.FLYING in s[i + 1:]
    assert [r["exit_code"] for r in results] == [0] * f.n
