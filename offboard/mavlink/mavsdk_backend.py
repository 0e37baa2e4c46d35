"""Velocity setpoints through MAVSDK 4 (``mavsdk.asyncio``, in-process, no mavsdk_server).

An alternative to the pymavlink path for users who already run MAVSDK. Limits (docs/mavlink.md):
MAVSDK re-sends the last setpoint every 50 ms on its own, so a hung controller never trips PX4's
offboard-loss failsafe (our ``SetpointSender`` stops instead); its acceleration setpoint carries
no yaw or yaw rate; it has no MAVLink 2 signing; velocity always carries a yaw (degrees).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time

import numpy as np

from .handshake import ClimbState, climb_velocity
from .setpoints import SetpointError, SetpointSender, checked, vec3
from ..core import clock

log = logging.getLogger(__name__)


class MavsdkBackendError(RuntimeError):
    pass


class AutopilotNotFound(TimeoutError):
    """MAVSDK found no autopilot (or not ours) within the timeout: retried like a missing HEARTBEAT."""


class MavsdkBackend:
    """``b = await MavsdkBackend.connect("udpin://0.0.0.0:14540", target_system=1)``, then
    ``await b.start_offboard()``, ``await b.arm()``, ``await b.send_velocity(v)`` ..., ``await b.close()``."""

    def __init__(self, mavsdk, system, target_system: int) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self._mavsdk = mavsdk
        self.system = system
        self.target_system = target_system
        self.offboard = OffboardAsync(system)
        self.action = ActionAsync(system)
        self.telemetry = TelemetryAsync(system)
        self.yaw_deg = 0.0  # the yaw sent with every velocity (MAVSDK's velocity always has one)
        self.last_time: float | None = None
        self.counts = dict(sent=0, stale=0)
        self._closed = False

    @classmethod
    async def connect(cls, url: str, target_system: int | None = None, timeout: float = 10.0) -> MavsdkBackend:
        """Connect (MAVSDK URL, e.g. ``udpin://0.0.0.0:14540``) and wait for the first autopilot;
        MavsdkBackendError if none appears or its sysid is not ``target_system``."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        md = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            await md.add_any_connection(url)
            system = await md.first_autopilot(timeout_s=timeout)
            if system is None:
                raise MavsdkBackendError(f"MAVSDK {url}: no autopilot within {timeout:.1f} s")
            sysid = await system.get_system_id()
            if target_system is not None and sysid != target_system:
                raise MavsdkBackendError(f"MAVSDK {url}: expected autopilot sysid {target_system}, got {sysid}")
        except BaseException:
            md.destroy()
            raise
        return cls(md, system, sysid)

    async def _vel(self, v, yaw: float | None):
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        n, e, d = (float(x) for x in vec3("velocity", v))
        if yaw is not None:
            if not math.isfinite(yaw):
                raise SetpointError(f"setpoint yaw: non-finite value {yaw}")
            self.yaw_deg = math.degrees(yaw)
        await self.offboard.set_velocity_ned(VelocityNedYaw(n, e, d, self.yaw_deg))

    async def start_offboard(self, v=(0.0, 0.0, 0.0), yaw: float | None = None,
                             proof_of_life_s: float = 1.2) -> None:
        """Set a first setpoint (MAVSDK refuses to start without one), let MAVSDK stream it at
        20 Hz for ``proof_of_life_s`` (PX4 wants > 1 s before OFFBOARD and before arming in
        it), then start OFFBOARD."""
        from mavsdk.asyncio.plugins.offboard import OffboardError

        if yaw is None:
            try:
                heading = float((await self.telemetry.attitude_euler()).yaw_deg)
            except Exception:
                heading = math.nan
            if math.isfinite(heading):  # MAVSDK reports NaN before the first ATTITUDE: keep 0
                self.yaw_deg = heading
        await self._vel(v, yaw)
        await asyncio.sleep(proof_of_life_s)
        try:
            await self.offboard.start()
        except OffboardError as e:
            raise MavsdkBackendError(f"sysid {self.target_system}: MAVSDK offboard start refused: "
                                     f"{getattr(e.result, 'name', e.result)}") from e

    async def arm(self) -> None:
        await self.action.arm()

    async def disarm(self) -> None:
        await self.action.disarm()

    async def land(self) -> None:
        await self.action.land()

    async def send_velocity(self, v, yaw: float | None = None, now: float | None = None) -> bool:
        """Velocity setpoint, NED m/s, yaw rad (None: keep the last yaw). Like
        ``SetpointSender.send_velocity``: not-fresh ``now`` (monotonic) is refused (False),
        non-finite values raise SetpointError and are never handed to MAVSDK."""
        t = time.monotonic() if now is None else now
        if self.last_time is not None and t <= self.last_time:
            self.counts["stale"] += 1
            return False
        await self._vel(v, yaw)
        self.last_time = t
        self.counts["sent"] += 1
        return True

    async def stop_offboard(self) -> None:
        """Stop OFFBOARD (MAVSDK switches to HOLD) and MAVSDK's own setpoint stream."""
        await self.offboard.stop()

    async def is_active(self) -> bool:
        return await self.offboard.is_active()

    async def flight_mode(self) -> str:
        return (await self.telemetry.flight_mode()).name

    async def armed(self) -> bool:
        return bool(await self.telemetry.armed())

    async def position_velocity_ned(self) -> tuple[np.ndarray, np.ndarray]:
        pv = await self.telemetry.position_velocity_ned()
        p, v = pv.position, pv.velocity
        return (np.array([p.north_m, p.east_m, p.down_m]), np.array([v.north_m_s, v.east_m_s, v.down_m_s]))

    async def close(self) -> None:
        """Release the plugins, then MAVSDK (in that order, or the native side may crash)."""
        if self._closed:
            return
        self._closed = True
        for plugin in (self.offboard, self.action, self.telemetry):
            try:
                plugin.destroy()
            except Exception:
                log.exception("MAVSDK plugin destroy failed")
        await asyncio.sleep(0)
        self._mavsdk.destroy()


# ----------------------------------------------------------------------------------------------
# The Vehicle interface (offboard/mavlink/vehicle.py) over MAVSDK.

_MODE_NAMES = {"RETURN_TO_LAUNCH": "RTL", "FOLLOW_ME": "FOLLOW", "READY": "HOLD"}


def mavsdk_mode_name(flight_mode) -> str:
    """MAVSDK FlightMode -> the PX4 mode name used by MavlinkVehicle ("OFFBOARD", "HOLD", ...)."""
    name = getattr(flight_mode, "name", str(flight_mode))
    return _MODE_NAMES.get(name, name)


class MavsdkVehicle:
    """The ``Vehicle`` interface (offboard/mavlink/vehicle.py) over MAVSDK: ``state`` (a
    px4.VehicleState fed by MAVSDK telemetry: mode, armed, position/velocity NED, the attitude
    history; the time of the last flight-mode update stands in for the HEARTBEAT time, MAVSDK
    reports one per HEARTBEAT), ``connect`` (MAVSDK's connection and first autopilot, then a
    fresh flight mode), ``run`` (the telemetry subscriptions), ``status_texts``,
    ``enter_offboard`` (MAVSDK's own start, confirmed from its flight-mode telemetry),
    ``set_mode("HOLD")``, ``land``, ``sender(stall_timeout)``. Velocity setpoints only."""

    backend = "mavsdk"
    supports_position_setpoints = False  # MAVSDK streams velocity setpoints only
    streams_hold_on_stop = False  # its set_mode("HOLD") sends zero velocity, which MAVSDK resends

    def __init__(self, backend: MavsdkBackend | None, log: logging.Logger | None = None, *,
                 url: str = "", target_system: int | None = None) -> None:
        from ..core.rotation import AttitudeHistory
        from .px4 import VehicleState

        self.backend = backend
        self.url = url
        self.target_system = backend.target_system if backend is not None else int(target_system)
        self.state = VehicleState(self.target_system,
                                  attitude_history=AttitudeHistory(maxlen=512, tolerance_s=0.25))
        self.last_error = ""
        self.log = log or globals()["log"]
        self._connected = asyncio.Event()
        self._texts: asyncio.Queue = asyncio.Queue(maxsize=100)
        if backend is not None:
            self._connected.set()

    @classmethod
    async def open(cls, url: str, target_system: int, log: logging.Logger | None = None) -> MavsdkVehicle:
        """Nothing is opened yet: ``connect`` finds the autopilot (MAVSDK loads on first use)."""
        return cls(None, log, url=url, target_system=target_system)

    @property
    def description(self) -> str:
        return f"MAVSDK: waiting for autopilot sysid {self.target_system} on {self.url}"

    async def connect(self, timeout: float = 5.0):
        """MAVSDK's connection and the first autopilot (sysid checked), then a fresh flight-mode
        update; TimeoutError (AutopilotNotFound) if either does not come within ``timeout``."""
        if self.backend is None:
            try:
                self.backend = await MavsdkBackend.connect(self.url, self.target_system, timeout)
            except MavsdkBackendError as e:
                raise AutopilotNotFound(str(e)) from e
            self._connected.set()
        return await self.wait_heartbeat(timeout)

    @property
    def attitude(self):
        return self.state.attitude_history

    async def status_texts(self):
        """``async for text in vehicle.status_texts()``: the autopilot's STATUSTEXT."""
        while True:
            yield await self._texts.get()

    # ---------------------------------------------------------------- telemetry
    async def run(self) -> None:
        """Runs until cancelled: MAVSDK subscriptions -> ``state`` (one child task each)."""
        await self._connected.wait()
        t = self.backend.telemetry
        st = self.state

        async def modes():
            async for m in t.subscribe_flight_mode():
                st.mode = mavsdk_mode_name(m)
                st.heartbeat_time = clock.now()
                st.heartbeats += 1

        async def armed():
            async for a in t.subscribe_armed():
                st.armed = bool(a)

        async def posvel():
            async for pv in t.subscribe_position_velocity_ned():
                p, v = pv.position, pv.velocity
                st.position = np.array([p.north_m, p.east_m, p.down_m])
                st.velocity = np.array([v.north_m_s, v.east_m_s, v.down_m_s])
                st.position_time = clock.now()

        async def attitude():
            async for q in t.subscribe_attitude_quaternion():
                now = clock.now()
                att = np.array([q.w, q.x, q.y, q.z], float)
                if np.all(np.isfinite(att)):
                    st.attitude, st.attitude_time = att, now
                    st.attitude_history.add(now, att)

        async def texts():
            async for s in t.subscribe_status_text():
                st.statustext.append((clock.now(), getattr(s.type, "name", s.type), s.text))
                if self._texts.full():
                    self._texts.get_nowait()
                self._texts.put_nowait(s.text)

        async with asyncio.TaskGroup() as tg:
            for fn in (modes, armed, posvel, attitude, texts):
                tg.create_task(fn(), name=f"mavsdk-{fn.__name__}-{self.target_system}")

    async def wait_until(self, predicate, timeout: float, poll: float = 0.05) -> bool:
        end = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > end:
                return False
            await asyncio.sleep(poll)
        return True

    async def wait_heartbeat(self, timeout: float = 5.0, fresh_s: float = 1.5):
        """The first fresh flight-mode update (MAVSDK sends one per HEARTBEAT); TimeoutError."""
        if not await self.wait_until(lambda: self.state.heartbeat_age() <= fresh_s, timeout):
            raise TimeoutError(f"sysid {self.target_system}: no MAVSDK flight-mode update within {timeout:.1f} s")
        return self.state.mode

    # ---------------------------------------------------------------- commands
    async def _try(self, what: str, coro) -> bool:
        try:
            await coro
            return True
        except Exception as e:  # MAVSDK's ActionError / OffboardError: refusal in words
            self.last_error = f"sysid {self.target_system}: {what} refused: {getattr(e, 'result', e)}"
            return False

    async def enter_offboard(self, setpoint_fn, *, climb_to: float | None, rate_hz: float = 20.0,
                             log: logging.Logger | None = None, mode_timeout: float = 3.0,
                             climb_speed: float = 1.0, climb_tolerance: float = 0.3,
                             climb_timeout: float = 30.0, retries: int = 3) -> dict:
        """MAVSDK's OFFBOARD start (first setpoint, its own 20 Hz resend, offboard.start),
        confirmed from the flight-mode telemetry; arm (confirmed from telemetry); climb to
        ``climb_to`` with velocity setpoints. ``setpoint_fn()`` gives the hold setpoint (an
        offboard.mavlink.setpoints.Setpoint, velocity) while waiting. HandshakeError after
        ``retries``."""
        from .handshake import HandshakeError

        log = log or self.log
        sysid, st, t0 = self.target_system, self.state, time.monotonic()
        period = 1.0 / rate_hz

        async def push_hold():
            sp = setpoint_fn()
            if sp is not None and sp.kind == "velocity":
                await self.backend.send_velocity(sp.velocity)

        for attempt in range(retries):
            if attempt:
                log.warning("sysid %s: MAVSDK offboard attempt %d/%d failed: %s", sysid, attempt, retries,
                            self.last_error)
                await asyncio.sleep(float(attempt))
            self.last_error = ""
            if st.mode != "OFFBOARD":
                sp = setpoint_fn()
                v = sp.velocity if sp is not None and sp.kind == "velocity" else (0.0, 0.0, 0.0)
                try:
                    await self.backend.start_offboard(v)
                except MavsdkBackendError as e:
                    self.last_error = str(e)
                    continue
                if not await self.wait_until(lambda: st.mode == "OFFBOARD", mode_timeout):
                    self.last_error = (f"sysid {sysid}: MAVSDK started offboard but telemetry says "
                                       f"{st.mode} after {mode_timeout:g} s")
                    continue
                log.info("sysid %s: OFFBOARD confirmed from MAVSDK flight-mode telemetry", sysid)
            if not st.armed:
                if not await self._try("arm", self.backend.arm()) or \
                        not await self.wait_until(lambda: st.armed, 2.0):
                    self.last_error = self.last_error or f"sysid {sysid}: arm not confirmed by telemetry"
                    continue
                log.info("sysid %s: armed (MAVSDK telemetry)", sysid)
            if climb_to is not None and not st.altitude >= climb_to - climb_tolerance:
                end, cs = time.monotonic() + climb_timeout, ClimbState()
                while not st.altitude >= climb_to - climb_tolerance and time.monotonic() < end \
                        and st.mode == "OFFBOARD":
                    await self.backend.send_velocity(climb_velocity(st, climb_to, climb_speed, cs))
                    await asyncio.sleep(period)
                await push_hold()
                if not st.altitude >= climb_to - climb_tolerance:
                    self.last_error = f"sysid {sysid}: climb to {climb_to:g} m not reached (at {st.altitude:.2f} m)"
                    continue
            if st.mode == "OFFBOARD" and st.armed:
                return {"attempts": attempt + 1, "seconds": time.monotonic() - t0, "backend": "mavsdk"}
            self.last_error = f"sysid {sysid}: lost OFFBOARD/arming (mode {st.mode}, armed {st.armed})"
        raise HandshakeError(f"sysid {sysid}: OFFBOARD (MAVSDK) not entered after {retries} attempts: "
                             f"{self.last_error}")

    async def set_mode(self, name: str, confirm_timeout: float = 3.0) -> bool:
        """Only HOLD: zero velocity, then MAVSDK's offboard stop (which commands HOLD and ends
        its resend) or action.hold; confirmed from the flight-mode telemetry."""
        if name != "HOLD":
            raise ValueError(f"MAVSDK backend: set_mode supports HOLD only, not {name}")
        b = self.backend
        try:
            await b.send_velocity((0.0, 0.0, 0.0))
        except Exception:
            pass
        if self.state.mode == "OFFBOARD":
            ok = await self._try("offboard stop (HOLD)", b.stop_offboard())
        else:
            ok = await self._try("HOLD", b.action.hold())
        if ok and await self.wait_until(lambda: self.state.mode == "HOLD", confirm_timeout):
            return True
        self.last_error = self.last_error or f"sysid {self.target_system}: HOLD not confirmed (mode {self.state.mode})"
        return False

    async def land(self, confirm_timeout: float = 3.0) -> bool:
        if await self._try("LAND", self.backend.land()) and \
                await self.wait_until(lambda: self.state.mode == "LAND", confirm_timeout):
            try:  # MAVSDK would otherwise keep resending the last setpoint in the background
                await self.backend.offboard.stop()
            except Exception:
                pass
            return True
        self.last_error = self.last_error or f"sysid {self.target_system}: LAND not confirmed (mode {self.state.mode})"
        return False

    def sender(self, stall_timeout: float) -> MavsdkSender:
        return MavsdkSender(self, stall_timeout)

    def send_setpoint(self, sp) -> None:
        raise SetpointError("MAVSDK backend: no raw setpoint stream (use sender())")

    def batch_receive(self, on: bool) -> bool:
        return False  # mavsdk_server owns the telemetry link

    def drain(self) -> None:
        pass

    async def close(self) -> None:
        if self.backend is not None:
            await self.backend.close()

    aclose = close


class MavsdkSender(SetpointSender):
    """SetpointSender's interface (``send(sp, now)``, ``watch()``, ``stop()``, ``reset()``) over
    MAVSDK, velocity setpoints only. ``send`` is synchronous: it leaves the newest velocity in a
    slot that ``watch()`` hands to MAVSDK (one writer, newest wins).

    The stall mitigation: MAVSDK re-sends the last setpoint every 50 ms by itself, so a stalled
    control loop never trips PX4's offboard-loss failsafe. A watchdog *thread* (it runs even
    while the event loop is blocked) sees no fresh ``send`` for ``stall_timeout`` and then
    replaces the stale setpoint by zero velocity and stops offboard (MAVSDK commands HOLD),
    through MAVSDK's synchronous plugin; ``watch()`` then returns True like SetpointSender's."""

    def __init__(self, vehicle: MavsdkVehicle, stall_timeout: float = 0.8, clock=time.monotonic) -> None:
        super().__init__(vehicle, stall_timeout, clock)
        self.counts["handed"] = 0
        self._slot = None
        self._wake = asyncio.Event()

    def _deliver(self, sp) -> None:
        checked(sp)
        if sp.kind != "velocity":
            raise SetpointError(f"MAVSDK backend: only velocity setpoints, not {sp.kind}")
        self._slot = sp.velocity
        self._wake.set()

    def _stall_hold(self) -> None:
        """Watchdog thread: stale setpoint -> zero velocity + offboard stop (HOLD), synchronously."""
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        b = self.vehicle.backend
        try:
            b.offboard._plugin.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, b.yaw_deg))
            b.offboard._plugin.stop()
        except Exception as e:  # logged; the daemon's restart path re-checks the mode
            log.error("sysid %s: stall HOLD through MAVSDK failed: %s", b.target_system, e)

    def _watchdog(self, done) -> None:
        period = self.stall_timeout / 5
        while not (self.stopped or done.is_set()):
            last = self.last_time
            if last is not None and self.clock() - last > self.stall_timeout:
                self.stalled = True
                log.warning("sysid %s: no fresh setpoint for %.2f s (> %.2f s): MAVSDK would resend the "
                            "stale one; commanded zero velocity and HOLD", self.vehicle.target_system,
                            self.clock() - last, self.stall_timeout)
                self._stall_hold()
                return
            done.wait(period)

    async def watch(self) -> bool:
        """Hand sends to MAVSDK until a stall (True, after the HOLD) or ``stop()`` (False)."""
        import threading

        done = threading.Event()
        dog = threading.Thread(target=self._watchdog, args=(done,), daemon=True,
                               name=f"mavsdk-watchdog-{self.vehicle.target_system}")
        dog.start()
        try:
            while not self.stopped:
                if self.stalled:
                    await asyncio.to_thread(dog.join)
                    self.stalled_event.set()
                    return True
                try:
                    await asyncio.wait_for(self._wake.wait(), self.stall_timeout / 5)
                except TimeoutError:
                    continue
                self._wake.clear()
                v, self._slot = self._slot, None
                if v is not None and not self.stalled and not self.stopped:
                    await self.vehicle.backend._vel(v, None)
                    self.counts["handed"] += 1
            return False
        finally:
            done.set()


