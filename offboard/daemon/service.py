"""The per-drone service: one ``Daemon`` per vehicle, one asyncio.TaskGroup owning every task.
See docs/daemon.md for the state machine, the mapping to the paper and the gains.

Tasks (children of one TaskGroup; a crash or a stop reaches all of them):
  vehicle     the vehicle's own background work (pymavlink: our HEARTBEAT at 1 Hz; MAVSDK: its
              telemetry subscriptions); the vehicle keeps ``state`` and the attitude history
  telemetry   the autopilot's STATUSTEXT -> our log
  bearings    the bearing source (UDP feed or SITL virtual camera) -> the BearingBook
  logger      flushes the flight log every log.flush_s (and on exit)
  main        connect -> handshake -> flight loop (flight.py) -> stop action (stop.py)
Every race inside main (handshake vs link loss vs stop, the flight loop and the sender's
watchdog, the stop action's hold stream) runs as children of a nested TaskGroup (``first_of``).

The daemon flies through ``offboard.mavlink.vehicle.Vehicle`` and never asks which backend it
has; every setpoint goes through ``safety.Envelope.apply`` and then the fresh-only sender.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..bearings.book import BearingBook
from ..config import DroneConfig
from ..core import clock
from ..control import EdgeSet
from .compile_cache import build_controller
from ..core.setpoint import Setpoint, SetpointError
from ..safety import Envelope, Mode, Supervisor
from . import policy, record
from .flight import PERF_ENV, LoopState, Perf, fly
from .record import EXIT_ERROR, EXIT_HANDSHAKE, FlightRecord, Outcome
from .stop import stop_action


class _Finished(Exception):
    """Raised by the main task to end the TaskGroup (cancelling the helpers)."""


async def first_of(factories: dict, timeout: float | None = None) -> dict:
    """Run ``factory()`` for each name as children of one TaskGroup until the first of them
    finishes (or ``timeout``), then cancel the rest. Returns ``{name: (result, exception)}`` for
    those that finished."""
    done: dict = {}
    first = asyncio.Event()

    async def run(name, factory):
        try:
            done[name] = (await factory(), None)
        except Exception as exc:
            done[name] = (None, exc)
        first.set()

    async with asyncio.TaskGroup() as tg:
        tasks = [tg.create_task(run(n, f), name=n) for n, f in factories.items()]
        try:
            await asyncio.wait_for(first.wait(), timeout)
        except TimeoutError:
            pass
        for t in tasks:
            t.cancel()
    return done


class Daemon:
    """Fly one vehicle of a formation from its DroneConfig.

    ``start_at``: shared mission start (UNIX s, system clock), overriding the config's ``start.time``;
    read onto ``offboard.core.clock`` once, here: a later step of the system clock moves neither
    the start nor the mission time (every time inside the daemon is on that clock);
    ``duration``: seconds of mission time after which the daemon stops (on-stop action);
    ``stop``: an asyncio.Event that ends the flight the same way (signals set it).
    """

    def __init__(self, cfg: DroneConfig, *, start_at: float | None = None, duration: float | None = None,
                 stop: asyncio.Event | None = None, log_path: str | Path | None = None,
                 logger: logging.Logger | None = None):
        self.cfg = cfg
        self.id = cfg.vehicle.id
        self.log = logger or logging.getLogger(f"offboard.daemon.{self.id}")
        start = start_at if start_at is not None else cfg.start.time
        self.start_at = None if start is None else clock.from_system(start)
        self.duration = duration
        self.stop = stop or asyncio.Event()
        self.period = 1.0 / cfg.control.rate_hz
        self.envelope = Envelope(cfg.limits, cfg.geofence, hold_kp=cfg.control.leader_kp or 1.0)
        self.sup = Supervisor(cfg.timeouts.bearing_loss_s, cfg.timeouts.link_loss_s, cfg.control.min_neighbours)
        f = cfg.formation
        self.edges = EdgeSet.for_agents(f, [self.id])
        self.ctrl = build_controller(cfg.control.law, self.edges, cfg.control.controller_gains(cfg.limits))
        self.neighbours = cfg.neighbours  # ascending ids: the flight log's column order
        self.edge_ids = [f.ids[j] for j in self.edges.neighbour]  # the book's and the controller's order
        self.book = BearingBook(self.id, self.edge_ids, cfg.bearings.max_age_s, cfg.bearings.max_future_s)
        start = cfg.reference_config.start_position
        self.policy = policy.Policy(
            is_leader=cfg.is_leader, envelope=self.envelope, leader_kp=cfg.control.leader_kp,
            leader_ki=cfg.control.leader_ki,
            leader_setpoint=cfg.control.leader_setpoint, follower_setpoint=cfg.control.setpoint,
            start_position=None if start is None else np.asarray(start, float))
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        self.log_path = Path(log_path) if log_path else cfg.log_dir / f"vehicle{self.id}-{stamp}-{os.getpid()}.csv"
        self.record: FlightRecord | None = None
        self.vehicle = None
        self.sender = None
        self.outcome = Outcome()
        self.hold_point: np.ndarray | None = None
        self.last_velocity: np.ndarray | None = None  # the velocity command streamed last (None: other kinds)
        self.loop_state = LoopState()
        self.reported: set = set()  # kinds of problems already logged once
        self.fresh_frame = False  # control.trigger frame: a frame came in since the last tick
        self.frame_waiter = None  # flight.SlotWait: the flight loop waiting for one
        perf_path = os.environ.get(PERF_ENV, "").replace("{vehicle}", str(cfg.vehicle.id))
        self.perf = Perf(perf_path) if perf_path else None

    # ------------------------------------------------------------------ helpers

    def transition(self, new: Mode, reason: str) -> None:
        self.note(self.sup.to(clock.now(), new, reason))

    def note(self, tr) -> None:
        """Log a transition once, and put it in the next flight-log row's ``event``."""
        if tr is not None:
            self.log.warning("vehicle %s: %s -> %s: %s", self.id, tr.old.value, tr.new.value, tr.reason)
            self.record.note(f"{tr.old.value}->{tr.new.value}: {tr.reason}")

    def mission_time(self, now: float) -> float | None:
        return None if self.start_at is None else now - self.start_at

    def position(self) -> tuple[np.ndarray, np.ndarray]:
        st = self.vehicle.state
        return np.asarray(st.position, float), np.asarray(st.velocity, float)

    def row(self, now, tm, snap=None, sp: Setpoint | None = None, extra=None, force: bool = False) -> None:
        """One flight-record row: ``snap`` the book's snapshot of this tick (None: take one)."""
        st = self.vehicle.state
        p, v = self.position()
        snap = snap if snap is not None else self.book.snapshot(now)
        v0, alpha, ehat = extra if extra is not None else (None, None, None)
        v0 = self.cfg.reference.v0(-1.0 if tm is None else tm) if v0 is None else v0
        flying = tm is not None and self.sup.mode == Mode.FLYING
        self.record.row(now, tm, mode=st.mode, armed=st.armed, state=self.sup.mode.value, p=p, v=v, g=snap.g,
                        valid=snap.valid, sp=sp, v0=v0, alpha=alpha, ehat=ehat,
                        history=self.outcome.history if flying else None, force=force)

    # ------------------------------------------------------------------ tasks

    async def _telemetry_task(self) -> None:
        async for text in self.vehicle.status_texts():
            self.log.info("vehicle %s: autopilot says: %s", self.id, text)

    async def _bearing_task(self, source) -> None:
        async for frame in source:
            t_in = clock.now()
            if self.perf is not None:  # from the datagram's arrival (kernel stamp) where the source has it
                self.perf.frame_in(getattr(frame, "arrival", None) or t_in, t_in)
            self.vehicle.drain()  # the attitude up to this frame (batched receive)
            rep = self.book.ingest(frame, t_in, self.vehicle.attitude)
            if rep.accepted:
                self.fresh_frame = True
                if self.frame_waiter is not None:
                    self.frame_waiter.frame()
            if rep.first_problem:
                key = next(iter(rep.dropped))
                if key not in self.reported:  # each kind of drop logged once (counted in the book)
                    self.reported.add(key)
                    self.log.warning("%s (further drops of this kind only counted)", rep.first_problem)

    async def _logger_task(self) -> None:
        step = clock.system_step()
        while True:
            await asyncio.sleep(self.cfg.log.flush_s)
            step = self.watch_system_clock(step)
            self.record.flush()

    CLOCK_STEP_S = 0.5  # a change of the system clock's step larger than this is reported

    def watch_system_clock(self, last: float) -> float:
        """Log (and put in the flight log) a step of the system clock since ``last``; returns the
        step now. Nothing else reacts: every time inside the daemon is on offboard.core.clock."""
        step = clock.system_step()
        if abs(step - last) > self.CLOCK_STEP_S:
            text = (f"system clock stepped {step - last:+.3f} s; the daemon's clock did not (mission time, "
                    f"ages and the start are unaffected; stamps from this host are corrected)")
            self.log.warning("vehicle %s: %s", self.id, text)
            self.record.note("clock_step: " + text)
            return step
        return last

    # ------------------------------------------------------------------ main phases

    async def _wait(self, factory, timeout: float | None = None):
        """``await factory()`` unless the stop event comes first (then None)."""
        done = await first_of({"task": factory, "stop": self.stop.wait}, timeout)
        if "task" not in done:
            return None
        result, exc = done["task"]
        if exc is not None:
            raise exc
        return result

    async def _retry_until_stopped(self, attempt, errors, what: str):
        """``await attempt()`` until it returns a result or the stop event comes (then None);
        ``errors`` (exception types) mean "not yet" and are logged once per try."""
        self.transition(Mode.CONNECTING, what)
        while not self.stop.is_set():
            try:
                got = await self._wait(attempt)
            except errors as exc:
                self.log.info("vehicle %s: %s; still waiting", self.id, exc)
                continue
            if got is not None:
                return got
        return None

    async def _connect(self) -> bool:
        got = await self._retry_until_stopped(lambda: self.vehicle.connect(5.0), TimeoutError,
                                              self.vehicle.description)
        return got is not None

    def _hold_fn(self):
        """Setpoint stream during the handshake: hold the point where we are (if airborne and
        known), otherwise zero velocity; always through the envelope. A daemon that finds its
        vehicle already in the air (restarted) holds where it first sees it: zero velocity would
        let it drift with the autopilot's velocity-estimate error."""

        def fn():
            p, v = self.position()
            airborne = self.vehicle.state.altitude > 0.5
            if self.hold_point is None and airborne and np.all(np.isfinite(p)):
                self.hold_point = p.copy()
                self.log.info("vehicle %s: in the air at %s: holding there during the handshake", self.id,
                              np.round(p, 2).tolist())
            if self.hold_point is not None and airborne:
                sp = self.envelope.hold(self.hold_point, p)
            else:
                sp = Setpoint.vel(np.zeros(3))
            safe, _ = self.envelope.apply(sp, p, v)
            self.last_velocity = safe.velocity if safe.kind == "velocity" else None
            try:
                return safe.check()
            except SetpointError:
                return None
        return fn

    async def _until_link_down(self) -> None:
        limit = self.cfg.timeouts.link_loss_s
        while not (self.vehicle.state.link_age() > limit):
            await asyncio.sleep(0.1)

    async def _handshake(self) -> str:
        """enter_offboard, raced against a link loss and the stop event; returns "ok",
        "link_lost", "stop" or "failed" (timeouts.handshake_s, or refused after all retries)."""
        from ..mavlink.handshake import HandshakeError

        self.transition(Mode.HANDSHAKE, "streaming setpoints, requesting OFFBOARD, arming, climbing")
        cfg = self.cfg
        done = await first_of({
            "hs": lambda: self.vehicle.enter_offboard(
                self._hold_fn(), climb_to=cfg.start.altitude, rate_hz=min(cfg.control.rate_hz, 20.0), log=self.log,
                mode_timeout=cfg.timeouts.mode_confirm_s, climb_speed=min(1.0, cfg.limits.max_vertical_speed)),
            "down": self._until_link_down,
            "stop": self.stop.wait,
        }, timeout=cfg.timeouts.handshake_s)
        if "hs" in done and done["hs"][1] is None:
            p, _ = self.position()
            if np.all(np.isfinite(p)):
                self.hold_point = p.copy()  # hold here until the start / after a re-handshake
            self.log.info("vehicle %s: in OFFBOARD, armed, at %s (%s)", self.id, np.round(p, 2).tolist(),
                          done["hs"][0])
            return "ok"
        if "stop" in done:
            return "stop"
        if "down" in done:
            self.transition(Mode.LINK_LOST, f"no HEARTBEAT or telemetry for {self.vehicle.state.link_age():.1f} s "
                                            f"during the handshake (> {cfg.timeouts.link_loss_s:g} s)")
            return "link_lost"
        exc = done["hs"][1] if "hs" in done else TimeoutError(f"not done within {cfg.timeouts.handshake_s:g} s")
        if not isinstance(exc, (HandshakeError, TimeoutError)):
            raise exc
        self.outcome.exit_code, self.outcome.reason = EXIT_HANDSHAKE, f"handshake failed: {exc}"
        self.log.error("vehicle %s: %s", self.id, self.outcome.reason)
        return "failed"

    async def _wait_link(self) -> bool:
        """Link lost: nothing is streamed; wait for a *fresh* HEARTBEAT of the autopilot (one
        received after the loss was declared)."""
        self.sender.stop()
        lost_at = clock.now()
        while not self.stop.is_set():
            st = self.vehicle.state
            if st.heartbeat_time > lost_at:
                self.log.warning("vehicle %s: HEARTBEAT back (mode %s, armed %s): re-handshake", self.id,
                                 st.mode, st.armed)
                p, _ = self.position()
                if np.all(np.isfinite(p)):
                    self.hold_point = p.copy()  # the re-handshake holds where the vehicle is now
                return True
            await self._wait(lambda: asyncio.sleep(0.1))
        return False

    async def _main(self) -> None:
        try:
            if not await self._connect():
                return
            if hasattr(self.vehicle, "request_streams"):  # only the streams it reads; a NAK is fine
                await self._wait(lambda: self.vehicle.request_streams(timeout=0.3, retries=1))
            first = True
            while not self.stop.is_set():
                # 0.8 s < COM_OF_LOSS_T (1 s): a loop blocked this long stops the stream for good
                # (PX4's failsafe decides) and the daemon re-enters OFFBOARD once it runs again
                self.sender = self.vehicle.sender(max(0.8, 6 * self.period))
                hs = await self._handshake()
                if hs == "link_lost":
                    if not await self._wait_link():
                        break
                    continue
                if hs != "ok":
                    break
                if first and self.start_at is None:
                    self.start_at = clock.now()  # no shared start: start when ready
                first = False
                result = await fly(self)
                if result == "link_lost":
                    if not await self._wait_link():
                        break
                    continue
                if result == "restart":
                    continue
                break
        except Exception as exc:  # a bug must still end in the on-stop action and a flushed log
            self.log.exception("vehicle %s: daemon error: %s", self.id, exc)
            self.outcome.exit_code = self.outcome.exit_code or EXIT_ERROR
            self.outcome.reason = f"internal error: {type(exc).__name__}: {exc}"
        finally:
            if self.sender is not None:
                self.sender.stop()
            await stop_action(self)
            if self.vehicle is not None:
                self.row(clock.now(), self.mission_time(clock.now()), force=True)
            raise _Finished()

    # ------------------------------------------------------------------ entry point

    def _make_source(self):
        b = self.cfg.bearings
        if b.source == "udp":
            from ..bearings.sources import UdpBearingSource

            return UdpBearingSource.for_drone(self.cfg, self.cfg.bearing_security)
        from ..bearings.virtual_camera import SitlVirtualCamera
        from ..mavlink.url import parse_url

        ep = parse_url(b.gcs_url)
        return SitlVirtualCamera(self.cfg.formation, gcs_host=ep.host, gcs_port=ep.port, observer=self.id,
                                 send=b.share)

    def header(self) -> dict:
        return record.header(self.cfg, self.edges, self.cfg.vehicle.backend, self.start_at)

    async def run(self) -> dict:
        """Fly until stopped; returns the summary (also for a failed handshake)."""
        from ..mavlink.vehicle import open_vehicle

        self.record = FlightRecord(self.log_path, self.header(), self.edge_ids, self.neighbours, self.edges.g_star,
                                   self.cfg.log.rate_hz)
        source = self._make_source()
        try:
            self.vehicle = await open_vehicle(self.cfg.vehicle, self.log, self.cfg.signing)
            self.policy = replace(self.policy, position_setpoints=self.vehicle.supports_position_setpoints)
            if hasattr(self.vehicle, "decode_only_used"):  # pymavlink: parse only what the daemon reads
                self.vehicle.decode_only_used()
            await source.start()
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self.vehicle.run(), name=f"vehicle-{self.id}")
                    tg.create_task(self._telemetry_task(), name=f"telemetry-{self.id}")
                    tg.create_task(self._bearing_task(source), name=f"bearings-{self.id}")
                    tg.create_task(self._logger_task(), name=f"logger-{self.id}")
                    tg.create_task(self._main(), name=f"main-{self.id}")
            except* _Finished:
                pass
        finally:
            try:
                await source.close()
            finally:
                try:
                    if self.vehicle is not None:
                        await self.vehicle.aclose()
                finally:
                    self.record.close()
                    if self.perf is not None:
                        self.perf.write(getattr(self.vehicle, "link", None))
        return self.summary()

    def summary(self) -> dict:
        return record.summary(self.id, self.cfg.role, self.outcome, self.sup, self.book, self.loop_state,
                              self.log_path)
