"""A step of the system clock (NTP, chrony, GPS or a VM host setting it mid-flight) moves nothing
in the daemon: ages, deadlines, mission time and the order of stamps are on
``offboard.core.clock``, and stamps taken on the system clock (a camera's, the kernel's) are
brought onto it. The step is made by replacing ``time.time`` in the test's process (the daemons and the simulator
run in it), as a real step changes every reader of the system clock on one host; the kernel's
receive stamps (CLOCK_REALTIME, read by the daemon as ages) do not see it, as they would not
differ from ``time.time`` on a real host."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from offboard.config import config_from_dict
from offboard.core import clock
from offboard.core.bearing_wire import WireError, decode_frame, encode, encode_measurements
from offboard.core.measurement import BearingMeasurement
from offboard.demo.setup import swarm_documents
from offboard.flightlog import read_log
from offboard.formation_file import load_formation
from offboard.safety import Mode
from sim_bridge.server import SimBridge
from test_daemon_flight import PHYSICS_HZ, SQUARE, TEST_RATE_HZ, perturbed_world, run_daemons, truth_error


def step_system_clock(monkeypatch, seconds: float) -> None:
    """From now on the system clock reads ``seconds`` more (less if negative) than before."""
    before = time.time
    monkeypatch.setattr(time, "time", lambda: before() + seconds)


def test_now_does_not_step_with_the_system_clock(monkeypatch):
    t0, s0 = clock.now(), clock.system_step()
    assert abs(t0 - time.time()) < 1.0 and abs(s0) < 1.0  # reads like UNIX time
    step_system_clock(monkeypatch, -40.0)
    t1 = clock.now()
    assert 0.0 <= t1 - t0 < 0.5
    assert clock.system_step() == pytest.approx(s0 - 40.0, abs=0.01)
    assert clock.from_system(clock.system()) == pytest.approx(clock.now(), abs=0.01)
    # the kernel's stamps are CLOCK_REALTIME whatever ``system`` is: read by their age
    kernel_now = time.clock_gettime(time.CLOCK_REALTIME)
    assert clock.from_kernel(kernel_now - 0.25) == pytest.approx(clock.now() - 0.25, abs=0.01)


def _frame(t: float) -> bytes:
    return encode(1, t, "ned", [2], np.array([[0.0, 1.0, 0.0]]), 0.01)


def test_decoder_brings_stamps_onto_the_receivers_clock():
    now = 1_000_000.0
    wf = decode_frame(_frame(now - 40.0 + 0.01), now=now, max_age_s=0.5, max_future_s=0.1, clock_offset=-40.0)
    assert wf.t == pytest.approx(now + 0.01) and wf.measurements[0].timestamp == pytest.approx(now + 0.01)
    with pytest.raises(WireError) as e:  # the same frame without the offset is 40 s old
        decode_frame(_frame(now - 40.0 + 0.01), now=now, max_age_s=0.5, max_future_s=0.1)
    assert e.value.reason == "stale"
    # a bearing's own stamp moves with it (the frame's ``t`` is the first one's)
    ms = [BearingMeasurement(1, 2, np.array([0.0, 1.0, 0.0]), "ned", now - 40.2, 0.01),
          BearingMeasurement(1, 3, np.array([1.0, 0.0, 0.0]), "ned", now - 39.9, 0.01)]
    wf = decode_frame(encode_measurements(ms), now=now, max_age_s=0.5, max_future_s=0.2, clock_offset=-40.0)
    assert [m.timestamp for m in wf.measurements] == pytest.approx([now - 0.2, now + 0.1])


@pytest.mark.timeout(120)
async def test_square_flies_through_system_clock_steps(port_plan, tmp_path, monkeypatch):
    f = load_formation(SQUARE)
    world = perturbed_world(f, [[0, 0, 0], [0, 0, 0], [0.8, -0.6, 0], [-0.7, 0.9, 0]])
    docs = swarm_documents(SQUARE, port_offset=port_plan.offset, homes=world.home_ned, altitude=5.0,
                           log_dir=str(tmp_path), rate_hz=TEST_RATE_HZ,
                           extra={"log": {"flush_s": 0.2}})  # the clock watch runs with the flush
    cfgs = [config_from_dict(d) for d in docs]
    async with SimBridge(f, world, port_plan, physics_hz=PHYSICS_HZ) as sim:
        stop = asyncio.Event()
        ds, tasks = await run_daemons(cfgs, time.time() + 12.0, 60.0, stop)
        assert await sim.wait_for(lambda: all(d.sup.mode == Mode.FLYING for d in ds), 40.0), [d.sup.mode for d in ds]
        await asyncio.sleep(3.0)
        n_trans = [len(d.sup.transitions) for d in ds]
        drops0 = [dict(d.book.dropped_totals) for d in ds]
        for step in (-40.0, +40.0, +5.0):  # back (the CI host's), forward past the link-loss timeout
            accepted = [d.book.accepted_total for d in ds]
            tm0, t0 = ds[2].mission_time(clock.now()), time.monotonic()
            step_system_clock(monkeypatch, step)
            await asyncio.sleep(3.0)
            assert ds[2].mission_time(clock.now()) - tm0 == pytest.approx(time.monotonic() - t0, abs=0.05)
            for d, a in zip(ds[2:], accepted[2:]):  # followers: bearings keep being accepted
                assert d.book.accepted_total > a + 20, (step, d.id, d.book.dropped_totals)
        assert [len(d.sup.transitions) for d in ds] == n_trans, [[(t.new.value, t.reason) for t in d.sup.transitions]
                                                                for d in ds]
        assert all(d.sup.mode == Mode.FLYING for d in ds)
        for d, before in zip(ds, drops0):  # no bearing judged stale, future or out of order by the steps
            grew = {k: v - before.get(k, 0) for k, v in d.book.dropped_totals.items() if v > before.get(k, 0)}
            assert not {"stale", "future", "out_of_order"} & set(grew), (d.id, grew)
        err = truth_error(sim, sim.formation)
        stop.set()
        results = await asyncio.gather(*tasks)
    assert err < 1.5, err
    assert [r["exit_code"] for r in results] == [0] * f.n
    events = [e for e in read_log(results[0]["log"]).data["event"] if e and "clock_step" in e]
    assert len(events) == 3 and "-40.0" in events[0], events
