"""The flight loop: fixed-rate ticks from OFFBOARD entry until a stop, a link loss or an OFFBOARD
exit (the supervisor decides which), each tick bearings -> law -> role policy -> envelope ->
sender -> flight record."""

from __future__ import annotations

import asyncio
import json
import os
import time
from dataclasses import dataclass

import numpy as np

from ..core.setpoint import SetpointError
from ..core import clock
from ..reference import LeaderTracker
from ..safety import Mode
from ..tasks import beside
from . import policy
from .record import EXIT_LEFT_OFFBOARD


PERF_ENV = "OFFBOARD_PERF_OUT"  # a path ("{vehicle}" -> the agent id): the daemon writes its Perf figures there on exit


class Perf:
    """Bearing-in -> setpoint-out latency in a preallocated ring (from the datagram's arrival, and
    from its dequeue in the bearing task: the process's own part), and CPU over FLYING; only when
    ``OFFBOARD_PERF_OUT`` is set (otherwise ``Daemon.perf`` is None and nothing is measured)."""

    def __init__(self, path: str, size: int = 1 << 14):
        self.path = path
        self.ring = np.zeros(size)  # arrival (kernel stamp) -> sendto
        self.ring_in = np.zeros(size)  # dequeue in the bearing task -> sendto (this process's own part)
        self.n = 0
        self.pending: list[tuple[float, float]] = []  # (arrival, dequeue) (clock.now()) of frames not yet acted on
        self.cpu0 = self.wall0 = None  # at the first FLYING tick
        self.cpu1 = self.wall1 = None  # at the last tick
        self.ticks = 0  # FLYING ticks

    def frame_in(self, t: float, t_dequeue: float | None = None) -> None:
        if len(self.pending) < 64:
            self.pending.append((t, t if t_dequeue is None else t_dequeue))

    def setpoint_out(self, t: float, flying: bool) -> None:
        if flying:
            self.ticks += 1
            for t_in, t_deq in self.pending:
                k = self.n % self.ring.size
                self.ring[k], self.ring_in[k] = t - t_in, t - t_deq
                self.n += 1
            c = os.times()
            if self.cpu0 is None:
                self.cpu0, self.wall0 = c.user + c.system, t
            self.cpu1, self.wall1 = c.user + c.system, t
        self.pending.clear()

    def report(self, link=None) -> dict:
        lat = self.ring[: min(self.n, self.ring.size)] * 1e3
        pct = {f"p{q}": float(np.percentile(lat, q)) for q in (50, 90, 99)} if lat.size else {}
        own = self.ring_in[: min(self.n, self.ring.size)] * 1e3
        own_pct = {f"p{q}": float(np.percentile(own, q)) for q in (50, 90, 99)} if own.size else {}
        wall = (self.wall1 - self.wall0) if self.wall0 is not None else 0.0
        out = {"latency_ms": {**pct, "max": float(lat.max()) if lat.size else None, "n": int(lat.size),
                              "histogram": np.histogram(lat, bins=[0, 0.25, 0.5, 1, 2, 5, 10, 15, 20, 25, 40, 1e9])[0]
                              .tolist() if lat.size else []},
               "latency_in_process_ms": {**own_pct, "max": float(own.max()) if own.size else None},
               "flying_wall_s": wall, "flying_cpu_s": (self.cpu1 - self.cpu0) if wall else 0.0, "ticks": self.ticks - 1}
        if link is not None:
            age = getattr(link, "opened", None)
            out.update(rx_by_id=getattr(link, "rx_by_id", {}), skipped_by_id=getattr(link, "skipped_by_id", {}),
                       link_age_s=None if age is None else time.monotonic() - age, stats=link.stats)
        return out

    def write(self, link=None) -> None:
        with open(self.path, "w") as f:
            json.dump(self.report(link), f)


@dataclass
class LoopState:
    """The flight loop's own state (kept across re-entries of OFFBOARD)."""

    ticks: int = 0
    overruns: int = 0
    max_tick_s: float = 0.0
    last_tick: float | None = None  # loop.time() of the last tick (dt)
    tracker: LeaderTracker | None = None  # leaders: p_ref(t) from the shared start
    policy: policy.State = policy.State()


async def fly(d) -> str:
    """Run the loop of daemon ``d`` with its sender's watchdog as a sibling task; returns
    "link_lost", "restart" (re-enter OFFBOARD), "stop" or "left_offboard"."""
    async def watch():
        try:
            return await d.sender.watch()
        except Exception as e:  # re-raised by the loop, as itself
            return e

    return await beside(watch(), lambda task: _loop(d, task), f"watch-{d.id}")


