"""SITL virtual camera: bearings for every vehicle of a PX4 SITL swarm, from its GCS telemetry.

Every PX4 SITL instance sends its GCS link (HEARTBEAT, GLOBAL_POSITION_INT, ATTITUDE /
ATTITUDE_QUATERNION) to UDP 14550. Only one process can bind that port, so one virtual camera
serves all daemons of a machine: it tracks every vehicle, and at ``rate_hz`` derives each
vehicle's bearings with the shared ``CameraModel`` and sends them as wire-format datagrams to
``send_host:PortPlan(port_offset).camera(k)``. With ``observer=<agent id>`` it is also a
``BearingSource`` of that vehicle's frames, in-process.

Positions: GLOBAL_POSITION_INT (lat, lon, AMSL alt) -> local NED by a flat-earth approximation
about ``reference`` (default: the first position received) on PX4's spherical earth (radius
6371 km, as PX4's own lat/lon <-> local maps). Bearings do not depend on the reference; the
flat-earth error grows with distance squared and stays below 1 cm within 300 m of it.
Times: the vehicles' ``time_boot_ms`` is not UNIX time, so telemetry is stamped on arrival
(``time.time()``) and positions are extrapolated to the exposure time with the reported velocity.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import argparse  # noqa: E402
import asyncio  # noqa: E402
import math  # noqa: E402
import signal  # noqa: E402
import socket  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from typing import AsyncIterator  # noqa: E402

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from ..formation import Formation  # noqa: E402
from ..geodesy import GeoReference  # noqa: E402, F401  (re-exported)
from ..ports import PortPlan  # noqa: E402
from . import attitude as att  # noqa: E402
from .camera_model import CameraFrame, CameraModel, CameraParams  # noqa: E402
from .measurement import BearingMeasurement  # noqa: E402
from .sources import FrameQueue  # noqa: E402

class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, on_data, stats: Counter):
        self.on_data, self.stats = on_data, stats

    def datagram_received(self, data: bytes, addr) -> None:
        self.on_data(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.stats["socket_errors"] += 1  # e.g. ICMP port unreachable: a daemon not listening yet


class SitlVirtualCamera:
    """Bearings of every vehicle from GCS-link telemetry (see the module docstring).

    ``sysid_map``: MAVLink sysid -> agent id (default sysid k+1 -> ``formation.ids[k]``);
    ``send``: send datagrams to each vehicle's camera port; ``send_ports``: agent id -> port
    (default ``PortPlan(port_offset).camera(k)``); ``observer``: also yield this agent's frames;
    ``max_telemetry_age_s``: a vehicle with older position (or, when the model needs it,
    attitude) is absent from frames; ``request_rate_hz``: ask every vehicle for
    GLOBAL_POSITION_INT and ATTITUDE_QUATERNION at this rate (MAV_CMD_SET_MESSAGE_INTERVAL).
    """

    def __init__(self, formation: Formation, params: CameraParams | None = None, *,
                 gcs_host: str = "0.0.0.0", gcs_port: int | None = None, port_offset: int = 0,
                 send: bool = True, send_host: str = "127.0.0.1", send_ports: dict | None = None,
                 sysid_map: dict | None = None, reference: GeoReference | None = None,
                 observer: int | None = None, max_telemetry_age_s: float = 1.0,
                 max_extrapolation_s: float = 0.5, request_rate_hz: float | None = None,
                 rng: np.random.Generator | int | None = None, queue_size: int = 8):
        self.formation = formation
        self.params = params or CameraParams()
        self.model = CameraModel(formation, self.params, rng)
        plan = PortPlan(port_offset)
        self.gcs_host = gcs_host
        self._gcs_port = plan.gcs() if gcs_port is None else int(gcs_port)
        ids = formation.ids
        self.sysid_map = ({k + 1: a for k, a in enumerate(ids)} if sysid_map is None
                          else {int(s): int(a) for s, a in sysid_map.items()})
        for s, a in self.sysid_map.items():
            if a not in ids:
                raise ValueError(f"sysid_map: sysid {s} -> agent {a}: not an agent of {formation.source}")
        self._index = {s: formation.index(a) for s, a in self.sysid_map.items()}
        self.send = send
        self.send_host = send_host
        self.send_ports = ({a: plan.camera(k) for k, a in enumerate(ids)} if send_ports is None
                           else {int(a): int(p) for a, p in send_ports.items()})
        self.reference = reference
        if observer is not None:
            formation.index(observer)  # raises naming the unknown id
        self.observer = observer
        self.max_telemetry_age_s = float(max_telemetry_age_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.request_rate_hz = request_rate_hz
        n = formation.n
        self._pos = np.zeros((n, 3))
        self._vel = np.zeros((n, 3))
        self._t_pos = np.full(n, -np.inf)
        self._q = np.tile(att.IDENTITY, (n, 1))
        self._t_att = np.full(n, -np.inf)
        self._addr: list = [None] * n
        self._asked = np.full(n, -np.inf)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True  # bad bytes come back as BAD_DATA messages
        self._tx = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.stats: Counter = Counter()
        self._queue_size = queue_size
        self._queue: FrameQueue | None = None
        self._gcs: asyncio.DatagramTransport | None = None
        self._out: asyncio.DatagramTransport | None = None
        self._task: asyncio.Task | None = None

    # ------------------------------------------------------------ lifecycle (BearingSource)
    @property
    def gcs_port(self) -> int:
        if self._gcs is not None:
            return self._gcs.get_extra_info("sockname")[1]
        return self._gcs_port

    async def start(self) -> None:
        if self._task is not None:
            return
        loop = asyncio.get_running_loop()
        self._queue = FrameQueue(self._queue_size, self.stats)
        self._gcs, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self.handle_datagram, self.stats), local_addr=(self.gcs_host, self._gcs_port))
        if self.send:
            try:  # unbound: the kernel picks the source port (and address) per destination
                self._out, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(lambda d, a: None, self.stats), family=socket.AF_INET)
            except OSError:
                self._gcs.close()
                self._gcs = None
                raise
        self._task = asyncio.create_task(self._run(), name="virtual-camera")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        for tr in (self._gcs, self._out):
            if tr is not None:
                tr.close()
        self._gcs = self._out = None
        if self._queue is not None:
            self._queue.close()

    async def __aenter__(self) -> "SitlVirtualCamera":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    def __aiter__(self) -> AsyncIterator[list[BearingMeasurement]]:
        if self.observer is None or self._queue is None:
            raise RuntimeError("SitlVirtualCamera: iterate only with observer=<agent id>, after start()")
        return self._queue.__aiter__()

    # ------------------------------------------------------------ telemetry in
    def handle_datagram(self, data: bytes, addr, now: float | None = None) -> None:
        """Parse one GCS-link datagram (never raises; bad data is counted)."""
        now = time.time() if now is None else now
        self.stats["datagrams"] += 1
        parser = self._parser
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # robust_parsing should prevent this; count it
            msgs = []
            self.stats["bad_data"] += 1
        if parser.buf_len():  # a UDP datagram holds whole frames: leftovers are garbage, not a prefix
            self.stats["bad_data"] += 1
            parser.buf, parser.buf_index = bytearray(), 0
            parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
        for msg in msgs:
            self._message(msg, addr, now)

    def _message(self, msg, addr, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.stats["bad_data"] += 1
            return
        self.stats["messages"] += 1
        if msg.get_srcComponent() != mavlink2.MAV_COMP_ID_AUTOPILOT1:
            return
        k = self._index.get(msg.get_srcSystem())
        if k is None:
            self.stats["unknown_sysid"] += 1
            return
        self._addr[k] = addr
        if kind == "GLOBAL_POSITION_INT":
            lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
            if not (abs(lat) <= 90 and abs(lon) <= 180):
                self.stats["bad_position"] += 1
                return
            if self.reference is None:
                self.reference = GeoReference(lat, lon, alt)
            self._pos[k] = self.reference.ned_of(lat, lon, alt)
            self._vel[k] = (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)
            self._t_pos[k] = now
            self.stats["positions"] += 1
        elif kind in ("ATTITUDE_QUATERNION", "ATTITUDE"):
            q = ((msg.q1, msg.q2, msg.q3, msg.q4) if kind == "ATTITUDE_QUATERNION"
                 else tuple(att.from_euler(msg.roll, msg.pitch, msg.yaw)))
            norm = math.sqrt(sum(x * x for x in q))
            if not (math.isfinite(norm) and norm > 0.5):  # NaN/inf in any component makes norm non-finite
                self.stats["bad_attitude"] += 1
                return
            self._q[k] = q
            self._q[k] /= norm
            self._t_att[k] = now
            self.stats["attitudes"] += 1
        elif kind == "HEARTBEAT":
            self.stats["heartbeats"] += 1
            self._maybe_request(k, now)
        elif kind == "COMMAND_ACK" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.stats["interval_acks"] += 1

    def _maybe_request(self, k: int, now: float) -> None:
        """Ask for position/attitude streams on first sight and again every 5 s while missing."""
        if self.request_rate_hz is None or self._gcs is None:
            return
        missing = now - min(self._t_pos[k], self._t_att[k]) > self.max_telemetry_age_s
        if self._asked[k] > -np.inf and not (missing and now - self._asked[k] > 5.0):
            return
        self._asked[k] = now
        sysid = [s for s, i in self._index.items() if i == k][0]
        interval_us = 1e6 / self.request_rate_hz
        for msg_id in (mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
            cmd = self._tx.command_long_encode(sysid, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                               msg_id, interval_us, 0, 0, 0, 0, 0)
            self._gcs.sendto(cmd.pack(self._tx), self._addr[k])
            self.stats["interval_requests"] += 1

    # ------------------------------------------------------------ bearings out
    def state_at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (n, 3) NED extrapolated to ``t``, attitudes (n, 4) (NaN rows where unknown
        or too old while the model needs them) and the (n,) mask of vehicles with fresh positions."""
        age = t - self._t_pos
        present = age <= self.max_telemetry_age_s
        dt = np.clip(np.where(present, age, 0.0), 0.0, self.max_extrapolation_s)
        pos = self._pos + self._vel * dt[:, None]
        q = self._q.copy()
        if self.params.needs_attitude:
            q[~(t - self._t_att <= self.max_telemetry_age_s)] = np.nan
        return pos, q, present

    def frames_at(self, t: float) -> list[CameraFrame]:
        """Every present vehicle's camera frame exposed at ``t`` (UNIX s); no I/O."""
        pos, q, present = self.state_at(t)
        if not present.any():
            return []
        return self.model.measure(pos, q, present)

    def tick(self, t: float | None = None) -> list[CameraFrame]:
        """Expose one frame for every vehicle at ``t`` and deliver it (after ``latency_s``)."""
        t = time.time() if t is None else t
        frames = self.frames_at(t)
        if not frames:
            return frames
        if self.params.latency_s > 0:
            asyncio.get_running_loop().call_later(self.params.latency_s, self._deliver, frames, t)
        else:
            self._deliver(frames, t)
        return frames

    def _deliver(self, frames: list[CameraFrame], t: float) -> None:
        for fr in frames:
            self.stats["frames"] += 1
            self.stats["bearings"] += len(fr.ids)
            if self.send and self._out is not None and fr.observer in self.send_ports:
                try:
                    self._out.sendto(fr.encode(t), (self.send_host, self.send_ports[fr.observer]))
                except OSError:
                    self.stats["send_errors"] += 1
            if fr.observer == self.observer and self._queue is not None:
                self._queue.put(fr.measurements(t))

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        period = self.params.period_s
        next_t = loop.time()
        while True:
            try:
                self.tick()
            except Exception as exc:  # a bug here must not silence every vehicle's camera
                self.stats["tick_errors"] += 1
                print(f"virtual camera: frame failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            next_t += period
            delay = next_t - loop.time()
            if delay < 0:  # fell behind: skip the missed frames rather than burst
                next_t, delay = loop.time(), 0.0
            await asyncio.sleep(delay)

    def seen(self, now: float | None = None) -> int:
        now = time.time() if now is None else now
        return int(np.sum(now - self._t_pos <= self.max_telemetry_age_s))


# ---------------------------------------------------------------- CLI: offboard camera

def _pairs(text: str) -> dict:
    out = {}
    for item in filter(None, text.split(",")):
        s, _, a = item.partition(":")
        try:
            out[int(s)] = int(a)
        except ValueError:
            raise ValueError(f"--sysid-map: expected SYSID:AGENT[,SYSID:AGENT...], got {item!r}") from None
    return out


def _reference(text: str) -> GeoReference:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--ref: expected LAT,LON,ALT in degrees and metres, got {text!r}") from None
    if not (abs(lat) <= 90 and abs(lon) <= 180 and np.isfinite(alt)):
        raise ValueError(f"--ref: latitude/longitude out of range in {text!r}")
    return GeoReference(lat, lon, alt)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--formation", required=True, help="formation file (its agent ids and edges)")
    p.add_argument("--gcs-host", default="0.0.0.0", help="address to bind for the GCS link (default 0.0.0.0)")
    p.add_argument("--gcs-port", type=int, default=None, help="GCS-link port (default 14550 + port offset)")
    p.add_argument("--port-offset", type=int, default=0, help="port plan offset (docs/bearings.md)")
    p.add_argument("--send-host", default="127.0.0.1", help="where the daemons listen (default 127.0.0.1)")
    p.add_argument("--noise-deg", type=float, default=0.5, help="tangent-plane sigma per axis, deg")
    p.add_argument("--fov-deg", type=float, default=None, help="half-angle of the view cone about body +x, deg")
    p.add_argument("--range-m", type=float, default=None, help="maximum detection distance, m")
    p.add_argument("--dropout", type=float, default=0.0, help="probability a visible bearing is missing")
    p.add_argument("--rate", type=float, default=30.0, help="frames per second (default 30)")
    p.add_argument("--latency-ms", type=float, default=0.0, help="exposure-to-send delay, ms")
    p.add_argument("--frame", choices=("frd", "ned"), default="frd", help="bearing frame sent (default frd)")
    p.add_argument("--ref", default=None, help="NED origin LAT,LON,ALT (default: first position received)")
    p.add_argument("--sysid-map", default=None, help="SYSID:AGENT,... (default sysid k+1 -> k-th agent)")
    p.add_argument("--request-rate", type=float, default=None,
                   help="ask every vehicle for GLOBAL_POSITION_INT and ATTITUDE_QUATERNION at this rate, Hz "
                        "(default: the camera rate; 0: do not ask, use PX4's GCS-link defaults of 5 and 10 Hz)")
    p.add_argument("--seed", type=int, default=None, help="noise seed")
    p.add_argument("--stats-every", type=float, default=5.0, help="status line period, s (0: never)")


def run(args: argparse.Namespace) -> int:
    from ..formation import FormationError
    from ..formation_file import load_formation

    try:
        formation = load_formation(args.formation)
        params = CameraParams(noise_deg=args.noise_deg, fov_half_angle_deg=args.fov_deg,
                              range_m=args.range_m, dropout=args.dropout, frame=args.frame,
                              rate_hz=args.rate, latency_s=args.latency_ms / 1000.0)
        ref = _reference(args.ref) if args.ref else None
        sysid_map = _pairs(args.sysid_map) if args.sysid_map else None
        request = args.rate if args.request_rate is None else args.request_rate
        camera = SitlVirtualCamera(formation, params, gcs_host=args.gcs_host, gcs_port=args.gcs_port,
                                   port_offset=args.port_offset, send_host=args.send_host,
                                   sysid_map=sysid_map, reference=ref, request_rate_hz=request if request > 0 else None,
                                   rng=args.seed)
    except (FormationError, ValueError) as exc:
        print(f"offboard camera: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_serve(camera, args.stats_every))
    except OSError as exc:
        print(f"offboard camera: cannot bind UDP {camera.gcs_host}:{camera.gcs_port}: {exc} "
              f"(is QGroundControl or another camera using it?)", file=sys.stderr)
        return 1


async def _serve(camera: SitlVirtualCamera, stats_every: float) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    ports = ", ".join(f"{a}->{camera.send_host}:{p}" for a, p in camera.send_ports.items())
    async with camera:
        print(f"offboard camera: listening on {camera.gcs_host}:{camera.gcs_port}, "
              f"{camera.params.rate_hz:g} Hz, sending {ports}", file=sys.stderr, flush=True)
        async with asyncio.TaskGroup() as tg:
            if stats_every > 0:
                tg.create_task(_report(camera, stats_every, stop))
            await stop.wait()
    s = camera.stats
    print(f"offboard camera: stopped; {s['frames']} frames, {s['bearings']} bearings, "
          f"{s['bad_data']} bad datagrams", file=sys.stderr, flush=True)
    return 0


async def _report(camera: SitlVirtualCamera, every: float, stop: asyncio.Event) -> None:
    last = Counter(camera.stats)
    while not stop.is_set():
        try:
            await asyncio.wait_for(stop.wait(), every)
        except asyncio.TimeoutError:
            pass
        s = camera.stats
        frames = s["frames"] - last["frames"]
        print(f"offboard camera: {camera.seen()}/{camera.formation.n} vehicles seen, "
              f"{frames / every:.1f} frames/s, {(s['bearings'] - last['bearings']) / max(frames, 1):.1f} "
              f"bearings/frame, bad data {s['bad_data']}, unknown sysid {s['unknown_sysid']}",
              file=sys.stderr, flush=True)
        last = Counter(s)
