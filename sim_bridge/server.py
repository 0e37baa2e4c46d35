"""The simulator process: N PX4-like vehicles behind real MAVLink 2 UDP links, one asyncio loop.

Per vehicle k two links, as PX4 SITL: offboard (binds PortPlan.vehicle_offboard(k), sends to
client_offboard(k)) and GCS (binds vehicle_gcs(k), sends to gcs()); and, as PX4 SIH, the display
link (TruthLink): HIL_STATE_QUATERNION of the truth at 25 Hz to truth(k), unasked. Each link answers the peer that
last sent it a valid MAVLink frame, and falls back to the default remote after ``peer_timeout_s``
of silence (PX4 locks onto its first sender for ever; this simulator recovers).

One task runs the fixed-step physics (Fleet.step) on the simulator clock; telemetry, failsafe
timers, the setpoint delay line and the camera run from the same clock. Datagrams are handled in
the protocol callbacks; no threads, no polling.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import asyncio
import dataclasses
import logging
import math
import socket
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from offboard.core.rotation import to_dcm
from offboard.core.ports import PortPlan
from sim_bridge import telemetry as tm
from sim_bridge.params import ParamTable
from sim_bridge.commander import (
    ACCEPTED,
    DENIED,
    FAILED,
    Commander,
    Setpoint,
    decode_setpoint,
)
from sim_bridge.framing import decode_set_position_target_local_ned

log = logging.getLogger("sim_bridge.server")

AUTOPILOT_COMPONENT = 1
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MAV_CMD_GET_HOME_POSITION = 410
OFFBOARD_LINK, GCS_LINK = 0, 1
MAX_DATAGRAM = 1400  # bytes of MAVLink frames batched into one telemetry datagram (below a 1500 MTU)

# physics limit fields driven by PX4 parameters (name in VehicleLimits, scale from the param's unit)
PARAM_TO_LIMIT = {
    "MPC_XY_VEL_MAX": "mpc_xy_vel_max",
    "MPC_Z_VEL_MAX_UP": "mpc_z_vel_max_up",
    "MPC_Z_VEL_MAX_DN": "mpc_z_vel_max_dn",
    "MPC_ACC_HOR_MAX": "mpc_acc_hor_max",
    "MPC_ACC_UP_MAX": "mpc_acc_up_max",
    "MPC_ACC_DOWN_MAX": "mpc_acc_down_max",
    "MPC_TILTMAX_AIR": "mpc_tiltmax_air_deg",
    "MPC_LAND_SPEED": "land_speed",
}


@dataclass(frozen=True)
class CustomPortPlan(PortPlan):
    """A PortPlan with its own bases, for fleets so large that PX4's 14540+k / 14580+k ranges
    overlap (k >= 40), e.g. the capacity benchmark. ``offset`` is added to every base."""

    vehicle_base: int = 20000
    client_base: int = 24000
    gcs_vehicle_base: int = 28000
    gcs_port: int = 32000
    camera_base: int = 36000
    truth_base: int = 40000

    def vehicle_offboard(self, k: int) -> int:
        return self.vehicle_base + self.offset + k

    def client_offboard(self, k: int) -> int:
        return self.client_base + self.offset + k

    def vehicle_gcs(self, k: int) -> int:
        return self.gcs_vehicle_base + self.offset + k

    def gcs(self) -> int:
        return self.gcs_port + self.offset

    def camera(self, k: int) -> int:
        return self.camera_base + self.offset + k

    def truth(self, k: int) -> int:
        return self.truth_base + self.offset + k


class Link(asyncio.DatagramProtocol):
    """One MAVLink UDP link of one vehicle: a transmit codec (sysid k+1, compid 1), a receive
    parser reset per datagram (a datagram is a unit: a truncated frame never merges into the next),
    and the peer-following remote address."""

    def __init__(self, bridge: SimBridge, k: int, kind: int, default_remote: tuple[str, int]):
        self.bridge = bridge
        self.k = k
        self.kind = kind
        self.default_remote = default_remote
        self.peer: tuple[str, int] | None = None
        self.peer_seen = -math.inf
        self.transport: asyncio.DatagramTransport | None = None
        self.mav = mavlink2.MAVLink(self, srcSystem=k + 1, srcComponent=AUTOPILOT_COMPONENT)
        self.parser = mavlink2.MAVLink(None, srcSystem=k + 1, srcComponent=AUTOPILOT_COMPONENT)
        self.parser.robust_parsing = True
        self.counters: Counter = bridge.counters[k]
        self.batch: bytearray | None = None  # collecting frames for one datagram when not None

    # -- asyncio protocol ------------------------------------------------------------------------
    def connection_made(self, transport) -> None:
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:  # bursts from many clients must not overflow the default ~200 kB
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            except OSError:
                pass

    def datagram_received(self, data: bytes, addr) -> None:
        self.counters["datagrams"] += 1
        if data[:1] == b"\xfd":
            fast = decode_set_position_target_local_ned(data)
            if fast is not None:  # the hot path: one valid setpoint frame, decoded without pymavlink
                f = fast[2]
                self.counters["frames"] += 1
                self.peer = (addr[0], addr[1])
                self.peer_seen = time.monotonic()
                try:
                    self.bridge._handle_setpoint(self, f[13], f[14], f[15], f[12], f[1], f[2], f[3], f[4], f[5],
                                                 f[6], f[7], f[8], f[9], f[10], f[11])
                except Exception:
                    self.counters["handler_errors"] += 1
                    log.exception("vehicle %d: error handling SET_POSITION_TARGET_LOCAL_NED", self.k + 1)
                return
        p = self.parser
        try:
            if len(data) > 11 and data[0] == 0xFD and len(data) == data[1] + 12 + (13 if data[2] & 1 else 0):
                # the common case, one whole MAVLink 2 frame: decode it without the byte-wise parser
                try:
                    msgs = [p.decode(bytearray(data))]
                except mavlink2.MAVError:
                    self.counters["bad_frames"] += 1
                    return
                leftover = 0
            else:
                p.buf = bytearray()
                p.buf_index = 0
                p.expected_length = mavlink2.HEADER_LEN_V1 + 2
                msgs = p.parse_buffer(data) or []
                leftover = p.buf_len()
        except Exception as exc:  # never let a datagram take the server down
            self.counters["malformed"] += 1
            log.debug("vehicle %d: unparsable datagram from %s: %s", self.k + 1, addr, exc)
            return
        if leftover:
            self.counters["truncated"] += 1
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.counters["bad_frames"] += 1
                continue
            self.counters["frames"] += 1
            self.peer = (addr[0], addr[1])
            self.peer_seen = time.monotonic()
            try:
                self.bridge._handle(self, m)
            except Exception:
                self.counters["handler_errors"] += 1
                log.exception("vehicle %d: error handling %s", self.k + 1, m.get_type())

    def error_received(self, exc) -> None:  # e.g. ICMP port unreachable from a closed client
        self.counters["send_errors"] += 1

    # -- file-like for the transmit codec --------------------------------------------------------
    def remote(self) -> tuple[str, int]:
        if self.peer is not None and time.monotonic() - self.peer_seen < self.bridge.peer_timeout_s:
            return self.peer
        return self.default_remote

    def write(self, buf: bytes) -> None:
        self.counters["sent"] += 1
        if self.batch is not None:
            if len(self.batch) + len(buf) > MAX_DATAGRAM:
                self.flush()
            self.batch += buf
        elif self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(buf, self.remote())

    def send_frames(self, frames: list[bytes]) -> None:
        """Frames already encoded with this link's next sequence numbers: advance the codec's
        sequence and send them batched exactly as ``write`` + ``flush`` would."""
        mav = self.mav
        n = len(frames)
        mav.seq = (mav.seq + n) % 256
        mav.total_packets_sent += n
        mav.total_bytes_sent += sum(map(len, frames))
        self.counters["sent"] += n
        parts: list[bytes] = []
        size = 0
        for f in frames:
            if size + len(f) > MAX_DATAGRAM and parts:
                self._send_datagram(b"".join(parts))
                parts, size = [], 0
            parts.append(f)
            size += len(f)
        if parts:
            self._send_datagram(b"".join(parts))

    def _send_datagram(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, self.remote())
            self.counters["datagrams_sent"] += 1

    def flush(self) -> None:
        """Send the frames collected since the last flush as one datagram (PX4 batches frames too)."""
        if self.batch and self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(bytes(self.batch), self.remote())
            self.counters["datagrams_sent"] += 1
        if self.batch is not None:
            self.batch.clear()


class TruthLink:
    """PX4 SIH's display link: every vehicle sends HIL_STATE_QUATERNION of its truth (physics state)
    at ``rate_hz`` sim time, unasked, from a UDP socket of its own connected to ``ports[k]``, header
    sysid k+1 compid 1, time_usec 0 (as SIH). Plain non-blocking sockets, never read: a refused send
    (ICMP port unreachable from a previous one) or a full buffer is counted in
    ``counters[k]["truth_send_errors"]``, never raised or logged."""

    def __init__(self, host: str, ports: list[int], rate_hz: float = 25.0):
        self.n = len(ports)
        self.interval = 1.0 / rate_hz
        self.next_t = 0.0
        self.seq = np.zeros(self.n, dtype=np.int64)
        self.ks = np.arange(self.n)
        self.sent = 0  # frames handed to the kernel, all vehicles
        self.socks: list[socket.socket] = []
        try:
            for port in ports:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self.socks.append(s)
                s.setblocking(False)
                s.bind((host, 0))
                s.connect((host, port))
        except (OSError, OverflowError) as exc:
            self.close()
            raise OSError(f"sim_bridge: truth link to {host}:{port}: {exc}") from None

    def send(self, t: float, snap: tm.Snapshot, counters: list[Counter]) -> None:
        self.next_t += self.interval
        if self.next_t <= t:  # fell behind: no burst
            self.next_t = t + self.interval
        enc = tm.ENCODERS[tm.HIL_STATE_QUATERNION]
        rec = tm.fill(tm.HIL_STATE_QUATERNION, enc.payloads(self.n), snap, self.ks, None, None)
        rec["time_usec"] = 0
        frames = enc.frames(rec, self.seq, self.ks + 1, AUTOPILOT_COMPONENT)
        self.seq = (self.seq + 1) & 0xFF
        ok = 0
        for k, (sock, f) in enumerate(zip(self.socks, frames)):
            try:
                sock.send(f)
                ok += 1
            except OSError:
                counters[k]["truth_send_errors"] += 1
        self.sent += ok

    def close(self) -> None:
        for s in self.socks:
            s.close()
        self.socks = []


class Parts:
    """The numeric parts built from a WorldConfig: Fleet (with the EstimateModel attached),
    DelayLine, Camera, and per-vehicle homes (physics NED and lat/lon/alt)."""

    def __init__(self, world, formation, n: int, *, estimate_error: bool, delay: bool, camera: bool, seed: int):
        from sim_bridge.estimator import DelayParams, EstimateParams
        if world.n != n:
            raise ValueError(f"{world.source}: world has {world.n} vehicles, formation {n}")
        if not estimate_error:
            world = dataclasses.replace(world, estimate=EstimateParams.off())
        if not delay:
            world = dataclasses.replace(world, delay=DelayParams.off())
        self.world = world
        rng = world.rng() if world.seed is not None else np.random.default_rng(seed)
        self.fleet, self.estimator = world.make_fleet(np.random.default_rng(rng.integers(2**63)))
        self.delay = world.make_delay_line()
        self.airborne = world.airborne_mask
        self.home_ned = world.home_ned
        self.home_lla = np.column_stack(world.home_geodetic())
        self.epoch0 = time.time()
        self.camera = None
        if camera and world.camera.enabled:
            self.camera = world.make_camera(formation, np.random.default_rng(rng.integers(2**63)))

    def set_limits(self, **fields) -> None:
        self.fleet.limits = dataclasses.replace(self.fleet.limits, **fields)
        self.fleet._set_gains()

    def camera_due(self, t: float, t_wall: float) -> list[tuple[int, bytes]]:
        cam = self.camera
        if cam is None:
            return []
        if cam._next_t is None or t_wall >= cam._next_t - 1e-9:  # rate-gated inside; skip the attitude otherwise
            q, _ = self.fleet.attitude()
            cam.capture(t_wall, self.fleet.pos, q)
        return cam.due(t_wall)

    def close(self) -> None:
        pass


class SimBridge:
    """N PX4-like vehicles. ``async with SimBridge(formation, world, port_plan) as sim: ...``

    ``world`` is a sim_bridge.world.WorldConfig (None: WorldConfig.default(formation, n)).
    ``speed`` scales sim time against the wall clock (2.0: twice as fast as real time).
    """

    def __init__(self, formation, world=None, port_plan: PortPlan | None = None, speed: float = 1.0, *,
                 estimate_error: bool = True, delay: bool = True, camera: bool = True,
                 physics_hz: float = 250.0, peer_timeout_s: float = 3.0, host: str = "127.0.0.1",
                 seed: int = 0, truth_link: bool = True):
        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError(f"speed: must be a positive number, got {speed!r}")
        self.formation = formation
        n = formation.n
        if not 1 <= n <= 250:
            raise ValueError(f"{formation.source}: {n} vehicles; MAVLink system ids 1..250 allow at most 250")
        self.n = n
        if world is None:
            from sim_bridge.world import WorldConfig
            world = WorldConfig.default(formation, n)
        self.world = world
        self.port_plan = port_plan or PortPlan()
        self.speed = float(speed)
        self.dt = 1.0 / float(physics_hz)
        # telemetry is scheduled on a ~125 Hz tick (every 2nd step at 250 Hz): one attitude and
        # estimate evaluation serves all messages due in that tick (<= 8 ms timing jitter)
        self._tele_every = max(1, int(round(physics_hz / 125.0)))
        self.peer_timeout_s = float(peer_timeout_s)
        self.host = host
        self.counters: list[Counter] = [Counter() for _ in range(n)]
        self.t = 0.0
        self.steps = 0
        self.max_lag_s = 0.0  # worst lag behind the real-time schedule (s of wall time)
        self.busy_s = 0.0     # wall time spent stepping (physics, timers, telemetry, camera)
        self.stalls = 0       # times the clock fell > 0.2 s sim behind and was re-based
        self._build(estimate_error, delay, camera, seed)
        self.links: list[list[Link]] = []
        self.want_truth_link = bool(truth_link)
        self.truth_link: TruthLink | None = None  # the SIH display link, open while running
        self._task: asyncio.Task | None = None

    # ---- construction --------------------------------------------------------------------------
    def _build(self, estimate_error: bool, delay: bool, camera: bool, seed: int) -> None:
        self.parts = Parts(self.world, self.formation, self.n, estimate_error=estimate_error, delay=delay,
                           camera=camera, seed=seed)
        self.fleet = self.parts.fleet
        self.deadlines = np.full(self.n, math.inf)
        self._pushed_key: list[tuple | None] = [None] * self.n  # raw fields of the last setpoint pushed
        self._handling_key: tuple | None = None
        self.params = [ParamTable({"MAV_SYS_ID": k + 1},
                                  on_change=self._param_changed_cb(k)) for k in range(self.n)]
        self._push_limits_to_params()
        for name, value in getattr(self.world, "params", ()):  # the world's PX4 parameters at start
            if name in PARAM_TO_LIMIT:
                self.parts.set_limits(**{PARAM_TO_LIMIT[name]: value})
            for p in self.params:
                p.set_local(name, value)
        self.vehicles = [Commander(k, self.fleet, self.params[k], self.parts.home_ned[k], self.deadlines,
                                    self._apply_setpoint, airborne=bool(self.parts.airborne[k]), t=0.0,
                                    on_leave_offboard=self._leave_offboard)
                         for k in range(self.n)]
        for k, v in enumerate(self.vehicles):
            v._home_amsl = float(self.parts.home_lla[k, 2])
        self.schedule = tm.StreamSchedule(2 * self.n, [tm.ONBOARD_RATES, tm.GCS_RATES] * self.n,
                                          rng=np.random.default_rng(seed))
        self._att_cache: tuple[int, np.ndarray] | None = None
        # telemetry through sim_bridge.framing's batched encoder; False: pymavlink per message (same bytes)
        self.fast_telemetry = True

    def _push_limits_to_params(self) -> None:
        limits = self.fleet.limits
        for name, field in PARAM_TO_LIMIT.items():
            for p in self.params:
                p.set_local(name, float(getattr(limits, field)))

    def _param_changed_cb(self, k: int):
        def changed(name: str, value: float) -> None:
            if name in PARAM_TO_LIMIT:
                # Fleet has one VehicleLimits for all vehicles: the change applies fleet-wide and
                # every vehicle's table follows, so what a client reads back is what flies.
                self.parts.set_limits(**{PARAM_TO_LIMIT[name]: value})
                for p in self.params:
                    p.set_local(name, value)
            self.vehicles[k]._reschedule(self.t)
        return changed

    # ---- lifecycle -----------------------------------------------------------------------------
    async def __aenter__(self) -> SimBridge:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        pp = self.port_plan
        try:
            for k in range(self.n):
                pair = []
                for kind, local, remote in ((OFFBOARD_LINK, pp.vehicle_offboard(k), pp.client_offboard(k)),
                                            (GCS_LINK, pp.vehicle_gcs(k), pp.gcs())):
                    _, proto = await loop.create_datagram_endpoint(
                        lambda kind=kind, remote=remote, k=k: Link(self, k, kind, (self.host, remote)),
                        local_addr=(self.host, local))
                    pair.append(proto)
                self.links.append(pair)
        except OSError as exc:
            self._close_links()
            raise OSError(f"sim_bridge: cannot bind UDP port: {exc}") from None
        if self.want_truth_link:
            try:
                self.truth_link = TruthLink(self.host, [pp.truth(k) for k in range(self.n)])
            except OSError:
                self._close_links()
                raise
            self.truth_link.next_t = self.t
        self._task = asyncio.create_task(self._physics_loop(), name="sim_bridge physics")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        self._close_links()
        self.parts.close()

    def _close_links(self) -> None:
        if self.truth_link is not None:
            self.truth_link.close()
            self.truth_link = None
        for pair in self.links:
            for ln in pair:
                if ln.transport is not None:
                    ln.transport.close()
        self.links = []

    async def run(self, duration: float | None = None) -> None:
        """Run until cancelled, or for ``duration`` sim seconds."""
        if duration is None:
            await asyncio.Event().wait()
        await self.wait_sim(duration)

    # ---- accessors for tests and tools ---------------------------------------------------------
    def mode(self, k: int) -> str:
        return self.vehicles[k].mode

    def armed(self, k: int) -> bool:
        return self.vehicles[k].armed

    def sysid(self, k: int) -> int:
        return k + 1

    async def wait_sim(self, seconds: float) -> None:
        """Sleep until the simulator clock advanced by ``seconds``."""
        end = self.t + seconds
        while self.t < end:
            if self._task is not None and self._task.done():
                self._task.result()
                raise RuntimeError("physics task ended")
            await asyncio.sleep(min(0.01, max(0.001, (end - self.t) / self.speed)))

    async def wait_for(self, predicate, timeout_sim: float, poll: float = 0.01) -> bool:
        """Wait until ``predicate()`` holds or ``timeout_sim`` sim seconds passed; returns it."""
        end = self.t + timeout_sim
        while not predicate():
            if self.t >= end:
                return bool(predicate())
            await asyncio.sleep(poll)
        return True

    # ---- physics clock -------------------------------------------------------------------------
    async def _physics_loop(self) -> None:
        loop = asyncio.get_running_loop()
        wall0 = loop.time()
        budget = 0.003  # s of stepping per loop iteration before yielding to the datagram handlers
        max_backlog = max(1, int(round(0.2 / self.dt)))  # sim steps
        while True:
            now = loop.time()
            target = int((now - wall0) * self.speed / self.dt)
            self.max_lag_s = max(self.max_lag_s, (target - self.steps - 1) * self.dt / self.speed)
            if target - self.steps > max_backlog:
                # stalled (process descheduled, CPU-bound): let sim time fall behind instead of
                # jumping ahead in one burst, which would look to clients like a setpoint gap
                shift = (target - self.steps - max_backlog) * self.dt / self.speed
                wall0 += shift
                self.parts.epoch0 += shift  # camera stamps follow (else every later frame is stale)
                target = self.steps + max_backlog
                self.stalls += 1
            while self.steps < target:
                self._step()
                if loop.time() - now > budget:
                    break
            self.busy_s += loop.time() - now
            next_wall = wall0 + (self.steps + 1) * self.dt / self.speed
            await asyncio.sleep(max(0.0, next_wall - loop.time()))

    def _step(self) -> None:
        dt = self.dt
        t_next = (self.steps + 1) * dt
        parts = self.parts
        released = parts.delay.due_arrays(t_next)
        if released is not None:
            ks, kinds, rows = released
            vehicles = self.vehicles
            ok = np.array([vehicles[k].mode == "OFFBOARD" for k in ks.tolist()]) & self.fleet.armed[ks]
            if not ok.all():  # released after the vehicle left OFFBOARD: drop, clear its line
                for k in ks[~ok].tolist():
                    self._leave_offboard(k)
                ks, kinds, rows = ks[ok], kinds[ok], rows[ok]
            self.fleet.command_rows(ks, kinds, rows)
        events = self.fleet.step(dt)
        self.steps += 1
        self.t = t_next
        t = t_next
        for k, what in events or ():
            self.vehicles[k].on_physics_event(t, what)
        for k in np.nonzero(self.deadlines <= t)[0].tolist():
            self.vehicles[k].tick(t)
        truth = self.truth_link
        truth_due = truth is not None and t >= truth.next_t - 1e-9
        if self.steps % self._tele_every:
            if truth_due:
                truth.send(t, self.truth_snapshot(), self.counters)
            return
        links, cols = self.schedule.due(t)
        snap = None
        if len(links) and self.links:
            snap = self.snapshot()
            if self.fast_telemetry:
                self._send_telemetry(links, cols, snap)
            else:
                self._send_telemetry_reference(links, cols, snap)
        if truth_due:
            truth.send(t, snap or self.truth_snapshot(), self.counters)
        if self.links:
            for k, datagram in parts.camera_due(t, self.wall_time(t)):
                self.links[k][OFFBOARD_LINK].transport.sendto(datagram, (self.host, self.port_plan.camera(k)))

    def _send_telemetry_reference(self, links: np.ndarray, cols: np.ndarray, snap: tm.Snapshot) -> None:
        """The due streams through pymavlink, one message at a time (``fast_telemetry = False``;
        the fast path's reference)."""
        used = []
        for li, c in zip(links.tolist(), cols.tolist()):
            k, kind = divmod(li, 2)
            ln = self.links[k][kind]
            if ln.batch is None:
                ln.batch = bytearray()
                used.append(ln)
            tm.send(ln.mav, tm.STREAMS[c], k, snap, self.vehicles[k],
                    self.counters[k]["bad_frames"] + self.counters[k]["malformed"])
        for ln in used:
            ln.flush()
            ln.batch = None

    def _send_telemetry(self, links: np.ndarray, cols: np.ndarray, snap: tm.Snapshot) -> None:
        """The due streams (``links`` ascending, ``cols`` ascending per link, as StreamSchedule.due
        gives them): every message type encoded for all its links at once (sim_bridge.framing), the
        same bytes, sequence numbers and datagrams as ``_send_telemetry_reference``."""
        m = len(links)
        starts = np.flatnonzero(np.r_[True, links[1:] != links[:-1]])
        counts = np.diff(np.r_[starts, m])
        run = np.repeat(np.arange(len(starts)), counts)
        used = [self.links[li >> 1][li & 1] for li in links[starts].tolist()]
        seq = np.array([ln.mav.seq for ln in used])[run] + (np.arange(m) - starts[run])
        ks = links >> 1
        frames: list = [None] * m
        for c in np.unique(cols).tolist():
            idx = np.flatnonzero(cols == c)
            kk = ks[idx]
            msg_id = tm.STREAMS[c]
            enc = tm.ENCODERS[msg_id]
            errors = None
            if msg_id == tm.SYS_STATUS:
                cs = self.counters
                errors = np.array([cs[k]["bad_frames"] + cs[k]["malformed"] for k in kk.tolist()])
            rec = tm.fill(msg_id, enc.payloads(len(idx)), snap, kk, self.vehicles, errors)
            for i, f in zip(idx.tolist(), enc.frames(rec, seq[idx], kk + 1, AUTOPILOT_COMPONENT)):
                frames[i] = f
        for ln, s, cnt in zip(used, starts.tolist(), counts.tolist()):
            ln.send_frames(frames[s:s + cnt])

    def wall_time(self, t: float) -> float:
        """UNIX time stamped on camera frames for sim time ``t``: the start time plus sim seconds
        (so frame rates and latencies are in sim time, like every other rate here)."""
        return self.parts.epoch0 + t

    def snapshot(self) -> tm.Snapshot:
        est_pos, est_vel = self.parts.estimator.estimate(self.fleet.pos, self.fleet.vel)
        return tm.Snapshot(self.t, self.fleet, est_pos, est_vel, self.parts.home_ned, self.parts.home_lla)

    def truth_snapshot(self) -> tm.Snapshot:
        """A Snapshot for truth-only messages (no estimate drawn, so the estimate's noise stream
        does not depend on the truth link)."""
        return tm.Snapshot(self.t, self.fleet, None, None, self.parts.home_ned, self.parts.home_lla)

    def body_to_ned(self, k: int) -> np.ndarray:
        if self._att_cache is None or self._att_cache[0] != self.steps:
            q, _ = self.fleet.attitude()
            self._att_cache = (self.steps, to_dcm(np.asarray(q, float)))
        return self._att_cache[1][k]

    def _apply_setpoint(self, k: int, sp: Setpoint) -> None:
        self.parts.delay.push(self.t, k, sp)
        self._pushed_key[k] = self._handling_key

    def _leave_offboard(self, k: int) -> None:
        self.parts.delay.clear(k)
        self._pushed_key[k] = None

    # ---- MAVLink message handling --------------------------------------------------------------
    def _for_me(self, link: Link, target_system: int, target_component: int, broadcast_ok: bool) -> bool:
        ok_sys = target_system == link.k + 1 or (broadcast_ok and target_system == 0)
        if ok_sys and target_component in (0, AUTOPILOT_COMPONENT):
            return True
        link.counters["wrong_target"] += 1
        return False

    def _handle(self, link: Link, m) -> None:
        typ = m.get_type()
        k = link.k
        if typ == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_setpoint(link, m.target_system, m.target_component, m.coordinate_frame, m.type_mask,
                                  m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate)
        elif typ in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_me(link, m.target_system, m.target_component, True):
                return
            if typ == "COMMAND_LONG":
                p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
            else:
                p = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
            self._command(link, m, p)
        elif typ in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if not self._for_me(link, m.target_system, m.target_component, False):
                return
            table = self.params[k]
            if typ == "PARAM_REQUEST_LIST":
                replies = table.request_list()
            elif typ == "PARAM_REQUEST_READ":
                replies = table.request_read(m.param_id, m.param_index)
            else:
                replies = table.set(m.param_id, m.param_value, m.param_type)
            for r in replies:
                link.mav.param_value_send(r.name.encode(), r.wire_value, r.kind, r.count, r.index)
        else:
            link.counters["other_messages"] += 1

    def _handle_setpoint(self, link: Link, target_system: int, target_component: int, frame: int, mask: int,
                         x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate) -> None:
        """SET_POSITION_TARGET_LOCAL_NED's fields (from pymavlink or the fast decoder)."""
        if not self._for_me(link, target_system, target_component, False):
            return
        k = link.k
        v = self.vehicles[k]
        key = None
        if frame == 1:
            key = (mask, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate)
            if key == self._pushed_key[k] and v.mode == "OFFBOARD" and v.armed:
                # the same setpoint again (MAVSDK re-sends every 50 ms): proof of life only,
                # the delay line already holds it
                link.counters["setpoints"] += 1
                v.on_setpoint(self.t, v.last_setpoint, apply=False)
                return
        body = self.body_to_ned(k) if frame == 8 else None
        sp = decode_setpoint(frame, mask, (x, y, z), (vx, vy, vz), (afx, afy, afz), yaw, yaw_rate, body)
        if isinstance(sp, str):
            link.counters["setpoints_ignored"] += 1
            v.ignored_setpoints += 1
            log.debug("vehicle %d: setpoint ignored: %s", k + 1, sp)
            return
        link.counters["setpoints"] += 1
        self._handling_key = key
        try:
            v.on_setpoint(self.t, sp)
        finally:
            self._handling_key = None

    def _command(self, link: Link, m, p: list[float]) -> None:
        k = link.k
        cmd = m.command
        link.counters["commands"] += 1
        then_send = None
        if cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if msg_id == tm.HEARTBEAT or not math.isfinite(p[1]):
                result = FAILED  # PX4 refuses to change the HEARTBEAT rate
            else:
                ok = self.schedule.set_interval(2 * k + link.kind, msg_id, p[1], self.t)
                result = ACCEPTED if ok else FAILED
        elif cmd == MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            result = ACCEPTED if msg_id in tm.REQUESTABLE else DENIED
            then_send = msg_id if result == ACCEPTED else None
        elif cmd == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, then_send = ACCEPTED, tm.AUTOPILOT_VERSION
        elif cmd == MAV_CMD_GET_HOME_POSITION:
            result, then_send = ACCEPTED, tm.HOME_POSITION
        else:
            result = self.vehicles[k].command(self.t, cmd, p)
            # HEARTBEAT first, so a client's armed()/flight_mode() is fresh when the ACK arrives
            tm.send(link.mav, tm.HEARTBEAT, k, self.snapshot(), self.vehicles[k])
        link.mav.command_ack_send(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if then_send is not None:
            tm.send(link.mav, then_send, k, self.snapshot(), self.vehicles[k])
