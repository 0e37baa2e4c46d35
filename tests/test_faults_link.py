"""Link faults, the short version of benchmarks/link_faults.py: the square with every MAVLink link
through ``offboard relay``.

- 30 % loss each way + 100 ms latency (20 ms jitter) + 5 % duplicates + 5 % reordered: the
  formation still converges, no failsafe, no link loss;
- a 5 s blackout of a follower's link (> COM_OF_LOSS_T and > timeouts.link_loss_s = 3 s): the
  simulator's offboard-loss failsafe fires once, the daemon declares LINK_LOST, then rejoins
  (re-handshake, FLYING in OFFBOARD) once the link is back.
"""

from __future__ import annotations


import pytest

from benchmarks import link_faults

from offboard.core.ports import PortPlan
from offboard.ports import find_free_offset

CASES = {c.name: c for c in link_faults.CASES}
ALL_FLYING = ["flying"] * 4


@pytest.mark.timeout(200)
async def test_lossy_slow_link_converges_without_failsafe(tmp_path):
    r = await link_faults.fly_case(CASES["worst"], PortPlan(find_free_offset(8)), tmp_path, duration=20.0)
    print(link_faults.table([r]))
    assert r["failsafes"] == 0 and r["link_lost"] == 0 and r["exit_codes"] == [0] * 4
    assert r["state_before_stop"] == ALL_FLYING and r["modes_before_stop"] == ["OFFBOARD"] * 4
    relay = r["relay"][2]["forward"]
    assert relay["lost"] > 0.2 * relay["received"] and relay["duplicated"] > 0  # the faults were there
    # converged: inside the clean-link spread of this setup (0.6-1.1, docs/faults.md). Not "below its
    # start": a spawn near the shape starts lower than that spread (CI: start 0.57, steady 0.86)
    assert r["steady_error"] < 1.5, r["steady_error"]


@pytest.mark.timeout(250)
async def test_blackout_failsafe_then_rejoin(tmp_path):
    r = await link_faults.fly_case(CASES["blackout5"], PortPlan(find_free_offset(8)), tmp_path)
    print(link_faults.table([r]))
    k = link_faults.BLACKOUT_VEHICLE
    assert r["failsafes_per_vehicle"][k] == 1 and r["failsafes"] == 1  # PX4's COM_OF_LOSS_T failsafe, that vehicle only
    states = [t[1] for t in r["transitions"][k]]
    i = states.index("link_lost")
    assert states[i + 1] == "handshake" and "flying" in states[i + 1:]
    assert r["state_before_stop"] == ALL_FLYING and r["modes_before_stop"] == ["OFFBOARD"] * 4
    assert r["exit_codes"] == [0] * 4
    assert r["relay"][k]["forward"]["blackout"] > 0
