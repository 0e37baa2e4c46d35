"""control.trigger frame: the flight loop's wait returns on a fresh frame, never before its slot
starts, and at the slot's deadline without one (so the setpoint stream never gaps), with one timer
per slot."""

import asyncio
from types import SimpleNamespace

from offboard.daemon.flight import _frame_or_deadline


def daemon():
    return SimpleNamespace(fresh_frame=False, frame_waiter=None)


async def test_a_frame_already_in_returns_at_the_slot_start_and_is_consumed():
    loop = asyncio.get_running_loop()
    d = daemon()
    d.fresh_frame = True
    start = loop.time() + 0.05
    await _frame_or_deadline(d, loop, start, start + 10.0)
    assert loop.time() >= start and loop.time() < start + 5.0  # not at the deadline
    assert d.fresh_frame is False and d.frame_waiter is None


async def test_a_frame_arriving_in_the_slot_wakes_the_loop():
    loop = asyncio.get_running_loop()
    d = daemon()
    now = loop.time()
    waiting = asyncio.ensure_future(_frame_or_deadline(d, loop, now, now + 30.0))
    while d.frame_waiter is None:
        await asyncio.sleep(0)
    d.fresh_frame = True
    d.frame_waiter.frame()  # what the bearing task does
    await asyncio.wait_for(waiting, 5.0)
    assert loop.time() < now + 30.0 and d.fresh_frame is False and d.frame_waiter is None


async def test_a_frame_arriving_before_the_slot_starts_wakes_the_loop_at_the_slot_start():
    loop = asyncio.get_running_loop()
    d = daemon()
    start = loop.time() + 0.1
    waiting = asyncio.ensure_future(_frame_or_deadline(d, loop, start, start + 30.0))
    while d.frame_waiter is None:
        await asyncio.sleep(0)
    d.fresh_frame = True
    d.frame_waiter.frame()
    await asyncio.wait_for(waiting, 5.0)
    assert start <= loop.time() < start + 5.0 and d.fresh_frame is False and d.frame_waiter is None


async def test_without_a_frame_it_returns_at_the_deadline():
    loop = asyncio.get_running_loop()
    d = daemon()
    now = loop.time()
    await _frame_or_deadline(d, loop, now, now + 0.05)
    assert loop.time() >= now + 0.05 and d.frame_waiter is None
