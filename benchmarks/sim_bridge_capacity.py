"""How many vehicles one sim_bridge process keeps in real time on one core.

Setup per trial (N vehicles): the simulator runs in a child process pinned to one CPU core, at
250 Hz physics with its default telemetry (LOCAL_POSITION_NED and ATTITUDE_QUATERNION at 30 Hz plus
the rest, docs/simulator.md) on both links, estimate error and setpoint delay on, camera off
(``--camera`` turns it on). This process, pinned to another core, is every vehicle's offboard
program: it streams velocity setpoints at 50 Hz to each vehicle (pre-encoded pymavlink frames),
switches all of them to OFFBOARD and arms them, and drains (counts, does not parse) all telemetry.
The child reports its sim clock, worst lag and CPU time over the measurement window.

"Keeps real time": over the window the sim clock advanced >= 99 % of the wall time, the worst lag
behind the schedule stayed < 50 ms, and every vehicle was in OFFBOARD. On a shared machine other
processes steal the core, so the script also reports the CPU time the server needed per sim
second ("core/s"); the CPU capacity is the largest N needing <= 0.9 core (10 % headroom). Ports: N >= 40 overlaps PX4's
14540+k / 14580+k ranges, so the trial uses sim_bridge.server.CustomPortPlan with separate bases.

    python benchmarks/sim_bridge_capacity.py [--counts 50,100,150,200,250] [--seconds 8]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402


def grid_formation(n: int):
    from offboard.formation import make_formation
    side = int(np.ceil(np.sqrt(n)))
    ids = list(range(1, n + 1))
    pos = np.array([[2.0 * (k // side), 2.0 * (k % side)] for k in range(n)])
    edges = []
    for k in range(n):
        for dk in (1, side, side + 1):
            j = k + dk
            if j < n and (dk == side or (k % side) + 1 < side or dk == side):
                edges.append((ids[k], ids[j]))
    return make_formation(f"grid{n}", ids, ids[:2], edges, None, "ned", nominal_positions=pos)


def port_plan(n: int, offset: int):
    from sim_bridge.server import CustomPortPlan
    return CustomPortPlan(offset, vehicle_base=20000, client_base=20000 + n + 10, gcs_vehicle_base=20000 + 2 * n + 20,
                          gcs_port=20000 + 3 * n + 30, camera_base=20000 + 3 * n + 40)


# ------------------------------------------------------------------ child: the simulator

async def serve(n: int, offset: int, seconds: float, warmup: float, camera: bool) -> None:
    from sim_bridge.server import SimBridge
    f = grid_formation(n)
    async with SimBridge(f, None, port_plan(n, offset), speed=1.0, camera=camera) as sim:
        print(json.dumps({"ready": True}), flush=True)
        await asyncio.sleep(warmup)
        loop = asyncio.get_running_loop()
        t0, w0, c0, b0 = sim.t, loop.time(), time.process_time(), sim.busy_s
        sim.max_lag_s = 0.0
        await asyncio.sleep(seconds)
        w1 = loop.time()
        lag_now = (w1 - w0) - (sim.t - t0)
        modes = [sim.mode(k) for k in range(n)]
        sent = sum(c["sent"] for c in sim.counters)
        sp = sum(c["setpoints"] for c in sim.counters)
        print(json.dumps({"n": n, "sim_s": sim.t - t0, "wall_s": w1 - w0, "cpu_s": time.process_time() - c0,
                          "busy_s": sim.busy_s - b0, "max_lag_s": sim.max_lag_s, "lag_end_s": lag_now,
                          "offboard": modes.count("OFFBOARD"), "armed": sum(sim.armed(k) for k in range(n)),
                          "messages_sent": sent, "setpoints_received": sp}), flush=True)


# ------------------------------------------------------------------ parent: the load

class Drain(asyncio.DatagramProtocol):
    def __init__(self, stats):
        self.stats = stats

    def datagram_received(self, data, addr):
        self.stats[0] += 1
        self.stats[1] = addr


async def load(n: int, offset: int, proc, seconds: float) -> dict:
    from pymavlink.dialects.v20 import common as mavlink2
    pp = port_plan(n, offset)
    loop = asyncio.get_running_loop()
    stats = [[0, None] for _ in range(n)]
    transports = []
    for k in range(n):
        tr, _ = await loop.create_datagram_endpoint(lambda k=k: Drain(stats[k]), local_addr=("127.0.0.1", pp.client_offboard(k)))
        transports.append(tr)
    gcs, _ = await loop.create_datagram_endpoint(lambda: Drain([0, None]), local_addr=("127.0.0.1", pp.gcs()))
    enc = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    frames = [enc.set_position_target_local_ned_encode(0, k + 1, 1, 1, 3527, 0, 0, 0, 0.3, 0.0, -0.5, 0, 0, 0, 0, 0).pack(enc)
              for k in range(n)]
    mode = [enc.command_long_encode(k + 1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0).pack(enc) for k in range(n)]
    arm = [enc.command_long_encode(k + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc) for k in range(n)]
    line = await loop.run_in_executor(None, proc.stdout.readline)
    if not line:
        raise RuntimeError(f"simulator child for N={n} exited: {proc.wait()}")

    async def stream():
        period = 1.0 / 50.0
        t_next = loop.time()
        while True:
            for k in range(n):
                transports[k].sendto(frames[k], ("127.0.0.1", pp.vehicle_offboard(k)))
            t_next += period
            await asyncio.sleep(max(0.0, t_next - loop.time()))

    task = asyncio.create_task(stream())
    await asyncio.sleep(1.5)  # > 1 s of proof-of-life stream
    for k in range(n):
        transports[k].sendto(mode[k], ("127.0.0.1", pp.vehicle_offboard(k)))
        transports[k].sendto(arm[k], ("127.0.0.1", pp.vehicle_offboard(k)))
    line = await loop.run_in_executor(None, proc.stdout.readline)
    task.cancel()
    if not line:
        raise RuntimeError(f"simulator child for N={n} exited: {proc.wait()}")
    for tr in transports:
        tr.close()
    gcs.close()
    res = json.loads(line)
    res["telemetry_datagrams_received"] = sum(s[0] for s in stats)
    return res


def trial(n: int, seconds: float, camera: bool) -> dict:
    from offboard.ports import udp_port_free
    for attempt in range(20):
        offset = 100 * attempt
        pp = port_plan(n, offset)
        ports = [pp.vehicle_offboard(k) for k in range(n)] + [pp.client_offboard(k) for k in range(n)] + \
                [pp.vehicle_gcs(k) for k in range(n)] + [pp.gcs()]
        if all(udp_port_free(p) for p in ports):
            break
    warmup = 3.0
    cmd = [sys.executable, __file__, "--serve", str(n), "--offset", str(offset), "--seconds", str(seconds),
           "--warmup", str(warmup)] + (["--camera"] if camera else [])
    cpus = sorted(os.sched_getaffinity(0))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True,
                            preexec_fn=lambda: os.sched_setaffinity(0, {cpus[0]}))
    if len(cpus) > 1:
        os.sched_setaffinity(0, set(cpus[1:]))
    try:
        return asyncio.run(load(n, offset, proc, seconds))
    finally:
        proc.wait(timeout=30)


def keeps_real_time(r: dict) -> bool:
    return r["sim_s"] >= 0.99 * r["wall_s"] and r["max_lag_s"] < 0.05 and r["offboard"] == r["n"]


def core_per_sim_second(r: dict) -> float:
    return r["cpu_s"] / max(r["sim_s"], 1e-9)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="50,100,150,200,250")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--camera", action="store_true")
    ap.add_argument("--serve", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--offset", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--warmup", type=float, default=3.0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.serve:
        asyncio.run(serve(a.serve, a.offset, a.seconds, a.warmup, a.camera))
        return 0
    best = 0
    best_cpu = 0
    print(f"sim_bridge capacity: 250 Hz physics, default telemetry, 50 Hz setpoints per vehicle, "
          f"camera {'on' if a.camera else 'off'}, server pinned to one core")
    print(f"{'N':>5} {'sim/wall':>8} {'max lag ms':>10} {'core/s':>6} {'offboard':>8} "
          f"{'tx msg/s':>9} {'rx sp/s':>8}  real time")
    for n in [int(x) for x in a.counts.split(",")]:
        r = trial(n, a.seconds, a.camera)
        ok = keeps_real_time(r)
        core = core_per_sim_second(r)
        print(f"{n:>5} {r['sim_s'] / r['wall_s']:>8.3f} {r['max_lag_s'] * 1000:>10.1f} {core:>6.2f} "
              f"{r['offboard']:>8} {r['messages_sent'] / r['wall_s']:>9.0f} {r['setpoints_received'] / r['wall_s']:>8.0f}"
              f"  {'yes' if ok else 'NO'}", flush=True)
        if ok:
            best = max(best, n)
        if core <= 0.9 and r["offboard"] == n:
            best_cpu = max(best_cpu, n)
    print(f"capacity: {best} vehicles kept in real time (wall clock) by one process on one core; "
          f"CPU capacity (<= 0.9 core per sim second): {best_cpu}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
