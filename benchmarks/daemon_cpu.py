"""CPU per daemon in FLYING at 50 Hz, the link's message rates by id, and the bearing-in ->
setpoint-out latency histogram, flying N daemons against the built-in simulator.

The demo's set-up (formation, drone configs, simulator in this process on free ports, the daemon
command line ``python -m offboard.cli run CONFIG --start-at T --duration D``). Each daemon is run
with ``OFFBOARD_PERF_OUT`` set: it measures, itself, its CPU (os.times) from its first FLYING tick
to its last, and the time from each bearing frame's arrival (the kernel's receive stamp of its
datagram, SO_TIMESTAMPNS) to the setpoint that acted on it leaving ``sendto`` (a preallocated ring; nothing is measured when the
variable is unset). ``--set KEY=VALUE`` adds a drone-config override (e.g. control.trigger=frame).

    python benchmarks/daemon_cpu.py [--formation cube] [--duration 40] [--set control.trigger=frame] [--profile 3]
    python benchmarks/daemon_cpu.py --only 3     # one daemon on the machine, as on a companion computer
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import demo_swarm  # noqa: E402

NAMES = {0: "HEARTBEAT", 1: "SYS_STATUS", 22: "PARAM_VALUE", 30: "ATTITUDE", 31: "ATTITUDE_QUATERNION",
         32: "LOCAL_POSITION_NED", 33: "GLOBAL_POSITION_INT", 77: "COMMAND_ACK", 148: "AUTOPILOT_VERSION",
         242: "HOME_POSITION", 245: "EXTENDED_SYS_STATE", 253: "STATUSTEXT"}


def _set(extra: dict, key: str, value: str) -> None:
    import yaml

    *path, last = key.split(".")
    d = extra
    for p in path:
        d = d.setdefault(p, {})
    d[last] = yaml.safe_load(value)


async def fly(formation: str, duration: float, overrides: list[str], profile: int | None = None,
              prof_path: Path | None = None, only: set[int] | None = None) -> tuple[list[dict], list[dict]]:
    from offboard.demo.processes import Swarm, proc_cpu_seconds
    from offboard.core.ports import PortPlan
    from sim_bridge.server import SimBridge

    def apply_overrides(extra: dict) -> None:
        for kv in overrides:
            key, _, value = kv.partition("=")
            _set(extra, key, value)

    s = demo_swarm(formation, "daemon_cpu_", extra=apply_overrides)
    args, f, f_ned, offset, world, out, by_id = s.args, s.f, s.f_ned, s.offset, s.world, s.out, s.by_id
    sim = SimBridge(f, world, PortPlan(offset), speed=1.0, seed=args.seed)
    await sim.start()
    swarm = Swarm(grace=5.0)
    children, perf_paths, samples = {}, {}, {}
    try:
        start_at = time.time() + 16.0 + 1.4 * f_ned.n  # the demo's lead
        for a in f_ned.ids:
            if only and a not in only:
                continue
            perf_paths[a] = out / f"perf{a}.json"
            env = {**os.environ, "OFFBOARD_PERF_OUT": str(perf_paths[a])}
            argv = [sys.executable, "-m", "offboard.cli", "run", str(by_id[a]), "--start-at", f"{start_at:.3f}",
                    "--duration", f"{duration:g}"]
            if a == profile:  # this one under cProfile (its own CPU figures are then ~1.5x)
                argv[1:1] = ["-m", "cProfile", "-o", str(prof_path)]
            children[a] = await swarm.start(f"daemon{a}", argv, out / "daemons", env=env)
        # an outside view as well: /proc CPU between 5 s into the flight and 2 s before its end
        await asyncio.sleep(max(start_at + 5.0 - time.time(), 0))
        t_a, cpu_a = time.monotonic(), {a: proc_cpu_seconds(c.pid) for a, c in children.items()}
        await asyncio.sleep(max(duration - 7.0, 1.0))
        t_b, cpu_b = time.monotonic(), {a: proc_cpu_seconds(c.pid) for a, c in children.items()}
        for a in children:
            if cpu_a[a] is not None and cpu_b[a] is not None:
                samples[a] = (cpu_b[a] - cpu_a[a]) / (t_b - t_a)
        await swarm.wait_all(60.0)
    finally:
        await swarm.stop()
        await sim.stop()
    rows = []
    for a, c in children.items():
        perf = json.loads(perf_paths[a].read_text()) if perf_paths[a].exists() else {}
        summary = c.last_json() or {}
        rows.append({"id": a, "returncode": c.returncode, "proc_cpu": samples.get(a), "perf": perf,
                     "bearing_error": summary.get("bearing_error"), "role": summary.get("role")})
    return rows, [{"load": os.getloadavg()[0]}]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formation", default="cube")
    ap.add_argument("--duration", type=float, default=40.0, help="mission seconds flown (FLYING)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="drone-config override")
    ap.add_argument("--profile", type=int, metavar="ID", help="run daemon ID under cProfile and print its top functions")
    ap.add_argument("--only", metavar="ID[,ID]", help="start only these daemons (one per companion computer, as "
                    "deployed: the other vehicles stay on the ground, so the bearing error means nothing)")
    a = ap.parse_args()
    only = {int(x) for x in a.only.split(",")} if a.only else None
    prof_path = Path(tempfile.mkdtemp(prefix="daemon_prof_")) / f"daemon{a.profile}.prof" if a.profile else None
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} (1 min) at start; "
          f"formation {a.formation}, {a.duration:g} s flown, overrides {a.set or 'none'}"
          + (f", only daemons {sorted(only)}" if only else ""))
    rows, (end,) = asyncio.run(fly(a.formation, a.duration, a.set, a.profile, prof_path, only))
    print("latency: from the bearing datagram's kernel arrival stamp to sendto of the setpoint that used it; "
          "'own p50/p99': from its dequeue in the daemon's bearing task (the process's own part, without the "
          "wait to be scheduled)")
    print(f"{'daemon':>7} {'role':>8} {'CPU % (self)':>12} {'CPU % (/proc)':>13} {'ticks/s':>7} "
          f"{'lat p50':>7} {'p90':>6} {'p99':>6} {'max ms':>6} {'own p50':>7} {'p99':>6} {'bearing err':>11}")
    all_lat = []
    for r in rows:
        p = r["perf"]
        wall = p.get("flying_wall_s") or float("nan")
        lat, own = p.get("latency_ms", {}), p.get("latency_in_process_ms", {})
        fmt = lambda x, w=6: f"{x:>{w}.2f}" if isinstance(x, (int, float)) and x == x else f"{'-':>{w}}"  # noqa: E731
        print(f"{r['id']:>7} {str(r['role']):>8} {fmt(100 * p.get('flying_cpu_s', float('nan')) / wall, 12)} "
              f"{fmt(None if r['proc_cpu'] is None else 100 * r['proc_cpu'], 13)} "
              f"{fmt(p.get('ticks', 0) / wall if wall == wall else None, 7)} {fmt(lat.get('p50'), 7)} "
              f"{fmt(lat.get('p90'))} {fmt(lat.get('p99'))} {fmt(lat.get('max'))} {fmt(own.get('p50'), 7)} "
              f"{fmt(own.get('p99'))} {fmt(r['bearing_error'], 11)}")
        if lat.get("histogram"):
            all_lat.append(np.array(lat["histogram"]))
    if all_lat:
        edges = ["0", "0.25", "0.5", "1", "2", "5", "10", "15", "20", "25", "40", "inf"]
        h = np.sum(all_lat, axis=0)
        print("latency histogram, all followers (ms: count):",
              ", ".join(f"{edges[i]}-{edges[i + 1]}: {int(n)}" for i, n in enumerate(h) if n))
    first = next((r["perf"] for r in rows if r["perf"].get("rx_by_id")), None)
    if first:
        age = first.get("link_age_s") or float("nan")
        print(f"daemon {rows[0]['id']} link, messages/s by id over its {age:.0f} s (received; of those skipped):")
        for k, n in sorted(first["rx_by_id"].items(), key=lambda kv: int(kv[0])):
            skipped = first.get("skipped_by_id", {}).get(k, 0)
            print(f"  {int(k):>4} {NAMES.get(int(k), '?'):<22} {n / age:6.1f}  skipped {skipped / age:6.1f}")
    cpus = [100 * r["perf"]["flying_cpu_s"] / r["perf"]["flying_wall_s"] for r in rows
            if r["perf"].get("flying_wall_s")]
    print(f"CPU per daemon in FLYING: mean {np.mean(cpus):.2f} %, max {np.max(cpus):.2f} % of a core "
          f"(target 2 %); load average {end['load']:.2f} at end" if cpus else "no perf figures")
    if prof_path is not None and prof_path.exists():
        import pstats

        print(f"daemon {a.profile} under cProfile ({prof_path}), top 30 by own time:")
        pstats.Stats(str(prof_path)).sort_stats("tottime").print_stats(30)
    return 0 if all(r["returncode"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
