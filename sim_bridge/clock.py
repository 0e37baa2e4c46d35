"""The simulator clock: fixed physics steps paced against the wall clock (``speed`` sim seconds per
wall second), in the event loop between datagram callbacks. A stall (process descheduled,
CPU-bound) lets sim time fall behind instead of jumping ahead in one burst."""

from __future__ import annotations

import asyncio


async def run_physics_clock(sim, budget: float = 0.003, max_backlog_s: float = 0.2) -> None:
    """Step ``sim`` (a SimBridge: ``dt``, ``speed``, ``steps``, ``_step()``) until cancelled.
    ``budget``: seconds of stepping per loop iteration before yielding to the datagram handlers.
    Updates ``sim.max_lag_s`` (worst lag behind the schedule), ``sim.stalls`` (times the clock was
    re-based after falling more than ``max_backlog_s`` sim behind; the camera's epoch follows) and
    ``sim.busy_s`` (wall time spent stepping)."""
    loop = asyncio.get_running_loop()
    wall0 = loop.time()
    max_backlog = max(1, int(round(max_backlog_s / sim.dt)))  # sim steps
    while True:
        now = loop.time()
        target = int((now - wall0) * sim.speed / sim.dt)
        sim.max_lag_s = max(sim.max_lag_s, (target - sim.steps - 1) * sim.dt / sim.speed)
        if target - sim.steps > max_backlog:
            # stalled (process descheduled, CPU-bound): let sim time fall behind instead of
            # jumping ahead in one burst, which would look to clients like a setpoint gap
            shift = (target - sim.steps - max_backlog) * sim.dt / sim.speed
            wall0 += shift
            sim.parts.epoch0 += shift  # camera stamps follow (else every later frame is stale)
            target = sim.steps + max_backlog
            sim.stalls += 1
        while sim.steps < target:
            sim._step()
            if loop.time() - now > budget:
                break
        sim.busy_s += loop.time() - now
        next_wall = wall0 + (sim.steps + 1) * sim.dt / sim.speed
        await asyncio.sleep(max(0.0, next_wall - loop.time()))
