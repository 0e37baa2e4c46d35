"""What the benchmark scripts share: resident memory from /proc; one daemon run in this process
while a snapshot of its counters is written to a JSON file every 0.25 s (the parent reads it);
stopping daemon processes; starting dumping daemons and waiting until they fly; the demo's world
and swarm configs for a formation."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace


def proc_rss_mb(pid: int | str = "self") -> float:
    """Resident set size of process ``pid`` (default: this one), MB; NaN when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def rss_mb() -> float:
    return proc_rss_mb("self")


def write_json(path: str | Path, obj) -> None:
    """``obj`` as JSON at ``path``, replaced atomically (a reader never sees half a file)."""
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)


async def run_dumping(daemon, snapshot, stats_path: str | Path, period_s: float = 0.25) -> int:
    """Run ``daemon`` to its end, writing ``snapshot()`` to ``stats_path`` every ``period_s`` and
    once more at the end; print the daemon's result as JSON and return its exit code."""
    async def dumper():
        while True:
            write_json(stats_path, snapshot())
            await asyncio.sleep(period_s)

    task = asyncio.create_task(dumper())
    result = await daemon.run()
    task.cancel()
    write_json(stats_path, snapshot())
    print(json.dumps(result, default=str))
    return int(result.get("exit_code", 1) or 0)


async def stop_daemons(procs, grace_s: float = 30.0) -> list[str]:
    """SIGINT to every daemon still running (its on-stop action and summary line), wait up to
    ``grace_s`` while this event loop keeps serving (the simulator runs in it), then kill what is
    left; the last 2,000 characters of each one's stderr."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    t_end = time.time() + grace_s
    while any(p.poll() is None for p in procs) and time.time() < t_end:
        await asyncio.sleep(0.1)
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()
    return [p.stderr.read()[-2000:] for p in procs]


def demo_swarm(formation: str, prefix: str, extra=None) -> SimpleNamespace:
    """The demo's world and swarm configs for ``formation`` (its default arguments), written to a new
    temporary folder: args, fpath, f (as read), f_ned, offset (free ports), world, targets, out,
    by_id (agent id -> config path). ``extra(d)`` may edit the config overrides before they are
    written."""
    from offboard.demo import cli as demo_cli
    from offboard.demo.setup import (PROFILE_REFERENCE, build_world, choose_port_offset, config_extra,
                                     leader_start_positions, load_formation_file, reference_document,
                                     resolve_formation, write_swarm_configs)

    ap = argparse.ArgumentParser()
    demo_cli.add_arguments(ap)
    args = ap.parse_args(["--formation", formation])
    fpath = resolve_formation(args.formation)
    f = load_formation_file(fpath)
    f_ned = f.embed_3d().to_frame("ned")
    offset = choose_port_offset(None, f_ned.n)
    world, targets = build_world(f, f_ned, args)
    out = Path(tempfile.mkdtemp(prefix=prefix))
    overrides = config_extra(args)
    if extra is not None:
        extra(overrides)
    cfgs = write_swarm_configs(out / "configs", fpath, port_offset=offset, law=args.law, setpoint=args.setpoint,
                               reference=reference_document(PROFILE_REFERENCE[args.profile]),
                               start_positions=leader_start_positions(f_ned, world, targets),
                               log_dir=str(out / "logs"), extra=overrides)
    by_id = {int(p.stem.removeprefix("drone")): p for p in cfgs}
    return SimpleNamespace(args=args, fpath=fpath, f=f, f_ned=f_ned, offset=offset, world=world, targets=targets,
                           out=out, by_id=by_id)


class DumpedCounters:
    """Reads the counters a daemon process dumps (``run_dumping``) and takes differences."""

    def __init__(self, path: Path):
        self.path = path

    def read(self) -> dict:
        for _ in range(50):
            try:
                return json.loads(self.path.read_text())
            except (OSError, ValueError):
                time.sleep(0.02)
        raise RuntimeError(f"no counters in {self.path}")


async def start_dumping_daemons(script: str, docs: list[dict], tmp: Path, start_at: float, duration: float,
                                procs: list, sim, cwd) -> list[DumpedCounters]:
    """One ``script --daemon DOC STATS START DURATION`` process per drone document (appended to
    ``procs`` as they start, so the caller's cleanup sees them); returns their counter readers once
    every vehicle of ``sim`` is in OFFBOARD above 4 m (RuntimeError after 90 s)."""
    import numpy as np

    stats = []
    for k, doc in enumerate(docs):
        dp, sp = tmp / f"drone{k}.json", tmp / f"stats{k}.json"
        dp.write_text(json.dumps(doc))
        procs.append(subprocess.Popen([sys.executable, script, "--daemon", str(dp), str(sp), str(start_at),
                                       f"{duration:g}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      cwd=cwd, env={**os.environ, "PYTHONUNBUFFERED": "1"}))
        stats.append(DumpedCounters(sp))
    flying = await sim.wait_for(lambda: all(sim.mode(k) == "OFFBOARD" for k in range(sim.n))
                                and bool(np.all(-sim.fleet.pos[:, 2] > 4.0)), 90.0)
    if not flying:
        raise RuntimeError(f"not all flying: modes {[sim.mode(k) for k in range(sim.n)]}")
    return stats
