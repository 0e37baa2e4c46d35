"""A short formation flight on real PX4 SITL (SIH): 2 leaders + 1 follower, the project's daemons and
`offboard camera` (SIH truth bearings), through benchmarks/px4_sitl/trial.py. Skipped, with the
reason, where no PX4 build is available ($PX4_SITL_BUILD, or ../shared/px4-sitl/ beside the
checkout) or a private network namespace cannot be made (needs root)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from px4_env import px4_skip_reason

ROOT = Path(__file__).resolve().parents[1]
MISSION_S = 35.0
MIN_SEPARATION_M = 1.0  # two SIH quadrotors' spans with margin


def _skip_reason():
    return px4_skip_reason(3)


@pytest.mark.timeout(300)
@pytest.mark.skipif(_skip_reason() is not None, reason=str(_skip_reason()))
def test_px4_sitl_triangle_converges_and_stops_cleanly(tmp_path):
    out = tmp_path / "trial"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "px4_sitl" / "trial.py"), "--setup-name", "triangle",
                        "--law-name", "px4_velocity", "--out", str(out), "--duration", f"{MISSION_S:g}", "--seed", "1"],
                       capture_output=True, text=True, timeout=280, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "trial.json").read_text())
    for d in res["daemons"]:
        assert d["exit_code"] == 0, d
        assert d["summary"]["final_mode"] == "HOLD", d  # on-stop HOLD confirmed from HEARTBEAT
    m = res["metrics"]
    truth = np.array(m["series"]["truth"]["follower_edges"], float)
    start, last10 = truth[0], float(np.nanmedian(truth[-int(10 * m["rate_hz"]):]))
    assert start > 0.5, "the follower did not start away from its slot"
    # converged: PX4's estimate moves the leaders by tenths of a metre, so the floor is not zero
    assert last10 < 0.3 and last10 < start / 3, (start, last10)
    # no near miss. Not a fraction of the 4 m between the leaders: PX4's EKF velocity estimate
    # drifts ~0.5 m/s from its position's rate for seconds after the climb, and PX4's position hold
    # follows it, so a leader strays up to ~1.4 m from its hold point (measured: closest approach
    # 1.82 and 1.87 m in 2 of 4 flights, both between the leaders; the rest 3.8-3.9 m)
    assert m["min_separation_m"] > MIN_SEPARATION_M, m["min_separation_m"]
    for name, ev in m["daemon_events"].items():
        assert ev.get("link_lost", 0) == 0 and ev.get("hold_bearings", 0) == 0, (name, ev)
    assert all(px4 < 40 for px4 in res["cpu_percent"]["px4"])
