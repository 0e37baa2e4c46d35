"""``offboard demo`` run: the simulator in this event loop, one ``offboard run`` process per drone,
truth sampled at SAMPLE_HZ, the status line, an orderly stop; then the report."""

from __future__ import annotations

import asyncio
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..configfile import ConfigError
from ..formation import Formation
from offboard.core import clock
from offboard.core.ports import PortPlan
from .processes import Swarm, children_cpu_seconds, proc_cpu_seconds, self_cpu_seconds
from .report import Trace, agent_bearing_errors, report
from .setup import (DEFAULT_EDGE_BOUND, LAUNCH_STAGGER_S, PROFILE_REFERENCE, DemoError,
                    build_world, choose_port_offset, config_extra, default_lead, default_out_dir, leader_start_positions,
                    load_formation_file, reference_document, resolve_formation, write_swarm_configs)
from .status import StatusPrinter

SAMPLE_HZ = 10.0
# Daemons run at the simulator's priority: niced daemons lose bearings (read late -> stale) as
# soon as anything else loads the machine. Their start-up is staggered instead.
DAEMON_NICE = 0
DAEMON_COMMAND = [sys.executable, "-m", "offboard.cli", "run"]  # + CONFIG --start-at T --duration S
CPU_PER_DAEMON = 0.12   # cores, measured (docs/demo.md)
CPU_SIMULATOR = 0.3


class _Stopping:
    """``async with``: stop an already started simulator on the way out."""

    def __init__(self, sim):
        self.sim = sim

    async def __aenter__(self):
        return self.sim

    async def __aexit__(self, *exc) -> None:
        await self.sim.stop()


@dataclass
class RunResult:
    trace: Trace
    wall_s: float
    cpu: dict
    daemons: list[dict]
    crashed: list[str]
    interrupted: bool


async def fly(args, formation: Formation, fpath: Path, out: Path, offset: int, status: StatusPrinter) -> RunResult:
    from sim_bridge.server import SimBridge

    from ..control.fast import FAST_LAWS, kernel_cached
    from ..daemon.compile_cache import warm

    f_ned = formation.embed_3d().to_frame("ned")
    ids = f_ned.ids
    n = f_ned.n
    ref = PROFILE_REFERENCE[args.profile]
    try:
        world, targets = build_world(formation, f_ned, args)
    except ConfigError as exc:
        raise DemoError(f"--formation: {exc} (the demo needs leader_positions)") from None
    start_pos = leader_start_positions(f_ned, world, targets)
    cfg_paths = write_swarm_configs(out / "configs", fpath, port_offset=offset, law=args.law, gains=parse_gains(args),
                                    setpoint=args.setpoint, reference=reference_document(ref),
                                    start_positions=start_pos, log_dir=str((out / "logs").resolve()),
                                    extra=config_extra(args))
    by_id = {int(p.stem.removeprefix("drone")): p for p in cfg_paths}
    lead = args.lead if args.lead is not None else default_lead(n)
    swarm = Swarm(grace=5.0)
    samples_t, samples_p, samples_v, lags = [], [], [], []
    sim_clock: list[tuple[float, float]] = []  # (wall monotonic, simulator seconds)
    crashed: list[str] = []
    interrupted = False
    cpu_last: dict[str, float] = {}
    wall0, cpu0, child0 = time.monotonic(), self_cpu_seconds(), children_cpu_seconds()
    if args.law in FAST_LAWS and not kernel_cached(args.law):
        status.message(f"offboard demo: compiling {args.law} for the daemons (once; numba caches it)")
    warm([args.law] if args.law in FAST_LAWS else [])  # the daemons then load it: none compiles in flight
    # built right before it starts: its camera clock (UNIX stamps on bearings) starts at construction
    sim = SimBridge(formation, world, PortPlan(offset), speed=1.0, seed=args.seed)
    try:
        await sim.start()
    except OSError as exc:
        raise DemoError(f"{exc} (another program took a port after the check; run again)") from None
    async with _Stopping(sim):
        start_at = time.time() + lead  # for the daemons' --start-at (system clock, UNIX s)
        start = clock.from_system(start_at)  # the same instant on the step-free clock used here
        try:
            for a in ids:
                argv = [*DAEMON_COMMAND, str(by_id[a]), "--start-at", f"{start_at:.3f}", "--duration", f"{args.duration:g}"]
                await swarm.start(f"daemon{a}", argv, out / "daemons", nice=DAEMON_NICE)
                await asyncio.sleep(LAUNCH_STAGGER_S)  # spread the imports' CPU burst (~1.5 CPU-s each)
            status.message(f"offboard demo: {n} daemons started (ports offset {offset}); formation start in "
                           f"{lead:.0f} s, then {args.duration:g} s of formation flight")
            end_by = start + args.duration
            next_status = 0.0
            period = 1.0 / SAMPLE_HZ
            tick = time.monotonic()
            while True:
                now = clock.now()
                # the simulator's own clock on the UNIX time line (lags `now` if it fell behind)
                samples_t.append(sim.wall_time(sim.t) - start)
                samples_p.append(sim.fleet.pos.copy())
                samples_v.append(sim.fleet.vel.copy())
                lags.append(now - sim.wall_time(sim.t))  # simulator clock behind the wall clock, s
                sim_clock.append((time.monotonic(), sim.t))
                if time.monotonic() >= next_status:
                    next_status = time.monotonic() + 1.0
                    for c in swarm.running():
                        v = proc_cpu_seconds(c.pid)
                        if v is not None:
                            cpu_last[c.name] = v
                    errs = agent_bearing_errors(f_ned, samples_p[-1][None])[0]
                    w = sim_clock[-min(len(sim_clock), 11)]  # the last second
                    rt = (sim_clock[-1][1] - w[1]) / (sim_clock[-1][0] - w[0]) if sim_clock[-1][0] > w[0] else 1.0
                    status.show(now - start, [sim.mode(k) for k in range(n)], [sim.armed(k) for k in range(n)],
                                samples_p[-1], errs, rt)
                bad = swarm.failed()
                if bad:
                    crashed = [c.name for c in bad]
                    break
                if not swarm.running():
                    break
                if now > end_by + 20.0:
                    crashed = [f"{c.name} (still running {now - end_by:.0f} s after the end)" for c in swarm.running()]
                    break
                tick += period
                await asyncio.sleep(max(0.0, tick - time.monotonic()))
        except asyncio.CancelledError:
            interrupted = True
        finally:
            await swarm.stop()
        max_lag = sim.max_lag_s
        stalls = int(getattr(sim, "stalls", 0))
    wall = time.monotonic() - wall0
    sim_cpu = self_cpu_seconds() - cpu0
    reaped_cpu = children_cpu_seconds() - child0  # exact, once every daemon has been waited for
    daemons = []
    for c in swarm.children:
        summary = c.last_json()
        daemons.append({"name": c.name, "pid": c.pid, "exit": c.describe_exit(),
                        "cpu_s": cpu_last.get(c.name), "summary": summary,
                        "stderr_tail": c.stderr_tail(12) if c.returncode not in (0, None) and not c.terminated_by_us else None})
    t = np.asarray(samples_t)
    keep = t <= args.duration + 1e-9
    v0 = np.array([ref.v0(x) for x in t[keep]]) if keep.any() else np.zeros((0, 3))
    trace = Trace(t[keep], np.asarray(samples_p)[keep], np.asarray(samples_v)[keep], v0)
    daemon_cpu = reaped_cpu if not swarm.running() else sum(d["cpu_s"] or 0.0 for d in daemons)
    rt_factor = ((sim_clock[-1][1] - sim_clock[0][1]) / (sim_clock[-1][0] - sim_clock[0][0])
                 if len(sim_clock) > 1 and sim_clock[-1][0] > sim_clock[0][0] else None)
    cpu = {"wall_s": wall, "simulator_and_demo_cpu_s": sim_cpu, "daemons_cpu_s": daemon_cpu,
           "cores_used": (sim_cpu + daemon_cpu) / wall if wall > 0 else None,
           "per_daemon_percent": 100.0 * daemon_cpu / max(len(daemons), 1) / wall if wall > 0 else None,
           "simulator_percent": 100.0 * sim_cpu / wall if wall > 0 else None,
           "simulator_realtime_factor": rt_factor, "simulator_max_lag_s": max_lag, "simulator_stalls": stalls, "simulator_lag_p95_s": float(np.percentile(lags, 95)) if lags else None,
           "cpu_count": os.cpu_count(), "load_average_1min_at_end": os.getloadavg()[0]}
    return RunResult(trace, wall, cpu, daemons, crashed, interrupted)


