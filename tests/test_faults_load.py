"""Load: the square at the field rate of 50 Hz (simulator and daemons in this process, pinned to
one core) while a busy loop keeps the other core fully busy (benchmarks/load_faults.py, shorter).
Asserted: no link loss declared, no offboard-loss failsafe, every daemon ends FLYING in OFFBOARD
and exits 0; overruns, the longest tick and the longest setpoint-stream gap are printed (their
figures on a quiet machine are in docs/faults.md)."""

from __future__ import annotations

import pytest

from benchmarks import load_faults


@pytest.mark.timeout(200)
async def test_50hz_loop_with_the_other_core_busy(tmp_path):
    r = await load_faults.flight(12.0, True, tmp_path)
    print(load_faults.line(r))
    assert r["link_lost"] == 0 and r["failsafes"] == 0
    assert r["exit_codes"] == [0, 0, 0, 0]
    assert r["state_before_stop"] == ["flying"] * 4 and r["modes_before_stop"] == ["OFFBOARD"] * 4
    assert r["longest_stream_gap_s"] < 1.0  # below COM_OF_LOSS_T: PX4 never saw the stream stop
    assert min(r["ticks"]) > 0.5 * r["expected_ticks"]  # the loop ran (overruns are skipped ticks)
