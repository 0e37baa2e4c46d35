"""Start-up of `offboard demo`'s daemons: time from each daemon's launch to its first datagram at
the simulator (its first HEARTBEAT or request), and the CPU it spent by then.

The demo's own start-up phase, not a mock-up: its formation, drone configs, simulator (in this
process, real UDP) and daemon command line (``python -m offboard.cli run CONFIG --start-at T``);
all N daemons launched at once (``--stagger 0``) or with the demo's stagger. ``--preload MOD,...``
imports modules in each daemon before it starts (``--preload scipy.signal`` reproduces the import
chain before offboard/control/filters.py stopped importing it). Also prints the import CPU time of
``offboard.daemon`` in a fresh interpreter, alone on the machine's load.

    python benchmarks/daemon_startup.py [--formation cube] [--stagger 0] [--preload scipy.signal]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import demo_swarm  # noqa: E402

RUN_COMMAND = "import runpy; {pre}runpy.run_module('offboard.cli', run_name='__main__', alter_sys=True)"


def import_cpu_s(preload: list[str], repeats: int = 3) -> float:
    """Best-of CPU seconds (user + sys) of a fresh interpreter importing offboard.daemon."""
    pre = "".join(f"import {m}; " for m in preload)
    code = f"import os; {pre}import offboard.daemon; t = os.times(); print(t.user + t.system)"
    return min(float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                    check=True).stdout) for _ in range(repeats))


async def startup(formation: str, stagger: float, preload: list[str], timeout: float) -> list[dict]:
    from offboard.demo.processes import Swarm, proc_cpu_seconds
    from offboard.core.ports import PortPlan
    from sim_bridge.server import SimBridge

    s = demo_swarm(formation, "daemon_startup_")
    args, f, f_ned, offset, world, out, by_id = s.args, s.f, s.f_ned, s.offset, s.world, s.out, s.by_id
    pre = "".join(f"import {m}; " for m in preload)
    command = [sys.executable, "-c", RUN_COMMAND.format(pre=pre), "run"]
    sim = SimBridge(f, world, PortPlan(offset), speed=1.0, seed=args.seed)
    await sim.start()
    swarm = Swarm(grace=5.0)
    rows: dict[int, dict] = {}
    try:
        start_at = time.time() + 60.0
        children = {}
        for k, a in enumerate(f_ned.ids):
            argv = [*command, str(by_id[a]), "--start-at", f"{start_at:.3f}", "--duration", "5"]
            children[k] = await swarm.start(f"daemon{a}", argv, out / "daemons")
            if stagger > 0:
                await asyncio.sleep(stagger)
        t_end = time.monotonic() + timeout
        while len(rows) < len(children) and time.monotonic() < t_end:
            for k, c in children.items():
                if k not in rows and sim.counters[k]["datagrams"] > 0:
                    rows[k] = {"daemon": c.name, "first_datagram_s": time.monotonic() - c.started,
                               "cpu_s": proc_cpu_seconds(c.pid)}
            if any(c.returncode not in (None, 0) for c in children.values()):
                bad = [c for c in children.values() if c.returncode not in (None, 0)]
                raise RuntimeError(f"{bad[0].name} exited {bad[0].returncode}: {bad[0].stderr_tail(8)}")
            await asyncio.sleep(0.005)
    finally:
        await swarm.stop()
        await sim.stop()
    return [rows.get(k, {"daemon": c.name, "first_datagram_s": None, "cpu_s": None}) for k, c in children.items()]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formation", default="cube")
    ap.add_argument("--stagger", type=float, default=0.0, help="s between launches (the demo uses 0.4)")
    ap.add_argument("--preload", default="", help="comma-separated modules each daemon imports first")
    ap.add_argument("--timeout", type=float, default=60.0)
    a = ap.parse_args()
    preload = [m for m in a.preload.split(",") if m]
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (1 min) at start; "
          f"preload: {preload or 'none'}")
    print(f"import offboard.daemon, fresh interpreter: {import_cpu_s(preload):.2f} CPU-s (best of 3)")
    rows = asyncio.run(startup(a.formation, a.stagger, preload, a.timeout))
    print(f"{'daemon':>9} {'first datagram s':>16} {'CPU s by then':>13}")
    for r in rows:
        fd = "-" if r["first_datagram_s"] is None else f"{r['first_datagram_s']:.2f}"
        cpu = "-" if r["cpu_s"] is None else f"{r['cpu_s']:.2f}"
        print(f"{r['daemon']:>9} {fd:>16} {cpu:>13}")
    got = [r["first_datagram_s"] for r in rows if r["first_datagram_s"] is not None]
    print(f"{len(rows)} daemons launched {'at once' if a.stagger <= 0 else f'{a.stagger:g} s apart'}: "
          f"first datagram after {max(got) if got else float('nan'):.2f} s (slowest), "
          f"{sorted(got)[len(got) // 2] if got else float('nan'):.2f} s (median); "
          f"{len(rows) - len(got)} never sent; load average {os.getloadavg()[0]:.1f} at end")
    return 0 if len(got) == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
