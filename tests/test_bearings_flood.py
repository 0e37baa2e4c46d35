"""A flood of 50,000 invalid bearing datagrams at 100x the camera rate at one flying follower
(benchmarks/bearing_flood.py, smaller: the full 1,000,000 figures are in docs/bearings.md).

The square on the built-in simulator, one daemon process per vehicle, the follower's feed built by
``UdpBearingSource.for_drone``; a calm window, then the flood window of the same length. Asserted:
real frames are never displaced (all the simulator's camera frames to the follower are accepted;
no drop in their lane, no queue overflow, no bearing dropped by the book), every datagram the feed
reads is counted exactly once under a reason and none of the flood is accepted, and the follower's motion and the formation's error stay within the
bound of the calm window (FLOOD_MOTION_BOUND)."""


import pytest

from benchmarks import bearing_flood


N = 50_000


def within_calm_bound(calm: dict, flood: dict) -> bool:
    """FLOOD_MOTION_BOUND: the follower's RMS distance from its median position during the flood
    at most twice the calm window's plus 0.25 m, its largest at most twice plus 0.5 m, and the
    formation's median truth bearing error at most 1.5x the calm one plus 0.15 (the calm window
    of the same length is the noise: estimate error wander, the camera's noise, a loaded machine)."""
    c, f = calm["motion"], flood["motion"]
    return (f["rms_m"] <= 2 * c["rms_m"] + 0.25 and f["max_m"] <= 2 * c["max_m"] + 0.5
            and flood["truth_error_median"] <= 1.5 * calm["truth_error_median"] + 0.15)


@pytest.mark.timeout(300)
async def test_flood_of_invalid_bearings_displaces_nothing_and_moves_nothing(tmp_path):
    out = await bearing_flood.fly(N, 100.0, settle=25.0, log_dir=str(tmp_path), progress=lambda s: None)
    print(bearing_flood.report(out))
    calm, flood = out["calm"], out["flood"]
    sender = flood["sender"]
    assert sender["sent"] == N and "send_error" not in sender["by_reason"]
    assert sender["rate"] > 0.8 * 3000  # the flood really was ~100x the 30 Hz camera

    # real frames never displaced: every camera frame of the window accepted, nothing lost on the way
    assert flood["displaced"] == {"lane_kernel_drops": 0, "overflow": 0, "book_dropped": {}}, flood["displaced"]
    assert abs(flood["real_displaced"]) <= 2, (flood["real_sent"], flood["real_frames"])  # window edges
    assert flood["real_sent"] > 0.5 * 30 * flood["wall_s"]  # the camera kept sending (in sim time)
    assert flood["hold_bearings"] == 0

    # every datagram the feed read counted exactly once: a queued (real) frame, an emptied frame or
    # a rejection under a reason; no flood datagram accepted (the queued frames are the camera's);
    # what a starved daemon did not read the kernel dropped (counted there, on the shared socket)
    rejected = sum(flood["rejected_frames"].values()) + flood["emptied"]
    assert flood["datagrams"] == flood["real_frames"] + rejected, (flood["datagrams"], flood["real_frames"], rejected)
    assert rejected + flood["kernel_drops"] <= N  # the feed never counts more than was sent
    sent_frames, sent_bearings = bearing_flood.expected_counts(sender)
    for reason, n in flood["rejected_frames"].items():
        assert reason == "rate_limited" or n <= sent_frames[reason], (reason, n, sent_frames[reason])
    for reason, n in flood["rejected_bearings"].items():
        assert n <= sent_bearings[reason], (reason, n, sent_bearings[reason])
    checked = N - flood["rejected_frames"].get("rate_limited", 0)
    assert checked >= 600 * flood["wall_s"] * 0.5  # the unproven budget was used, not just the cheap path

    # the follower's motion within the calm window's noise; memory bounded
    assert within_calm_bound(calm, flood), (calm["motion"], flood["motion"], calm["truth_error_median"],
                                            flood["truth_error_median"])
    assert flood["rss_after_mb"] - flood["rss_before_mb"] < 20
    assert out["exit_codes"] == [0, 0, 0, 0], out.get("stderr")
