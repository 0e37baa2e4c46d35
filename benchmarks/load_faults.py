"""The daemons' 50 Hz loop while the machine's other core is fully busy: loop overruns, the
longest tick, the longest gap in the setpoint stream the simulator receives, link losses and
offboard-loss failsafes; with and without the busy process.

Setup: benchmarks/link_faults.py's square (built-in simulator and the four daemons in this
process, each link through a fault-free ``offboard relay`` that measures the stream), at the field
rate of 50 Hz, this process pinned to CPU 0; ``--busy``: a pure-Python busy loop pinned to CPU 1
(the other core) for the whole flight.

    python benchmarks/load_faults.py [--duration 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import link_faults  # noqa: E402
from offboard.core.ports import PortPlan  # noqa: E402
from offboard.ports import find_free_offset  # noqa: E402

FIELD_RATE_HZ = 50.0


def busy_process(cpu: int) -> subprocess.Popen:
    """A pure-Python busy loop on ``cpu`` (until killed)."""
    def pin():
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {cpu})
    return subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=pin)


def cpus() -> list[int]:
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


async def flight(duration: float, busy: bool, log_dir: Path, seed: int = 0) -> dict:
    """One square flight at 50 Hz; ``busy``: the other core is kept fully busy meanwhile."""
    mine = cpus()
    proc = None
    if len(mine) >= 2:
        os.sched_setaffinity(0, {mine[0]})
    try:
        if busy:
            proc = busy_process(mine[1] if len(mine) >= 2 else 0)
        plan = PortPlan(find_free_offset(8))
        row = await link_faults.fly_case(link_faults.Case("busy" if busy else "idle"), plan, log_dir, duration,
                                         seed=seed, rate_hz=FIELD_RATE_HZ)
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
        if len(mine) >= 2:
            os.sched_setaffinity(0, set(mine))
    row["busy_core"] = busy
    row["expected_ticks"] = int(FIELD_RATE_HZ * duration)
    return row


def line(r: dict) -> str:
    return (f"{r['case']:5s} ticks {min(r['ticks'])}-{max(r['ticks'])}  overruns {r['overruns']}  "
            f"max tick {max(r['max_tick_ms']):.1f} ms  longest stream gap {1e3 * r['longest_stream_gap_s']:.0f} ms  "
            f"link_lost {r['link_lost']}  failsafes {r['failsafes']}  exit {r['exit_codes']}  "
            f"error {r['steady_error'] if r['steady_error'] is None else round(r['steady_error'], 3)}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0, help="seconds flown once all are FLYING")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for busy in (False, True):
            rows.append(asyncio.run(flight(args.duration, busy, Path(tmp) / str(busy))))
            print(line(rows[-1]), flush=True)
    print(f"CPUs {cpus()}, load average {os.getloadavg()}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
