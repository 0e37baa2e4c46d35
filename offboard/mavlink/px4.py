"""PX4 client on top of a MavlinkLink: mode table, vehicle state from telemetry, commands, params.
``MavlinkVehicle`` is the pymavlink implementation of ``offboard.mavlink.vehicle.Vehicle``.

Everything the vehicle says is taken in by one synchronous listener on the link (no task to
own): it keeps ``VehicleState`` current, including the one attitude history the daemon rotates
body-frame bearings with; the coroutines below wait on futures that listener resolves. Modes are confirmed from
HEARTBEAT, never from a COMMAND_ACK alone (PX4 ACKs an OFFBOARD request it does not take).
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np


from pymavlink.dialects.v20 import common as mavlink2

from .link import MavlinkLink, is_autopilot_heartbeat, rx_time, send_heartbeats
from .signing import describe as describe_signing, rejections
from ..core.rotation import AttitudeHistory, attitude_of
from ..core import clock

log = logging.getLogger(__name__)

# PX4 main/sub modes (px4_custom_mode.h); custom_mode = main << 16 | sub << 24.
MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "TAKEOFF": (4, 2), "HOLD": (4, 3),
    "MISSION": (4, 4), "RTL": (4, 5), "LAND": (4, 6), "FOLLOW": (4, 8), "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0), "ACRO": (5, 0),
}
_BY_MAIN_SUB = {v: k for k, v in MODES.items()}
SETTABLE_MODES = ("OFFBOARD", "POSCTL", "HOLD", "TAKEOFF", "RTL", "LAND")


def custom_mode(name: str) -> int:
    """PX4 custom_mode for a mode name, e.g. custom_mode("OFFBOARD") == 393216."""
    try:
        main, sub = MODES[name]
    except KeyError:
        raise ValueError(f"unknown PX4 mode {name!r}; known: {', '.join(MODES)}") from None
    return main << 16 | sub << 24


def mode_name(custom: int) -> str:
    """Mode name from HEARTBEAT.custom_mode; unknown ones as "MODE(main/sub)"."""
    main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
    name = _BY_MAIN_SUB.get((main, sub))
    if name is None and main != 4:  # sub modes only matter for AUTO (main 4), e.g. POSCTL.ORBIT
        name = _BY_MAIN_SUB.get((main, 0))
    return name or f"MODE({main}/{sub})"


def result_name(result: int | None) -> str:
    """MAV_RESULT as a name: 1 -> "TEMPORARILY_REJECTED"."""
    if result is None:
        return "NO_ACK"
    e = mavlink2.enums["MAV_RESULT"].get(result)
    return e.name.removeprefix("MAV_RESULT_") if e else f"RESULT_{result}"


def command_name(command: int) -> str:
    e = mavlink2.enums["MAV_CMD"].get(command)
    return e.name.removeprefix("MAV_CMD_") if e else f"CMD_{command}"


def landed_name(state: int) -> str:
    e = mavlink2.enums["MAV_LANDED_STATE"].get(state)
    return e.name.removeprefix("MAV_LANDED_STATE_") if e else f"LANDED_{state}"


# ----- PX4 parameter encoding: INT32 travels bytewise in the float field -----
_INT_TYPES = {mavlink2.MAV_PARAM_TYPE_UINT8: "<B", mavlink2.MAV_PARAM_TYPE_INT8: "<b",
              mavlink2.MAV_PARAM_TYPE_UINT16: "<H", mavlink2.MAV_PARAM_TYPE_INT16: "<h",
              mavlink2.MAV_PARAM_TYPE_UINT32: "<I", mavlink2.MAV_PARAM_TYPE_INT32: "<i"}


def encode_param(value: float | int, int_type: bool) -> tuple[float, int]:
    """(param_value float, param_type) as PX4 wants it."""
    if int_type:
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(f"integer parameter value must be whole, got {value}")
        v = int(value)
        if not -2**31 <= v < 2**31:
            raise ValueError(f"INT32 parameter value out of range: {v}")
        return struct.unpack("<f", struct.pack("<i", v))[0], mavlink2.MAV_PARAM_TYPE_INT32
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"REAL32 parameter value must be finite, got {value}")
    return v, mavlink2.MAV_PARAM_TYPE_REAL32


def decode_param(value: float, param_type: int) -> float | int:
    fmt = _INT_TYPES.get(param_type)
    if fmt is None:
        return float(value)
    raw = struct.pack("<f", value)
    return struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0]


@dataclass
class VehicleState:
    """What the vehicle last told us. Times are receive times on ``offboard.core.clock`` (UNIX s that never step)."""

    sysid: int
    mode: str | None = None
    custom_mode: int = 0
    base_mode: int = 0
    armed: bool = False
    system_status: int = 0
    heartbeat_time: float = float("nan")
    heartbeats: int = 0
    rx_time: float = float("nan")  # last message of any kind from the autopilot
    position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # LOCAL_NED, m
    velocity: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # LOCAL_NED, m/s
    position_time: float = float("nan")
    attitude: np.ndarray = field(default_factory=lambda: np.array([np.nan] * 4))  # w, x, y, z
    attitude_time: float = float("nan")
    bad_attitudes: int = 0  # non-finite or degenerate attitudes refused
    attitude_history: AttitudeHistory = field(default_factory=lambda: AttitudeHistory(maxlen=512, tolerance_s=0.1))
    global_position: tuple | None = None  # (lat deg, lon deg, alt m AMSL, relative alt m)
    global_velocity: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # NED m/s
    global_time: float = float("nan")
    landed_state: int = 0  # MAV_LANDED_STATE
    home: tuple | None = None  # (lat deg, lon deg, alt m, x, y, z local NED)
    statustext: deque = field(default_factory=lambda: deque(maxlen=20))  # (time, severity, text)
    quaternion_time: float = field(default=float("nan"), repr=False)

    @property
    def landed(self) -> str:
        return landed_name(self.landed_state)

    @property
    def altitude(self) -> float:
        """Height above the local origin, m (−z of LOCAL_POSITION_NED)."""
        return -float(self.position[2])

    def heartbeat_age(self, now: float | None = None) -> float:
        return (clock.now() if now is None else now) - self.heartbeat_time

    def link_age(self, now: float | None = None) -> float:
        """Seconds since the autopilot last sent anything (link receive health). Not the HEARTBEAT
        alone: a lockstep SITL slowed by a loaded machine sends its 1 Hz HEARTBEAT in *its* time,
        seconds apart in wall time, while its telemetry streams keep coming."""
        last = self.rx_time if self.rx_time == self.rx_time else self.heartbeat_time
        return (clock.now() if now is None else now) - last

    def update(self, msg) -> None:
        name = msg.get_type()
        t = rx_time(msg)
        if t == t and not self.rx_time >= t:  # NaN-safe max
            self.rx_time = t
        if name == "HEARTBEAT":
            self.custom_mode, self.base_mode = msg.custom_mode, msg.base_mode
            self.mode = mode_name(msg.custom_mode)
            self.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            self.system_status = msg.system_status
            self.heartbeat_time = t
            self.heartbeats += 1
        elif name == "LOCAL_POSITION_NED":
            self.position = np.array([msg.x, msg.y, msg.z])
            self.velocity = np.array([msg.vx, msg.vy, msg.vz])
            self.position_time = t
        elif name == "ATTITUDE_QUATERNION" or (name == "ATTITUDE" and not t - self.quaternion_time < QUATERNION_FRESH_S):
            # ATTITUDE only when no ATTITUDE_QUATERNION is coming (PX4 sends both)
            q = attitude_of(name, msg)
            if q is None:  # non-finite or degenerate: never enters the attitude history
                self.bad_attitudes += 1
            else:
                self.attitude, self.attitude_time = q, t
                if name == "ATTITUDE_QUATERNION":
                    self.quaternion_time = t
                self.attitude_history.add(t, q)
        elif name == "GLOBAL_POSITION_INT":
            self.global_position = (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, msg.relative_alt * 1e-3)
            self.global_velocity = np.array([msg.vx, msg.vy, msg.vz]) * 0.01
            self.global_time = t
        elif name == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif name == "HOME_POSITION":
            self.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3, msg.x, msg.y, msg.z)
        elif name == "STATUSTEXT":
            self.statustext.append((t, msg.severity, msg.text))


class SysidMismatch(RuntimeError):
    """The autopilot on this link is not the vehicle we were told to fly."""


class CommandTimeout(TimeoutError):
    pass


class ParamError(RuntimeError):
    pass


# What the daemon reads from the autopilot (VehicleState.update, the ACK and PARAM waiters): the
# link decodes only these (``MavlinkVehicle.decode_only_used``), the rest is counted and skipped.
USED_MESSAGES = (mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_PARAM_VALUE,
                 mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                 mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_COMMAND_ACK,
                 mavlink2.MAVLINK_MSG_ID_HOME_POSITION, mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                 mavlink2.MAVLINK_MSG_ID_STATUSTEXT)
# ATTITUDE is used only when no ATTITUDE_QUATERNION came for this long (PX4 sends both: on its
# onboard link ATTITUDE at ~100 Hz, the quaternion at ~50 Hz); meanwhile it is not even decoded.
QUATERNION_FRESH_S = 0.5
_USED_WITHOUT_ATTITUDE = tuple(m for m in USED_MESSAGES if m != mavlink2.MAVLINK_MSG_ID_ATTITUDE)
# Streams the daemon turns off on its link (Hz; <= 0 off): the ones it never reads. The streams it
# reads keep the autopilot's rates (re-requesting ATTITUDE_QUATERNION and LOCAL_POSITION_NED at 30 Hz
# and ATTITUDE off went with worse cube convergence in 2 of 2 flight tests: not understood yet).
# ATTITUDE goes off only when ATTITUDE_QUATERNION is requested and accepted.
STREAM_RATES = {mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 0.0, mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.0}



class MavlinkVehicle:
    """One PX4 vehicle (``target_system``) reached over ``link`` with pymavlink.

    The ``Vehicle`` interface (offboard/mavlink/vehicle.py): ``open``/``connect``/``aclose``,
    ``run`` (our HEARTBEAT), ``status_texts``, ``enter_offboard``, ``set_mode``/``land``,
    ``sender``, ``send_setpoint``; every setpoint kind is supported."""

    backend = "pymavlink"
    supports_position_setpoints = True  # PX4's position loop: leaders hold p_ref with pos_vel
    streams_hold_on_stop = True  # the stop action streams a hold until HOLD/LAND is confirmed

    def __init__(self, link: MavlinkLink, target_system: int, target_component: int = 1) -> None:
        self.link = link
        self.target_system = target_system
        self.target_component = target_component
        self.state = VehicleState(sysid=target_system)
        self.last_error: str = ""  # the last refusal, in words, for logs and HandshakeError
        self._ack_waiters: dict[int, list[asyncio.Future]] = {}
        self._param_waiters: dict[str, list[asyncio.Future]] = {}
        self._hb_waiters: list[asyncio.Future] = []
        self.last_heartbeat = None  # the autopilot's last HEARTBEAT message
        self.other_autopilots: set[int] = set()  # autopilot sysids heard on this link that are not ours
        self._t0 = time.monotonic()
        self._owns_link = False
        self._decoding = None  # decode_only_used: the ids the link decodes now (ATTITUDE dropped while quaternions flow)
        self.signing = None  # signing.LinkSigning when this vehicle's link signs
        self.url = str(link.endpoint)
        link.follow(target_system, target_component)  # the stream goes only where this autopilot speaks from
        link.add_listener(self._on_message)

    @classmethod
    async def open(cls, url: str, target_system: int, source_system: int = 1,
                   source_component: int = 191, signing=None) -> MavlinkVehicle:
        """Open a link of its own (OSError if the port is taken); ``aclose`` closes it.
        ``signing`` (a ``signing.LinkSigning``): sign everything, accept only signed frames."""
        link = await MavlinkLink.open(url, source_system, source_component)
        if signing is not None:
            signing.apply(link.mav)
        v = cls(link, target_system)
        v._owns_link, v.url, v.signing = True, str(url), signing
        return v

    @property
    def description(self) -> str:
        text = f"waiting for HEARTBEAT of sysid {self.target_system} on {self.url}"
        if self.signing is not None:
            r = rejections(self.link.mav.signing)
            if r["unsigned"]:  # e.g. a PX4 without signing (docs/mavlink.md, Signing): it never signs
                text += (f" (signing on: {r['unsigned']} unsigned frames rejected; does the autopilot have the "
                         f"key and sign?)")
        return text

    async def connect(self, timeout: float = 5.0):
        """The autopilot's HEARTBEAT (TimeoutError if none within ``timeout``)."""
        return await self.wait_heartbeat(timeout)

    def close(self) -> None:
        """Stop tracking this vehicle (a link given to the constructor stays open)."""
        self.link.remove_listener(self._on_message)
        self.link.remove_listener(self._on_skipped)

    async def aclose(self) -> None:
        self.close()
        if self.signing is not None:
            self.signing.save(self.link.mav)
            log.info("sysid %d: %s", self.target_system, describe_signing(self.link.mav))
        if self._owns_link:
            await self.link.close()

    @property
    def attitude(self) -> AttitudeHistory:
        return self.state.attitude_history

    def run(self):
        """Background work to run in the owner's TaskGroup: our HEARTBEAT at 1 Hz (and, when
        signing, the signing timestamp saved every few seconds)."""
        if self.signing is None:
            return send_heartbeats(self.link, 1.0)
        return self._run_signed()

    async def _run_signed(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(send_heartbeats(self.link, 1.0))
            tg.create_task(self.signing.keep_saved(self.link.mav))
            tg.create_task(self._report_rejections())

    async def _report_rejections(self, period: float = 1.0) -> None:
        """Log each rejection reason the first time it occurs (then only in the close summary)."""
        seen: set[str] = set()
        while not self.link.closed:
            await asyncio.sleep(period)
            for reason, n in rejections(self.link.mav.signing).items():
                if n and reason not in seen:
                    seen.add(reason)
                    log.warning("sysid %d: MAVLink frame rejected by signing: %s (counted; further ones "
                                "not logged)", self.target_system, reason)

    async def status_texts(self):
        """``async for text in vehicle.status_texts()``: the autopilot's STATUSTEXT, until closed."""
        async for msg in self.link.messages(["STATUSTEXT"]):
            if msg.get_srcSystem() == self.target_system:
                yield msg.text

    async def enter_offboard(self, setpoint_fn, **kw) -> dict:
        """OFFBOARD, armed, climbed (handshake.enter_offboard)."""
        from .handshake import enter_offboard

        return await enter_offboard(self, setpoint_fn, **kw)

    def sender(self, stall_timeout: float):
        from .setpoints import SetpointSender

        return SetpointSender(self, stall_timeout=stall_timeout)

    def send_setpoint(self, sp) -> None:
        """Encode and send one setpoint now (SetpointError if it must not be sent)."""
        from .setpoints import send_setpoint

        send_setpoint(self, sp)

    def batch_receive(self, on: bool) -> bool:
        """The link wakes the event loop no more for each telemetry datagram; ``drain`` reads
        them (stamped with their kernel arrival). The flight loop drains before each tick and each
        bearing frame: about 40 wake-ups a second fewer."""
        return self.link.batch_receive(on)

    def drain(self) -> None:
        self.link.drain()

    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    # ----- receive side -----
    def decode_only_used(self) -> None:
        """Let the link parse only USED_MESSAGES; skipped frames from the autopilot's address
        still count as "heard from" (``state.link_age``)."""
        self._decode(USED_MESSAGES)
        self.link.add_skip_listener(self._on_skipped)

    def _decode(self, ids: tuple) -> None:
        self._decoding = ids
        self.link.decode_only(ids)

    def _on_skipped(self, sysid: int, now: float) -> None:
        if sysid == self.target_system:
            if not self.state.rx_time >= now:
                self.state.rx_time = now
            if self._decoding is _USED_WITHOUT_ATTITUDE and not now - self.state.quaternion_time < QUATERNION_FRESH_S:
                self._decode(USED_MESSAGES)  # the quaternions stopped: ATTITUDE is the attitude again

    async def request_streams(self, rates: dict[int, float] | None = None, timeout: float = 0.5,
                              retries: int = 1) -> dict[int, str]:
        """Ask for only the streams the daemon needs (STREAM_RATES) with SET_MESSAGE_INTERVAL;
        a NAK or no answer is logged and flying carries on. Returns {msg_id: result name}."""
        rates = STREAM_RATES if rates is None else rates
        got: dict[int, str] = {}
        for msg_id, hz in rates.items():
            try:
                got[msg_id] = result_name(await self.request_message_interval(msg_id, hz, timeout=timeout, retries=retries))
            except CommandTimeout:
                got[msg_id] = "NO_ACK"
        if got.get(mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION) == "ACCEPTED":
            a = mavlink2.MAVLINK_MSG_ID_ATTITUDE
            try:
                got[a] = result_name(await self.request_message_interval(a, 0.0, timeout=timeout, retries=retries))
            except CommandTimeout:
                got[a] = "NO_ACK"
        refused = {mavlink2.mavlink_map[m].msgname if m in mavlink2.mavlink_map else m: r
                   for m, r in got.items() if r != "ACCEPTED"}
        if refused:
            log.info("sysid %d: stream requests not taken (flying on the defaults): %s", self.target_system, refused)
        return got

    def _on_message(self, msg) -> None:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        name = msg.get_type()
        if src != self.target_system:
            if comp == self.target_component and is_autopilot_heartbeat(msg):
                self.other_autopilots.add(src)  # another vehicle on this link (shared port, or misconfigured)
            return
        if name == "HEARTBEAT" and comp != self.target_component:
            return  # modes only from the autopilot component (as MAVSDK does)
        self.state.update(msg)
        if name == "ATTITUDE_QUATERNION" and self._decoding is USED_MESSAGES:
            self._decode(_USED_WITHOUT_ATTITUDE)
        elif name == "HEARTBEAT":
            self.last_heartbeat = msg
            for f in self._hb_waiters:
                if not f.done():
                    f.set_result(msg)
        elif name == "COMMAND_ACK":
            for f in self._ack_waiters.get(msg.command, []):
                if not f.done():
                    f.set_result(msg)
        elif name == "PARAM_VALUE":
            for f in self._param_waiters.get(msg.param_id, []):
                if not f.done():
                    f.set_result(msg)

    async def _wait(self, table: dict | list, key, timeout: float):
        fut = asyncio.get_running_loop().create_future()
        lst = table if isinstance(table, list) else table.setdefault(key, [])
        lst.append(fut)
        try:
            return await asyncio.wait_for(fut, timeout)
        finally:
            lst.remove(fut)

    async def wait_heartbeat(self, timeout: float = 5.0, fresh_s: float = 1.5):
        """Wait for the autopilot's HEARTBEAT. If only other sysids spoke on this link within
        ``timeout``: SysidMismatch naming expected and got; if nobody did: TimeoutError.
        (Other vehicles may share the port, so a foreign HEARTBEAT alone is not yet an error.)
        A HEARTBEAT received less than ``fresh_s`` ago counts: it returns at once."""
        if self.last_heartbeat is not None and self.state.heartbeat_age() < fresh_s:
            return self.last_heartbeat
        try:
            return await self._wait(self._hb_waiters, None, timeout)
        except TimeoutError:
            others = self.other_autopilots | (set(self.link.autopilots) - {self.target_system})
            if others:
                got = ", ".join(map(str, sorted(others)))
                raise SysidMismatch(f"link {self.link.endpoint}: expected autopilot sysid {self.target_system}, "
                                    f"got HEARTBEAT from sysid {got}") from None
            raise TimeoutError(f"link {self.link.endpoint}: no HEARTBEAT from sysid {self.target_system} "
                               f"within {timeout:.1f} s") from None

    async def wait_until(self, predicate, timeout: float) -> bool:
        """True as soon as ``predicate(state)`` holds after a HEARTBEAT, False after ``timeout``."""
        deadline = time.monotonic() + timeout
        while not predicate(self.state):
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                await self._wait(self._hb_waiters, None, left)
            except TimeoutError:
                pass
        return True

    # ----- commands -----
    def send(self, msg) -> None:
        self.link.send(msg)

    async def command_long(self, command: int, *params: float, timeout: float = 1.0, retries: int = 3,
                           backoff: float = 1.5) -> int:
        """Send COMMAND_LONG, return the final COMMAND_ACK result (IN_PROGRESS is waited out).
        Retries (confirmation 0, 1, ...) with timeouts growing by ``backoff``; CommandTimeout if
        nothing comes back."""
        if len(params) > 7:
            raise ValueError(f"{command_name(command)}: at most 7 params, got {len(params)}")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        wait = timeout
        for attempt in range(retries + 1):
            self.send(self.link.mav.command_long_encode(self.target_system, self.target_component, command,
                                                        min(attempt, 255), *p))
            deadline = time.monotonic() + wait
            try:
                while True:
                    ack = await self._wait(self._ack_waiters, command, max(deadline - time.monotonic(), 0))
                    if ack.result != mavlink2.MAV_RESULT_IN_PROGRESS:
                        return ack.result
                    deadline = time.monotonic() + timeout  # progress: give it another timeout
            except TimeoutError:
                wait *= backoff
        raise CommandTimeout(f"sysid {self.target_system}: no COMMAND_ACK for {command_name(command)} "
                             f"after {retries + 1} attempts")

    async def _command_ok(self, what: str, command: int, *params: float, timeout: float = 1.0,
                          retries: int = 3) -> bool:
        try:
            res = await self.command_long(command, *params, timeout=timeout, retries=retries)
        except CommandTimeout as e:
            self.last_error = str(e)
            return False
        if res != mavlink2.MAV_RESULT_ACCEPTED:
            self.last_error = f"sysid {self.target_system}: {what} refused: {result_name(res)}"
            return False
        return True

    async def set_mode(self, name: str, confirm_timeout: float = 3.0, timeout: float = 1.0) -> bool:
        """Request a PX4 mode and return True once HEARTBEAT shows it (never trusts the ACK alone)."""
        if name not in SETTABLE_MODES:
            raise ValueError(f"set_mode: {name!r} is not one of {', '.join(SETTABLE_MODES)}")
        if self.state.mode == name and self.state.heartbeat_age() < 2.5:
            return True
        main, sub = MODES[name]
        if not await self._command_ok(f"DO_SET_MODE {name}", mavlink2.MAV_CMD_DO_SET_MODE,
                                      mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, timeout=timeout):
            return False
        if await self.wait_until(lambda s: s.mode == name, confirm_timeout):
            return True
        hint = " no setpoint stream?" if name == "OFFBOARD" else ""
        self.last_error = (f"sysid {self.target_system}: mode {name} not entered although ACKed "
                           f"(still {self.state.mode} after {confirm_timeout:.1f} s):{hint}")
        return False

    async def _arm_disarm(self, arm: bool, force: bool, confirm_timeout: float, timeout: float) -> bool:
        what = "ARM" if arm else "DISARM"
        if self.state.armed == arm and self.state.heartbeat_age() < 2.5:
            return True
        if not await self._command_ok(what, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0,
                                      21196.0 if force else 0.0, timeout=timeout):
            return False
        if await self.wait_until(lambda s: s.armed == arm, confirm_timeout):
            return True
        self.last_error = f"sysid {self.target_system}: {what} ACKed but HEARTBEAT still says armed={not arm}"
        return False

    async def arm(self, force: bool = False, confirm_timeout: float = 2.0, timeout: float = 1.0) -> bool:
        return await self._arm_disarm(True, force, confirm_timeout, timeout)

    async def disarm(self, force: bool = False, confirm_timeout: float = 2.0, timeout: float = 1.0) -> bool:
        return await self._arm_disarm(False, force, confirm_timeout, timeout)

    async def land(self, confirm_timeout: float = 3.0, timeout: float = 1.0) -> bool:
        """MAV_CMD_NAV_LAND here (accepted in OFFBOARD): True once HEARTBEAT shows LAND."""
        if not await self._command_ok("NAV_LAND", mavlink2.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan,
                                      math.nan, math.nan, math.nan, timeout=timeout):
            return False
        return await self.wait_until(lambda s: s.mode == "LAND" or not s.armed, confirm_timeout)

    async def request_message_interval(self, msg_id: int, hz: float, timeout: float = 1.0, retries: int = 3) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL; hz <= 0 stops the stream. Returns the ACK result."""
        interval = -1.0 if hz <= 0 else 1e6 / hz
        return await self.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval, timeout=timeout,
                                       retries=retries)

    # ----- parameters -----
    @staticmethod
    def _param_id(name: str) -> bytes:
        b = name.encode("ascii")
        if not 0 < len(b) <= 16:
            raise ValueError(f"parameter name {name!r} must be 1..16 ASCII characters")
        return b

    async def get_param(self, name: str, timeout: float = 1.0, retries: int = 3) -> float | int:
        pid = self._param_id(name)
        for _ in range(retries + 1):
            self.send(self.link.mav.param_request_read_encode(self.target_system, self.target_component, pid, -1))
            try:
                msg = await self._wait(self._param_waiters, name, timeout)
                return decode_param(msg.param_value, msg.param_type)
            except TimeoutError:
                continue
        raise ParamError(f"sysid {self.target_system}: no PARAM_VALUE for {name} after {retries + 1} requests")

    async def set_param(self, name: str, value: float | int, int_type: bool = False, timeout: float = 1.0,
                        retries: int = 3) -> float | int:
        """PARAM_SET and wait for the echo; returns the value the vehicle now holds.
        ParamError if it echoes another value twice in a row (refused; one mismatch may be a late
        reply to an earlier request) or never answers."""
        pid = self._param_id(name)
        wire, ptype = encode_param(value, int_type)
        want = decode_param(wire, ptype) if int_type else struct.unpack("<f", struct.pack("<f", wire))[0]
        mismatches, got = 0, None
        for _ in range(retries + 1):
            self.send(self.link.mav.param_set_encode(self.target_system, self.target_component, pid, wire, ptype))
            try:
                msg = await self._wait(self._param_waiters, name, timeout)
            except TimeoutError:
                continue
            got = decode_param(msg.param_value, msg.param_type)
            if got == want:
                return got
            mismatches += 1
            if mismatches >= 2:
                break
        if got is not None:
            raise ParamError(f"sysid {self.target_system}: {name} = {want} not taken, vehicle holds {got}")
        raise ParamError(f"sysid {self.target_system}: no PARAM_VALUE echo for {name} after {retries + 1} sets")
