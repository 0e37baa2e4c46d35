"""The per-drone formation daemon: one ``Daemon`` per vehicle, one asyncio.TaskGroup owning
every task. See docs/daemon.md for the state machine, the mapping to the paper and the gains.

Tasks (children of one TaskGroup; a crash or a stop reaches all of them):
  heartbeat   our HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER)
  link        link receive health: HEARTBEAT age of the autopilot -> link up / lost
  telemetry   ATTITUDE(_QUATERNION) -> the attitude history used to rotate FRD bearings; STATUSTEXT
  bearings    the bearing source (UDP feed or SITL virtual camera) -> the BearingBook
  logger      flushes the flight log every log.flush_s (and on exit)
  main        connect -> handshake -> fixed-rate control loop -> on-stop action
(The link's bytes arrive through the event loop's datagram callback; PX4Vehicle's synchronous
listener keeps ``vehicle.state`` current without a task of its own.)

Every setpoint goes through ``safety.Envelope.apply`` and then the fresh-only SetpointSender.

``vehicle.backend: mavsdk`` swaps the vehicle for mavsdk_backend.MavsdkVehicle (same ``state``,
``set_mode("HOLD")``, ``land``; its own ``enter_offboard``) and the sender for its MavsdkSender;
the heartbeat and telemetry tasks become MAVSDK's telemetry subscriptions. The loop is shared.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from .bearings.attitude import AttitudeHistory  # noqa: E402
from .bearings.book import BearingBook  # noqa: E402
from .config import DroneConfig  # noqa: E402
from .control import EdgeSet, make_controller  # noqa: E402
from .flightlog import FlightLog, formation_header, versions  # noqa: E402
from .formation import bearing_error  # noqa: E402
from .reference import LeaderTracker  # noqa: E402
from .safety import Envelope, Mode, Setpoint, Supervisor  # noqa: E402
from .sim.metrics import convergence_time  # noqa: E402

LEADER_POSITION_RANGE_M = 2.0  # leaders use PX4's position hold only this close to their reference
CONVERGENCE_THRESHOLD = 0.1  # own-edge bearing error that counts as "converged" (summary)
EXIT_OK, EXIT_ERROR, EXIT_HANDSHAKE, EXIT_STOP_UNCONFIRMED, EXIT_LEFT_OFFBOARD = 0, 1, 3, 4, 5


class _Finished(Exception):
    """Raised by the main task to end the TaskGroup (cancelling the helpers)."""


@dataclass
class Outcome:
    exit_code: int = EXIT_OK
    reason: str = ""
    stop_mode: str | None = None
    history: list = field(default_factory=list)  # (t_mission, own bearing error, velocity error)


class Daemon:
    """Fly one vehicle of a formation from its DroneConfig.

    ``start_at``: shared mission start (UNIX s), overriding the config's ``start.time``;
    ``duration``: seconds of mission time after which the daemon stops (on-stop action);
    ``stop``: an asyncio.Event that ends the flight the same way (signals set it).
    """

    def __init__(self, cfg: DroneConfig, *, start_at: float | None = None, duration: float | None = None,
                 stop: asyncio.Event | None = None, log_path: str | Path | None = None,
                 logger: logging.Logger | None = None):
        self.cfg = cfg
        self.id = cfg.vehicle.id
        self.log = logger or logging.getLogger(f"offboard.daemon.{self.id}")
        self.start_at = start_at if start_at is not None else cfg.start.time
        self.duration = duration
        self.stop = stop or asyncio.Event()
        self.period = 1.0 / cfg.control.rate_hz
        self.envelope = Envelope(cfg.limits, cfg.geofence, hold_kp=cfg.control.leader_kp or 1.0)
        self.sup = Supervisor(cfg.timeouts.bearing_loss_s, cfg.timeouts.link_loss_s, cfg.control.min_neighbours)
        f = cfg.formation
        self.edges = EdgeSet.for_agents(f, [self.id])
        self.ctrl = make_controller(cfg.control.law, self.edges, cfg.control.controller_gains(cfg.limits))
        self.neighbours = cfg.neighbours
        self.book = BearingBook(self.id, self.neighbours, cfg.bearings.max_age_s, cfg.bearings.max_future_s)
        slot = {a: k for k, a in enumerate(self.neighbours)}
        self._edge_slot = np.array([slot[f.ids[j]] for j in self.edges.neighbour], dtype=int)
        self.attitude = AttitudeHistory(maxlen=512)
        self.mavsdk = cfg.vehicle.backend == "mavsdk"
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        self.log_path = Path(log_path) if log_path else cfg.log_dir / f"vehicle{self.id}-{stamp}-{os.getpid()}.csv"
        self.flog: FlightLog | None = None
        self.link = None
        self.vehicle = None
        self.sender = None
        self.outcome = Outcome()
        self.link_up = asyncio.Event()
        self.hold_point: np.ndarray | None = None
        self.tracker: LeaderTracker | None = None
        self._event = ""  # transition reason for the next log row
        self._v_cmd: np.ndarray | None = None  # bearing_pd in velocity mode: integrated command
        self._last_tick: float | None = None
        self._reported: set = set()
        self.ticks = 0
        self.overruns = 0
        self.max_tick_s = 0.0
        self.last_row: dict = {}

    # ------------------------------------------------------------------ helpers

    def transition(self, new: Mode, reason: str) -> None:
        self._note(self.sup.to(time.time(), new, reason))

    def _note(self, tr) -> None:
        """Log a transition once, and put it in the next flight-log row's ``event``."""
        if tr is not None:
            self.log.warning("vehicle %s: %s -> %s: %s", self.id, tr.old.value, tr.new.value, tr.reason)
            text = f"{tr.old.value}->{tr.new.value}: {tr.reason}"
            self._event = f"{self._event} | {text}" if self._event else text

    def mission_time(self, now: float) -> float | None:
        return None if self.start_at is None else now - self.start_at

    def _position(self) -> tuple[np.ndarray, np.ndarray]:
        st = self.vehicle.state
        return np.asarray(st.position, float), np.asarray(st.velocity, float)

    # ------------------------------------------------------------------ tasks

    async def _link_task(self) -> None:
        """Autopilot HEARTBEAT age -> ``link_up`` event (cleared when older than link_loss_s)."""
        limit = self.cfg.timeouts.link_loss_s
        while True:
            age = self.vehicle.state.link_age()
            if age <= limit:
                self.link_up.set()
            else:
                self.link_up.clear()
            await asyncio.sleep(0.1)

    async def _telemetry_task(self) -> None:
        sysid = self.cfg.vehicle.sysid
        async for msg in self.link.messages(["ATTITUDE_QUATERNION", "ATTITUDE", "STATUSTEXT"]):
            if msg.get_srcSystem() != sysid:
                continue
            name = msg.get_type()
            t = getattr(msg, "_rx_time", time.time())
            if name == "ATTITUDE_QUATERNION":
                self.attitude.add(t, (msg.q1, msg.q2, msg.q3, msg.q4))
                self._have_quaternion = t
            elif name == "ATTITUDE" and not t - getattr(self, "_have_quaternion", -1e9) < 0.5:
                from .bearings.attitude import from_euler

                self.attitude.add(t, from_euler(msg.roll, msg.pitch, msg.yaw))
            elif name == "STATUSTEXT":
                self.log.info("vehicle %s: autopilot says: %s", self.id, msg.text)

    async def _bearing_task(self, source) -> None:
        async for frame in source:
            rep = self.book.ingest(frame, time.time(), self.attitude)
            if rep.first_problem:
                key = next(iter(rep.dropped))
                if key not in self._reported:  # each kind of drop logged once (counted in the book)
                    self._reported.add(key)
                    self.log.warning("%s (further drops of this kind only counted)", rep.first_problem)

    async def _logger_task(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.log.flush_s)
            self.flog.flush()

    # ------------------------------------------------------------------ main phases

    async def _wait(self, aw, timeout: float | None = None):
        """Await ``aw`` unless the stop event comes first (then None)."""
        task = asyncio.ensure_future(aw)
        stopper = asyncio.ensure_future(self.stop.wait())
        try:
            done, _ = await asyncio.wait({task, stopper}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopper.cancel()
        if task in done:
            return task.result()
        task.cancel()
        try:
            await task
        except (asyncio.CancelledError, Exception):
            pass
        return None

    async def _retry_until_stopped(self, attempt, errors, what: str):
        """``await attempt()`` until it returns a result or the stop event comes (then None);
        ``errors`` (exception types) mean "not yet" and are logged once per try."""
        self.transition(Mode.CONNECTING, what)
        while not self.stop.is_set():
            try:
                got = await self._wait(attempt())
            except errors as exc:
                self.log.info("vehicle %s: %s; still waiting", self.id, exc)
                continue
            if got is not None:
                return got
        return None

    async def _connect(self) -> bool:
        v = self.cfg.vehicle
        got = await self._retry_until_stopped(lambda: self.vehicle.wait_heartbeat(5.0), TimeoutError,
                                              f"waiting for HEARTBEAT of sysid {v.sysid} on {v.url}")
        return got is not None

    def _hold_fn(self):
        """Setpoint stream during the handshake: hold the point where we are (if airborne and
        known), otherwise zero velocity; always through the envelope."""
        from .mavlink.setpoints import SetpointError

        def fn():
            p, v = self._position()
            if self.hold_point is not None and self.vehicle.state.altitude > 0.5:
                sp = self.envelope.hold(self.hold_point, p)
            else:
                sp = Setpoint.vel(np.zeros(3))
            safe, _ = self.envelope.apply(sp, p, v)
            try:
                return to_mavlink(safe)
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
        from .mavlink.handshake import HandshakeError, enter_offboard

        self.transition(Mode.HANDSHAKE, "streaming setpoints, requesting OFFBOARD, arming, climbing")
        enter = self.vehicle.enter_offboard if self.mavsdk else functools.partial(enter_offboard, self.vehicle)
        hs = asyncio.ensure_future(enter(
            self._hold_fn(), climb_to=self.cfg.start.altitude,
            rate_hz=min(self.cfg.control.rate_hz, 20.0), log=self.log,
            mode_timeout=self.cfg.timeouts.mode_confirm_s,
            climb_speed=min(1.0, self.cfg.limits.max_vertical_speed)))
        down = asyncio.ensure_future(self._until_link_down())
        stop = asyncio.ensure_future(self.stop.wait())
        try:
            done, _ = await asyncio.wait({hs, down, stop}, timeout=self.cfg.timeouts.handshake_s,
                                         return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (hs, down, stop):
                t.cancel()
            await asyncio.gather(hs, down, stop, return_exceptions=True)
        if hs in done and hs.exception() is None:
            p, _ = self._position()
            if np.all(np.isfinite(p)):
                self.hold_point = p.copy()  # hold here until the start / after a re-handshake
            self.log.info("vehicle %s: in OFFBOARD, armed, at %s (%s)", self.id, np.round(p, 2).tolist(), hs.result())
            return "ok"
        if stop in done:
            return "stop"
        if down in done:
            self.transition(Mode.LINK_LOST, f"no HEARTBEAT or telemetry for {self.vehicle.state.link_age():.1f} s during "
                                            f"the handshake (> {self.cfg.timeouts.link_loss_s:g} s)")
            return "link_lost"
        exc = hs.exception() if hs in done else TimeoutError(f"not done within {self.cfg.timeouts.handshake_s:g} s")
        if not isinstance(exc, (HandshakeError, TimeoutError)):
            raise exc
        self.outcome.exit_code, self.outcome.reason = EXIT_HANDSHAKE, f"handshake failed: {exc}"
        self.log.error("vehicle %s: %s", self.id, self.outcome.reason)
        return "failed"

    async def _wait_link(self) -> bool:
        """Link lost: nothing is streamed; wait for a *fresh* HEARTBEAT of the autopilot (one
        received after the loss was declared, not the link task's view, which may lag a tick)."""
        self.sender.stop()
        lost_at = time.time()
        while not self.stop.is_set():
            st = self.vehicle.state
            if st.heartbeat_time > lost_at:
                self.log.warning("vehicle %s: HEARTBEAT back (mode %s, armed %s): re-handshake", self.id,
                                 st.mode, st.armed)
                p, _ = self._position()
                if np.all(np.isfinite(p)):
                    self.hold_point = p.copy()  # the re-handshake holds where the vehicle is now
                return True
            await self._wait(asyncio.sleep(0.1))
        return False

    async def _main(self) -> None:
        from .mavlink.setpoints import SetpointSender

        try:
            if not await self._connect():
                return
            first = True
            while not self.stop.is_set():
                # 0.8 s < COM_OF_LOSS_T (1 s): a loop blocked this long stops the stream for good
                # (PX4's failsafe decides) and the daemon re-enters OFFBOARD once it runs again
                stall = max(0.8, 6 * self.period)
                self.sender = (self.vehicle.sender(stall) if self.mavsdk
                               else SetpointSender(self.vehicle, stall_timeout=stall))
                hs = await self._handshake()
                if hs == "link_lost":
                    if not await self._wait_link():
                        break
                    continue
                if hs != "ok":
                    break
                if first and self.start_at is None:
                    self.start_at = time.time()  # no shared start: start when ready
                first = False
                result = await self._fly()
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
            await self._stop_action()
            if self.vehicle is not None:
                self._log_row(time.time(), self.mission_time(time.time()), None, None, None, force=True)
            raise _Finished()

    # ------------------------------------------------------------------ control loop

    async def _fly(self) -> str:
        """Fixed-rate loop (drift-free: tick k at t0 + k * period on loop.time()); returns
        "link_lost", "restart" (our own stream stalled), "stop" or "left_offboard"."""
        loop = asyncio.get_running_loop()
        watch = asyncio.ensure_future(self.sender.watch())
        t0 = loop.time()
        k = 0
        self._last_tick = None
        self.ctrl.reset(None)
        self._enter_flying_state()
        not_offboard_since = None
        last_send = time.monotonic()
        own_gap_at = -1e9  # when our own setpoint stream last had a gap > 0.5 s
        try:
            while True:
                k += 1
                target = t0 + k * self.period
                delay = target - loop.time()
                if delay < -self.period:  # fell behind by more than a tick: skip, do not burst
                    skipped = int(-delay / self.period)
                    k += skipped
                    self.overruns += skipped
                    target = t0 + k * self.period
                    delay = target - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                if self.stop.is_set():
                    return "stop"
                now = time.time()
                tm = self.mission_time(now)
                if self.duration is not None and tm is not None and tm >= self.duration:
                    self.log.info("vehicle %s: --duration %.1f s reached", self.id, self.duration)
                    self.stop.set()
                    return "stop"
                st = self.vehicle.state
                self._note(self.sup.link(now, st.link_age(now)))
                if self.sup.mode == Mode.LINK_LOST:
                    self._log_row(now, tm, None, None, None)
                    return "link_lost"
                mono = time.monotonic()
                if mono - last_send > 0.5:
                    own_gap_at = mono
                last_send = mono
                if st.mode != "OFFBOARD" and mono - own_gap_at < 5.0:
                    # PX4 left OFFBOARD because *our* stream had a gap (a blocked loop): re-enter
                    self.transition(Mode.HANDSHAKE, f"vehicle in {st.mode} after a gap in our own setpoint "
                                                    f"stream: re-entering OFFBOARD")
                    return "restart"
                if st.mode != "OFFBOARD":
                    not_offboard_since = not_offboard_since or now
                    if now - not_offboard_since > max(2.0, 2 * self.cfg.timeouts.link_loss_s / 3):
                        self.outcome.exit_code = EXIT_LEFT_OFFBOARD
                        self.outcome.reason = (f"vehicle left OFFBOARD (now {st.mode}) without a link loss: "
                                               f"a pilot or a failsafe took over; the daemon does not fight it")
                        self.log.error("vehicle %s: %s", self.id, self.outcome.reason)
                        self.stop.set()
                        return "left_offboard"
                else:
                    not_offboard_since = None
                if watch.done() and watch.result():
                    # our own loop stalled: the stream stopped, PX4 fails over; re-enter OFFBOARD
                    self.transition(Mode.HANDSHAKE, f"setpoint stream stalled > {self.sender.stall_timeout:g} s "
                                                    f"(control loop blocked): re-entering OFFBOARD")
                    return "restart"
                t_tick = time.perf_counter()
                self._tick(loop.time(), now, tm)
                self.max_tick_s = max(self.max_tick_s, time.perf_counter() - t_tick)
        finally:
            watch.cancel()

    def _enter_flying_state(self) -> None:
        now = time.time()
        tm = self.mission_time(now)
        if tm is None or tm < 0:
            self.transition(Mode.WAIT_START, "in the air; holding until the mission start"
                            + ("" if self.start_at is None else f" at {self.start_at:.3f}"))
        else:
            self.transition(Mode.FLYING, "flying the formation")

    def _tick(self, mono: float, now: float, tm: float | None) -> None:
        cfg = self.cfg
        dt = self.period if self._last_tick is None else min(max(mono - self._last_tick, 0.5 * self.period), 4 * self.period)
        self._last_tick = mono
        self.ticks += 1
        p, v = self._position()
        snap = self.book.snapshot(now)
        g = snap.g[self._edge_slot]
        valid = snap.valid[self._edge_slot]
        n_valid = int(valid.sum())
        t_ref = -1.0 if tm is None else tm
        v0 = cfg.reference.v0(t_ref)
        v0_dot = cfg.reference.v0_dot(t_ref)
        mode = self.sup.mode
        if mode == Mode.WAIT_START and tm is not None and tm >= 0:
            self.transition(Mode.FLYING, "mission start")
            mode = self.sup.mode
            self.ctrl.reset(v[None, :] if np.all(np.isfinite(v)) else None)
            self._v_cmd = None
        if not cfg.is_leader:
            before = self.sup.mode
            self._note(self.sup.bearings(now, n_valid))
            if before == Mode.HOLD_BEARINGS and self.sup.mode == Mode.FLYING:
                self.ctrl.reset(v[None, :] if np.all(np.isfinite(v)) else None)
                self._v_cmd = None
            if before != Mode.HOLD_BEARINGS and self.sup.mode == Mode.HOLD_BEARINGS:
                self.hold_point = p.copy() if np.all(np.isfinite(p)) else self.hold_point
            mode = self.sup.mode

        alpha = ehat = None
        if mode == Mode.WAIT_START:
            if cfg.is_leader and cfg.reference_config.start_position is not None:
                target = np.asarray(cfg.reference_config.start_position, float)
                if cfg.control.leader_setpoint == "position" and not self.mavsdk and np.all(np.isfinite(p)) \
                        and np.linalg.norm(target - p) < LEADER_POSITION_RANGE_M:
                    sp = Setpoint.pos_vel(target, np.zeros(3))  # PX4's position loop holds the start
                else:
                    sp = Setpoint.vel(cfg.control.leader_kp * (target - p))
            else:
                sp = self.envelope.hold(self.hold_point if self.hold_point is not None else p, p)
        elif mode == Mode.HOLD_BEARINGS:
            sp = self.envelope.hold(self.hold_point if self.hold_point is not None else p, p)
        elif cfg.is_leader:
            if self.tracker is None:
                start = cfg.reference_config.start_position
                p_start = np.asarray(start, float) if start is not None else (
                    self.hold_point if self.hold_point is not None else p)
                # p_ref(t) = p_start + integral of v0 from the *shared* start: a leader that joins
                # late catches up (saturated), so the leaders stay where the formation needs them
                self.tracker = LeaderTracker(cfg.reference, np.asarray(p_start, float), cfg.control.leader_kp)
            p_ref = self.tracker.p_ref(tm)
            # the MAVSDK backend streams velocity setpoints only: its leaders fly the velocity law
            if cfg.control.leader_setpoint == "position" and not self.mavsdk and np.all(np.isfinite(p)) \
                    and np.linalg.norm(p_ref - p) < LEADER_POSITION_RANGE_M:
                sp = Setpoint.pos_vel(p_ref, v0)
            else:  # far from the reference (or asked): our saturated velocity law brings it back
                sp = Setpoint.vel(self.tracker.velocity_setpoint(tm, p))
        else:
            u = np.asarray(self.ctrl.step(dt, g, valid, v[None], v0[None], v0_dot[None],
                                          age=snap.age[self._edge_slot]))[0]
            ehat = np.asarray(getattr(self.ctrl, "E_hat", np.full((1, 3), np.nan)))[0]
            if cfg.control.setpoint == "acceleration":
                sp = Setpoint.acc(u)
            elif hasattr(self.ctrl, "velocity_command"):  # ndo_backstepping: v0 + alpha; ndo_px4, bearing_plain
                alpha = np.asarray(self.ctrl.alpha)[0] if hasattr(self.ctrl, "alpha") else None
                sp = Setpoint.vel(np.asarray(self.ctrl.velocity_command)[0])
            else:  # bearing_pd has no virtual velocity: integrate its acceleration into a command
                if self._v_cmd is None:
                    self._v_cmd = v.copy() if np.all(np.isfinite(v)) else np.zeros(3)
                self._v_cmd = self._v_cmd + u * dt
                sp = Setpoint.vel(self._v_cmd)
        safe, reasons = self.envelope.apply(sp, p, v, hold_position=self.hold_point)
        if "non-finite" in reasons and "non-finite" not in self._reported:
            self._reported.add("non-finite")
            self.log.error("vehicle %s: non-finite setpoint replaced by a hold (%s)", self.id, sp)
        if "outside-fence" in reasons:
            if "fence" not in self._reported:
                self._reported.add("fence")
                text = f"geofence: outside {cfg.geofence.min}..{cfg.geofence.max}, returning"
                self._event = f"{self._event} | {text}" if self._event else text
                self.log.warning("vehicle %s: outside the geofence at %s: commanding back inside", self.id,
                                 np.round(p, 2).tolist())
        else:
            self._reported.discard("fence")
        if self._v_cmd is not None and safe.velocity is not None:
            self._v_cmd = safe.velocity.copy()  # anti-windup for the integrated command
        from .mavlink.setpoints import SetpointError

        try:
            self.sender.send(to_mavlink(safe), time.monotonic())
        except SetpointError as exc:  # cannot happen after the envelope; logged, never sent
            self.log.error("vehicle %s: setpoint refused: %s", self.id, exc)
        self._log_row(now, tm, (g, valid, n_valid), safe, (v0, alpha, ehat))

    def _log_row(self, now, tm, bear, sp, extra, force: bool = False) -> None:
        st = self.vehicle.state
        p, v = self._position()
        if bear is None:
            snap = self.book.snapshot(now)
            g, valid = snap.g[self._edge_slot], snap.valid[self._edge_slot]
        else:
            g, valid, _ = bear
        err = float(bearing_error(g[valid], self.edges.g_star[valid])) if valid.any() else math.nan
        v0, alpha, ehat = extra if extra is not None else (None, None, None)
        v0r = self.cfg.reference.v0(-1.0 if tm is None else tm) if v0 is None else v0
        verr = float(np.linalg.norm(v - v0r))
        if tm is not None and self.sup.mode == Mode.FLYING:
            self.outcome.history.append((tm, err, verr))
        # book order for the log (neighbours sorted); edges map 1:1 to neighbours for one agent
        gb = np.zeros((len(self.neighbours), 3))
        vb = np.zeros(len(self.neighbours), bool)
        gb[self._edge_slot], vb[self._edge_slot] = g, valid
        row = dict(t=now, t_mission=tm, mode=st.mode or "", armed=st.armed, state=self.sup.mode.value, pos=p, vel=v,
                   g=gb, g_ok=vb, bearing_error=err, velocity_error=verr, v0=v0r, alpha=alpha, ehat=ehat,
                   sp_kind=sp.kind if sp is not None else "none", sp=sp.vector() if sp is not None else None,
                   event=self._event)
        self._event = ""
        self.last_row = row
        rate = self.cfg.log.rate_hz
        if rate is None or force or row["event"] or now - getattr(self, "_last_log_t", -1e9) >= 1.0 / rate:
            self._last_log_t = now
            self.flog.row(**row)

    # ------------------------------------------------------------------ stopping

    async def _stop_action(self) -> None:
        """The configured on-stop action, confirmed from HEARTBEAT, while a hold is streamed."""
        v = self.vehicle
        if v is None or not v.state.armed or self.outcome.exit_code == EXIT_LEFT_OFFBOARD:
            self.transition(Mode.STOPPED, "not armed: nothing to do" if v is None or not v.state.armed
                            else "vehicle under external control: no action")
            return
        if not v.state.link_age() <= self.cfg.timeouts.link_loss_s:
            self.transition(Mode.STOPPED, "link lost: the vehicle's own failsafe decides")
            return
        action = self.cfg.on_stop
        self.transition(Mode.STOPPING, f"on-stop action {action.upper()}")
        p, _ = self._position()
        hold = p.copy() if np.all(np.isfinite(p)) else self.hold_point
        from .mavlink.setpoints import send_setpoint

        async def stream():
            while True:  # keeps PX4 in a defined state until the new mode is confirmed
                pp, vv = self._position()
                safe, _ = self.envelope.apply(self.envelope.hold(hold, pp), pp, vv)
                send_setpoint(v, to_mavlink(safe))
                await asyncio.sleep(0.05)

        # MAVSDK: no raw stream; its set_mode("HOLD") sends zero velocity, which MAVSDK resends
        streamer = asyncio.ensure_future(stream()) if v.state.mode == "OFFBOARD" and not self.mavsdk else None
        timeout = self.cfg.timeouts.mode_confirm_s
        ok = False
        try:
            for _ in range(2):
                ok = await (v.set_mode("HOLD", confirm_timeout=timeout) if action == "hold"
                            else v.land(confirm_timeout=timeout))
                if ok:
                    break
        finally:
            if streamer is not None:
                streamer.cancel()
        self.outcome.stop_mode = v.state.mode
        if ok:
            self.transition(Mode.STOPPED, f"{action.upper()} confirmed from HEARTBEAT (mode {v.state.mode})")
        else:
            self.outcome.exit_code = self.outcome.exit_code or EXIT_STOP_UNCONFIRMED
            self.outcome.reason = self.outcome.reason or f"on-stop {action.upper()} not confirmed: {v.last_error}"
            self.transition(Mode.STOPPED, self.outcome.reason + "; streaming stopped, PX4's failsafe decides")

    # ------------------------------------------------------------------ entry point

    def _make_source(self):
        b = self.cfg.bearings
        if b.source == "udp":
            from .bearings.sources import UdpBearingSource

            return UdpBearingSource(b.host, b.port, observer_id=self.id)
        from .bearings.virtual_camera import SitlVirtualCamera
        from .mavlink.url import parse_url

        ep = parse_url(b.gcs_url)
        return SitlVirtualCamera(self.cfg.formation, gcs_host=ep.host, gcs_port=ep.port, observer=self.id,
                                 send=b.share)

    def header(self) -> dict:
        return {"vehicle": self.id, "sysid": self.cfg.vehicle.sysid, "role": self.cfg.role,
                "backend": self.cfg.vehicle.backend,
                "law": self.cfg.control.law, "setpoint": self.cfg.control.setpoint,
                "rate_hz": self.cfg.control.rate_hz, "start_time": self.start_at, "config": self.cfg.summary(),
                "formation": formation_header(self.cfg.formation), "gains": self.cfg.control.controller_gains(self.cfg.limits),
                "edges": {"neighbours": [self.cfg.formation.ids[j] for j in self.edges.neighbour],
                          "g_star": self.edges.g_star.tolist()},
                "versions": versions(), "pid": os.getpid()}

    async def _connect_mavsdk(self):
        """MAVSDK's connection and first autopilot (sysid checked), retried until the stop event."""
        from .mavlink.mavsdk_backend import MavsdkBackendError, MavsdkVehicle

        v = self.cfg.vehicle
        return await self._retry_until_stopped(
            lambda: MavsdkVehicle.connect(v.url, v.sysid, timeout=5.0, log=self.log), MavsdkBackendError,
            f"MAVSDK: waiting for autopilot sysid {v.sysid} on {v.url}")

    async def run(self) -> dict:
        """Fly until stopped; returns the summary (also for a failed handshake)."""
        from .mavlink.link import MavlinkLink
        from .mavlink.px4 import PX4Vehicle

        cfg = self.cfg
        self.flog = FlightLog(self.log_path, self.header(), self.neighbours)
        source = self._make_source()
        try:
            if self.mavsdk:
                self.vehicle = await self._connect_mavsdk()
                if self.vehicle is None:  # stopped before MAVSDK found the autopilot
                    self.transition(Mode.STOPPED, "stopped before MAVSDK found the autopilot")
                    return self.summary()
                self.attitude = self.vehicle.state.attitude_history  # fed by MAVSDK's quaternion
            else:
                self.link = await MavlinkLink.open(cfg.vehicle.url, cfg.vehicle.source_system,
                                                   cfg.vehicle.companion_compid)
                self.vehicle = PX4Vehicle(self.link, cfg.vehicle.sysid)
            await source.start()
            try:
                async with asyncio.TaskGroup() as tg:
                    if self.mavsdk:  # MAVSDK sends our HEARTBEAT itself
                        tg.create_task(self.vehicle.telemetry_task(), name=f"telemetry-{self.id}")
                    else:
                        tg.create_task(self.vehicle.heartbeat_task(), name=f"heartbeat-{self.id}")
                        tg.create_task(self._telemetry_task(), name=f"telemetry-{self.id}")
                    tg.create_task(self._link_task(), name=f"link-{self.id}")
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
                    if self.link is not None:
                        await self.link.close()
                    if self.mavsdk and self.vehicle is not None:
                        await self.vehicle.close()
                finally:
                    self.flog.close()
        return self.summary()

    def summary(self) -> dict:
        h = self.outcome.history
        tail = [r for r in h if r[0] >= (h[-1][0] - 2.0)] if h else []
        finite_mean = lambda xs: float(np.mean(xs)) if xs else math.nan  # noqa: E731
        be = finite_mean([r[1] for r in tail if math.isfinite(r[1])])
        ve = finite_mean([r[2] for r in tail if math.isfinite(r[2])])
        conv = None
        if h:  # the paper's CT: time after which the own-edge error stays below the threshold
            t = np.array([r[0] for r in h])
            ct = float(convergence_time(t, np.array([r[1] for r in h]), np.ones(t.size, bool), CONVERGENCE_THRESHOLD))
            conv = ct if math.isfinite(ct) else None
        return {"vehicle": self.id, "role": self.cfg.role, "bearing_error": _num(be), "velocity_error": _num(ve),
                "convergence_time_s": _num(conv), "convergence_threshold": CONVERGENCE_THRESHOLD,
                "exit_code": self.outcome.exit_code, "reason": self.outcome.reason,
                "final_mode": self.outcome.stop_mode, "state": self.sup.mode.value,
                "bearings_accepted": self.book.accepted_total, "bearings_dropped": dict(self.book.dropped_totals),
                "ticks": self.ticks, "overruns": self.overruns, "max_tick_ms": round(1e3 * self.max_tick_s, 2), "log": str(self.log_path),
                "transitions": [[round(t.t, 3), t.new.value, t.reason] for t in self.sup.transitions]}


def _num(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else round(float(x), 6)


def to_mavlink(sp: Setpoint):
    """safety.Setpoint -> offboard.mavlink.setpoints.Setpoint (raises SetpointError if invalid)."""
    from .mavlink import setpoints as S

    if sp.kind == "velocity":
        return S.velocity(sp.velocity)
    if sp.kind == "acceleration":
        return S.acceleration(sp.acceleration)
    if sp.kind == "position":
        return S.position(sp.position)
    return S.position_velocity(sp.position, sp.velocity)


def summary_line(summary: dict) -> str:
    keep = {k: summary[k] for k in ("vehicle", "role", "bearing_error", "velocity_error", "convergence_time_s",
                                    "exit_code", "final_mode", "log")}
    return json.dumps(keep, separators=(",", ":"))