def _stalled(watch: asyncio.Task) -> bool:
    if not watch.done():
        return False
    got = watch.result()
    if isinstance(got, Exception):
        raise got
    return bool(got)


async def _loop(d, watch: asyncio.Task) -> str:
    """Drift-free: tick k at t0 + k * period on loop.time(); a tick more than a period late is
    skipped (counted in overruns), never bursted. Telemetry is read in batches meanwhile
    (``vehicle.receive``), before each tick and each bearing frame."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    d.loop_state.last_tick = None
    d.ctrl.reset(None)
    _enter_flying_state(d)
    d.sup.begin_flight(time.monotonic())
    batched = d.vehicle.batch_receive(d.cfg.vehicle.receive == "batched")
    try:
        return await _ticks(d, watch, loop, t0)
    finally:
        if batched:
            d.vehicle.batch_receive(False)


async def _ticks(d, watch: asyncio.Task, loop, t0: float) -> str:
    ls, k = d.loop_state, 0
    while True:
        k += 1
        target = t0 + k * d.period
        delay = target - loop.time()
        if delay < -d.period:
            skipped = int(-delay / d.period)
            k += skipped
            ls.overruns += skipped
            target = t0 + k * d.period
            delay = target - loop.time()
        if d.cfg.control.trigger == "frame":
            await _frame_or_deadline(d, loop, target - d.period, target)
        elif delay > 0:
            await asyncio.sleep(delay)
        d.vehicle.drain()  # the telemetry that arrived since the last wake-up (batched receive)
        if d.stop.is_set():
            return "stop"
        now = clock.now()
        tm = d.mission_time(now)
        if d.duration is not None and tm is not None and tm >= d.duration:
            d.log.info("vehicle %s: --duration %.1f s reached", d.id, d.duration)
            d.stop.set()
            return "stop"
        st = d.vehicle.state
        age = st.link_age(now)
        d.note(d.sup.link(now, age))
        if d.sup.mode == Mode.LINK_LOST:
            d.row(now, tm)
            return "link_lost"
        verdict = d.sup.offboard(now, time.monotonic(), st.mode, _stalled(watch), d.sender.stall_timeout,
                                 link_age=age)
        if verdict is not None:
            action, reason, tr = verdict
            d.note(tr)
            if action == "left":
                d.outcome.exit_code, d.outcome.reason = EXIT_LEFT_OFFBOARD, reason
                d.log.error("vehicle %s: %s", d.id, reason)
                d.stop.set()
                return "left_offboard"
            return "restart"
        t_tick = time.perf_counter()
        tick(d, loop.time(), now, tm)
        ls.max_tick_s = max(ls.max_tick_s, time.perf_counter() - t_tick)


class SlotWait:
    """The flight loop waiting for its tick in the slot [earliest, deadline) with one timer: at
    ``earliest`` if a frame is already in, else at ``deadline``; a frame arriving meanwhile
    (``frame``) ends the wait at once, or at ``earliest`` if it came before the slot started."""

    def __init__(self, loop, earliest: float, deadline: float, fresh: bool):
        self.loop, self.earliest = loop, earliest
        self.done = loop.create_future()
        self._timer = loop.call_at(earliest if fresh else deadline, self._wake)

    def _wake(self) -> None:
        if not self.done.done():
            self.done.set_result(None)

    def frame(self) -> None:
        if self.done.done():
            return
        if self.loop.time() >= self.earliest:
            self._wake()
        else:
            self._timer.cancel()
            self._timer = self.loop.call_at(self.earliest, self._wake)

    def cancel(self) -> None:
        self._timer.cancel()


async def _frame_or_deadline(d, loop, earliest: float, deadline: float) -> None:
    """control.trigger frame: return at once when a fresh bearing frame came in this slot
    [earliest, deadline) (never before ``earliest``: one tick per slot at most), else at ``deadline``.
    One wake-up per slot: the frame's own, or one timer."""
    if not (d.fresh_frame and loop.time() >= earliest):
        wait = d.frame_waiter = SlotWait(loop, earliest, deadline, d.fresh_frame)
        try:
            await wait.done
        finally:
            wait.cancel()
            d.frame_waiter = None
    d.fresh_frame = False


def _enter_flying_state(d) -> None:
    tm = d.mission_time(clock.now())
    if tm is None or tm < 0:
        d.transition(Mode.WAIT_START, "in the air; holding until the mission start"
                     + ("" if d.start_at is None else f" at {d.start_at:.3f}"))
    else:
        d.transition(Mode.FLYING, "flying the formation")


