"""Altitude figures of `offboard demo` runs: the lower layer's error and lowest altitude.

    python benchmarks/demo_altitude/summarize.py OUT_DIR...

Per run (its summary.json "heights", written by the demo's report; the cube's followers 5-8 are
the lower layer): the folder name, formation, law, the mean over the lower layer of the
altitude error against the leaders' true shape in the final window (- = low), their lowest
altitude in formation flight, the leaders' altitude at t = 0 against their reference (a late
take-off on an overloaded machine shows here) and the simulator's speed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def main(dirs: list[str]) -> None:
    print("| run | formation | law | lower layer error m (final 5 s, - = low) | lowest altitude m | leaders' altitude at t = 0 m | simulator x real time |")
    print("|---|---|---|---|---|---|---|")
    for d in map(Path, dirs):
        s = json.loads((d / "summary.json").read_text())
        h = {r["id"]: r for r in s.get("heights", [])}
        if not h:
            continue
        low = [a for a in (5, 6, 7, 8) if a in h]  # the cube's lower layer
        err = np.mean([h[a]["height_error"] for a in low])
        lowest = min(h[a]["lowest_altitude"] for a in low)
        tr = np.genfromtxt(d / "truth.csv", delimiter=",", names=True)
        i0 = int(np.argmin(np.abs(tr["t"])))
        lead = " / ".join(f"{-tr[f'p{a}_d'][i0]:.1f}" for a in (1, 2))
        rt = s["cpu"].get("simulator_realtime_factor") or 0.0
        print(f"| {d.name} | {s['formation']} | {s['law']} | {err:+.2f} | {lowest:.1f} | {lead} | {rt:.2f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