def parse_gains(args) -> dict:
    """``--gain NAME=VALUE`` options -> {name: float or bool}."""
    out = {}
    for item in getattr(args, "gain", None) or []:
        name, sep, val = item.partition("=")
        if not sep or not name:
            raise DemoError(f"--gain: expected NAME=VALUE, got {item!r}")
        low = val.strip().lower()
        try:
            out[name.strip()] = {"true": True, "false": False}[low] if low in ("true", "false") else float(val)
        except ValueError:
            raise DemoError(f"--gain {item}: VALUE must be a number, true or false") from None
    return out


async def main(args) -> int:
    """Check the arguments, fly, report; the exit status."""
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise DemoError(f"--duration: must be > 0 s, got {args.duration}")
    if not (args.noise_deg >= 0 and math.isfinite(args.noise_deg)):
        raise DemoError(f"--noise-deg: must be >= 0, got {args.noise_deg}")
    if not args.final_window > 0 or args.final_window >= args.duration:
        raise DemoError(f"--final-window: must be > 0 and shorter than --duration, got {args.final_window}")
    fpath = resolve_formation(args.formation)
    formation = load_formation_file(fpath)
    offset = choose_port_offset(args.port_offset, formation.n)
    out = (args.out or default_out_dir()).resolve()
    out.mkdir(parents=True, exist_ok=True)
    bound = DEFAULT_EDGE_BOUND if args.bound is None else args.bound
    status = StatusPrinter(formation, enabled=not args.quiet)
    need = CPU_SIMULATOR + CPU_PER_DAEMON * formation.n
    if need > (os.cpu_count() or 1):
        status.message(f"offboard demo: note: {formation.n} daemons need about {need:.1f} cores, this machine "
                       f"has {os.cpu_count()}; the simulator may fall behind real time")
    status.message(f"offboard demo: {formation.name} ({len(formation.leaders)} leaders, "
                   f"{formation.n - len(formation.leaders)} followers), profile {args.profile}, law {args.law}, "
                   f"{args.setpoint} setpoints, bearing noise {args.noise_deg:g} deg -> {out}")
    loop = asyncio.get_running_loop()
    me = asyncio.current_task()
    # Ctrl-C and SIGTERM both cancel the flight; fly() then stops daemons and simulator in order.
    # (Installed explicitly: a shell starts background jobs with SIGINT ignored.)
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, me.cancel)
    try:
        res = await fly(args, formation, fpath, out, offset, status)
    finally:
        status.close()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    f_ned = formation.embed_3d().to_frame("ned")
    return report(args, f_ned, res, out, bound)