_NAN3 = np.full(3, np.nan)
_NAN3.flags.writeable = False  # the ehat of a law without an observer (logged as nan)


def _finite(x) -> bool:
    return bool(np.all(np.isfinite(x)))


def tick(d, mono: float, now: float, tm: float | None) -> None:
    cfg, ls = d.cfg, d.loop_state
    dt = d.period if ls.last_tick is None else min(max(mono - ls.last_tick, 0.5 * d.period), 4 * d.period)
    ls.last_tick = mono
    ls.ticks += 1
    p, v = d.position()
    snap = d.book.snapshot(now)  # edge order: the controller's
    t_ref = -1.0 if tm is None else tm
    v0, v0_dot = cfg.reference.v0(t_ref), cfg.reference.v0_dot(t_ref)
    if d.sup.mode == Mode.WAIT_START and tm is not None and tm >= 0:
        d.transition(Mode.FLYING, "mission start")
        d.ctrl.reset(v[None, :] if _finite(v) else None)
        ls.policy = policy.State(p_int=ls.policy.p_int)  # a leader's hold goes on at the same point
    if not cfg.is_leader:
        before = d.sup.mode
        d.note(d.sup.bearings(now, snap.n_valid))
        if before == Mode.HOLD_BEARINGS and d.sup.mode == Mode.FLYING:
            d.ctrl.reset(v[None, :] if _finite(v) else None)
            ls.policy = policy.State()
        if before != Mode.HOLD_BEARINGS and d.sup.mode == Mode.HOLD_BEARINGS:
            d.hold_point = p.copy() if _finite(p) else d.hold_point
    mode = d.sup.mode

    alpha = ehat = None
    if mode == Mode.FLYING and cfg.is_leader:
        if ls.tracker is None:
            start = cfg.reference_config.start_position
            p_start = np.asarray(start, float) if start is not None else (
                d.hold_point if d.hold_point is not None else p)
            # p_ref(t) = p_start + integral of v0 from the *shared* start: a leader that joins
            # late catches up (saturated), so the leaders stay where the formation needs them
            ls.tracker = LeaderTracker(cfg.reference, np.asarray(p_start, float), cfg.control.leader_kp)
        x = policy.Situation(mode, p, v, dt, d.hold_point, p_ref=ls.tracker.p_ref(tm), v0=v0, v_last=d.last_velocity)
    elif mode == Mode.FLYING:
        ctrl = d.ctrl
        u = np.asarray(ctrl.step(dt, snap.g, snap.valid, v[None], v0[None], v0_dot[None], age=snap.age))[0]
        e_hat = getattr(ctrl, "E_hat", None)
        ehat = _NAN3 if e_hat is None else np.asarray(e_hat)[0]
        vc = None
        if cfg.control.setpoint != "acceleration" and hasattr(ctrl, "velocity_command"):
            alpha = np.asarray(ctrl.alpha)[0] if hasattr(ctrl, "alpha") else None
            vc = np.asarray(ctrl.velocity_command)[0]
        x = policy.Situation(mode, p, v, dt, d.hold_point, u=u, velocity_command=vc)
    else:
        x = policy.Situation(mode, p, v, dt, d.hold_point, v_last=d.last_velocity)
    sp, ls.policy = policy.decide(d.policy, x, ls.policy)

    safe, reasons = d.envelope.apply(sp, p, v, hold_position=d.hold_point)
    if "non-finite" in reasons and "non-finite" not in d.reported:
        d.reported.add("non-finite")
        d.log.error("vehicle %s: non-finite setpoint replaced by a hold (%s)", d.id, sp)
    if "outside-fence" in reasons:
        if "fence" not in d.reported:
            d.reported.add("fence")
            d.record.note(f"geofence: outside {cfg.geofence.min}..{cfg.geofence.max}, returning")
            d.log.warning("vehicle %s: outside the geofence at %s: commanding back inside", d.id,
                          np.round(p, 2).tolist())
    else:
        d.reported.discard("fence")
    ls.policy = policy.after_envelope(ls.policy, safe)
    d.last_velocity = safe.velocity if safe.kind == "velocity" else None
    try:
        d.sender.send(safe, time.monotonic())
    except SetpointError as exc:  # cannot happen after the envelope; logged, never sent
        d.log.error("vehicle %s: setpoint refused: %s", d.id, exc)
    if d.perf is not None:
        d.perf.setpoint_out(clock.now(), mode == Mode.FLYING)
    d.row(now, tm, snap, safe, (v0, alpha, ehat))
