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
(``offboard.core.clock.now()``, UNIX s that never step) and positions are extrapolated to the exposure time with the reported velocity.

Sources (``positions``): "estimate" forms bearings from GLOBAL_POSITION_INT and ATTITUDE(_QUATERNION)
(PX4's estimate); "truth" from the SIH display link's HIL_STATE_QUATERNION (sih_truth.py), as a
real camera sees true relative positions. Both convert lat/lon/alt with the one ``reference``.
``recorder`` (``SampleRecorder``) gets a row per received position sample of either source.
"""

from __future__ import annotations

import os


import argparse
import asyncio
import json
import signal
import socket
import sys
import time
from collections import Counter
from typing import AsyncIterator

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from ..formation import Formation
from offboard.core.geodesy import GeoReference
from offboard.core.ports import PortPlan
from ..core import clock
from ..core import rotation as att
from offboard.core.camera_model import CameraFrame, CameraModel, CameraParams
from offboard.core.measurement import BearingMeasurement
from .sih_truth import TRUTH_BASE, SihTruthReceiver, TruthBindError, extrapolate, parse_datagram
from .sources import FrameQueue

POSITION_SOURCES = ("truth", "estimate")
NO_TRUTH_AFTER_S = 5.0  # warn when a vehicle's truth port stayed silent this long after start

class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, on_data, stats: Counter):
        self.on_data, self.stats = on_data, stats

    def datagram_received(self, data: bytes, addr) -> None:
        self.on_data(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.stats["socket_errors"] += 1  # e.g. ICMP port unreachable: a daemon not listening yet


class SampleRecorder:
    """CSV of every received position sample (``COLUMNS``; NED m and m/s about the shared
    reference), buffered and flushed at least every ``flush_every_s``; ``PATH.json`` gets the
    reference once known. ``counts``: rows per source."""

    COLUMNS = ("t", "sysid", "agent", "source", "n", "e", "d", "vn", "ve", "vd")

    def __init__(self, path: str, flush_every_s: float = 1.0):
        self.path = str(path)
        self.sidecar = self.path + ".json"
        self.flush_every_s = flush_every_s
        self._f = open(self.path, "w", newline="")
        self._f.write(",".join(self.COLUMNS) + "\n")
        self._f.flush()
        self._last_flush = time.monotonic()
        self.counts: Counter = Counter()
        self.reference_written = False

    def row(self, t: float, sysid: int, agent: int, source: str, ned, vel) -> None:
        self._f.write(f"{t:.6f},{sysid},{agent},{source},{ned[0]:.4f},{ned[1]:.4f},{ned[2]:.4f},"
                      f"{vel[0]:.3f},{vel[1]:.3f},{vel[2]:.3f}\n")
        self.counts[source] += 1
        self.maybe_flush()

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_every_s and not self._f.closed:
            self._f.flush()
            self._last_flush = now

    def write_reference(self, reference: GeoReference, meta: dict) -> None:
        doc = {"csv": os.path.basename(self.path), "columns": list(self.COLUMNS),
               "reference": {"lat_deg": reference.lat_deg, "lon_deg": reference.lon_deg,
                             "alt_m": reference.alt_m},
               "frame": "local NED about reference, flat earth, radius 6371000 m (offboard/geodesy.py)",
               "units": {"t": "UNIX s at arrival", "n,e,d": "m", "vn,ve,vd": "m/s"}, **meta}
        tmp = self.sidecar + ".tmp"
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
            f.write("\n")
        os.replace(tmp, self.sidecar)
        self.reference_written = True

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class SitlVirtualCamera:
    """Bearings of every vehicle from GCS-link telemetry (see the module docstring).

    ``sysid_map``: MAVLink sysid -> agent id (default sysid k+1 -> ``formation.ids[k]``);
    ``send``: send datagrams to each vehicle's camera port; ``send_ports``: agent id -> port
    (default ``PortPlan(port_offset).camera(k)``); ``observer``: also yield this agent's frames;
    ``max_telemetry_age_s``: a vehicle with older position (or, when the model needs it,
    attitude) is absent from frames; ``request_rate_hz``: ask every vehicle for
    GLOBAL_POSITION_INT and ATTITUDE_QUATERNION at this rate (MAV_CMD_SET_MESSAGE_INTERVAL);
    ``positions``: "estimate" (GCS link) or "truth" (SIH display link); ``truth``: receive truth
    (default: when ``positions="truth"`` or a ``recorder`` is given) on ``truth_host`` port
    ``truth_port + sysid - 1`` (default ``truth_port`` 19410 + port_offset) or ``truth_ports``
    (sysid -> port); ``recorder``: a ``SampleRecorder`` for every position sample.
    """

    def __init__(self, formation: Formation, params: CameraParams | None = None, *,
                 gcs_host: str = "0.0.0.0", gcs_port: int | None = None, port_offset: int = 0,
                 send: bool = True, send_host: str = "127.0.0.1", send_ports: dict | None = None,
                 sysid_map: dict | None = None, reference: GeoReference | None = None,
                 observer: int | None = None, max_telemetry_age_s: float = 1.0,
                 max_extrapolation_s: float = 0.5, request_rate_hz: float | None = None,
                 rng: np.random.Generator | int | None = None, queue_size: int = 8,
                 positions: str = "estimate", truth: bool | None = None, truth_host: str = "127.0.0.1",
                 truth_port: int | None = None, truth_ports: dict | None = None,
                 recorder: SampleRecorder | None = None):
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
        self.stats: Counter = Counter()
        if positions not in POSITION_SOURCES:
            raise ValueError(f"positions: must be one of {POSITION_SOURCES}, got {positions!r}")
        self.positions = positions
        self.recorder = recorder
        self._sysid_of = [None] * n  # vehicle index -> sysid
        for s, k in self._index.items():
            self._sysid_of[k] = s
        self.truth: SihTruthReceiver | None = None
        if truth or (truth is None and (positions == "truth" or recorder is not None)):
            base = TRUTH_BASE + port_offset if truth_port is None else int(truth_port)
            tports = ({s: base + s - 1 for s in self.sysid_map} if truth_ports is None
                      else {int(s): int(p) for s, p in truth_ports.items()})
            for s, p in tports.items():
                if not 0 < p < 65536:
                    raise ValueError(f"truth port of sysid {s}: {p} is not a UDP port (--truth-port)")
            self.truth = SihTruthReceiver([tports.get(s) for s in self._sysid_of], self._sysid_of,
                                          truth_host, self._truth_sample, self.stats)
        self._started = -np.inf
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True  # bad bytes come back as BAD_DATA messages
        self._tx = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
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
        if self.truth is not None:
            try:
                await self.truth.start()
            except OSError:
                self._gcs.close()
                self._gcs = None
                raise
        if self.send:
            try:  # unbound: the kernel picks the source port (and address) per destination
                self._out, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(lambda d, a: None, self.stats), family=socket.AF_INET)
            except OSError:
                self._gcs.close()
                self._gcs = None
                if self.truth is not None:
                    self.truth.close()
                raise
        self._started = clock.now()
        if self.reference is not None:
            self._reference_known("--ref")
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
        if self.truth is not None:
            self.truth.close()
        if self.recorder is not None:
            self.recorder.maybe_flush()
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
        now = clock.now() if now is None else now
        self.stats["datagrams"] += 1
        msgs, bad = parse_datagram(self._parser, data)
        self.stats["bad_data"] += bad
        for msg in msgs:
            self._message(msg, addr, now)

    def _message(self, msg, addr, now: float) -> None:
        kind = msg.get_type()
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
                self._set_reference(lat, lon, alt, "first estimate")
            self._pos[k] = self.reference.ned_of(lat, lon, alt)
            self._vel[k] = (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)
            self._t_pos[k] = now
            self.stats["positions"] += 1
            if self.recorder is not None:
                self.recorder.row(now, msg.get_srcSystem(), self.formation.ids[k], "estimate",
                                  self._pos[k], self._vel[k])
        elif kind in ("ATTITUDE_QUATERNION", "ATTITUDE"):
            q = att.attitude_of(kind, msg)
            if q is None:
                self.stats["bad_attitude"] += 1
                return
            self._q[k] = q
            self._t_att[k] = now
            self.stats["attitudes"] += 1
        elif kind == "HEARTBEAT":
            self.stats["heartbeats"] += 1
            self._maybe_request(k, now)
        elif kind == "COMMAND_ACK" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.stats["interval_acks"] += 1

    def _truth_sample(self, k: int, now: float, sample: tuple) -> None:
        lat, lon, alt, _, vel = sample
        if self.reference is None:
            self._set_reference(lat, lon, alt, "first truth")
        if self.recorder is not None:
            self.recorder.row(now, self._sysid_of[k], self.formation.ids[k], "truth",
                              self.reference.ned_of(lat, lon, alt), vel)

    def _set_reference(self, lat: float, lon: float, alt: float, origin: str) -> None:
        self.reference = GeoReference(lat, lon, alt)
        self._reference_known(origin)

    def _reference_known(self, origin: str) -> None:
        if self.recorder is None or self.recorder.reference_written:
            return
        truth = None if self.truth is None else {
            "host": self.truth.host,
            "ports": {str(s): p for s, p in zip(self._sysid_of, self.truth.ports) if p is not None}}
        self.recorder.write_reference(self.reference, {
            "reference_from": origin, "positions": self.positions, "formation": str(self.formation.source),
            "sysid_map": {str(s): a for s, a in self.sysid_map.items()}, "truth": truth,
            "gcs": f"{self.gcs_host}:{self.gcs_port}", "started_unix": self._started if np.isfinite(self._started) else None})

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
        or too old while the model needs them) and the (n,) mask of vehicles with fresh positions,
        from ``positions``' source."""
        if self.positions == "truth":
            return self.truth.table.state_at(t, self.reference, self.max_telemetry_age_s,
                                             self.max_extrapolation_s)
        pos, present = extrapolate(self._pos, self._vel, self._t_pos, t, self.max_telemetry_age_s,
                                   self.max_extrapolation_s)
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
        t = clock.now() if t is None else t
        if self.recorder is not None:
            self.recorder.maybe_flush()
        frames = self.frames_at(t)
        if not frames:
            return frames
        if self.params.latency_s > 0:
            asyncio.get_running_loop().call_later(self.params.latency_s, self._deliver, frames, t)
        else:
            self._deliver(frames, t)
        return frames

    def _deliver(self, frames: list[CameraFrame], t: float) -> None:
        t_sent = t + clock.system_step()  # the wire's stamps are on the system clock
        for fr in frames:
            self.stats["frames"] += 1
            self.stats["bearings"] += len(fr.ids)
            if self.send and self._out is not None and fr.observer in self.send_ports:
                try:
                    self._out.sendto(fr.encode(t_sent), (self.send_host, self.send_ports[fr.observer]))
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
        """Vehicles with a fresh estimate (GLOBAL_POSITION_INT)."""
        now = clock.now() if now is None else now
        return int(np.sum(now - self._t_pos <= self.max_telemetry_age_s))

    def seen_truth(self, now: float | None = None) -> int:
        now = clock.now() if now is None else now
        return 0 if self.truth is None else int(np.sum(self.truth.seen(now, self.max_telemetry_age_s)))

    def offsets(self, now: float | None = None) -> np.ndarray:
        """|estimate - truth| (m) at ``now`` of every vehicle with both fresh (NaN otherwise)."""
        now = clock.now() if now is None else now
        if self.truth is None or self.reference is None:
            return np.full(self.formation.n, np.nan)
        est, p_est = extrapolate(self._pos, self._vel, self._t_pos, now, self.max_telemetry_age_s,
                                 self.max_extrapolation_s)
        tru, _, p_tru = self.truth.table.state_at(now, self.reference, self.max_telemetry_age_s,
                                                  self.max_extrapolation_s)
        return np.where(p_est & p_tru, np.linalg.norm(est - tru, axis=1), np.nan)

    def truth_problem(self, now: float | None = None) -> str | None:
        """One line naming the truth ports that stayed silent ``NO_TRUTH_AFTER_S`` after start."""
        now = clock.now() if now is None else now
        if self.truth is None or not np.isfinite(self._started) or now - self._started < NO_TRUTH_AFTER_S:
            return None
        silent = [(self.formation.ids[k], p) for k, p in enumerate(self.truth.ports)
                  if p is not None and self.truth.table.count[k] == 0]
        if not silent:
            return None
        effect = ", no bearings for them" if self.positions == "truth" else ""
        return (f"NO TRUTH (HIL_STATE_QUATERNION) after {NO_TRUTH_AFTER_S:g} s from {len(silent)}/"
                f"{self.formation.n} vehicles (agents {', '.join(str(a) for a, _ in silent)}) on "
                f"{self.truth.host}:{port_ranges([p for _, p in silent])}{effect}")


# ---------------------------------------------------------------- CLI: offboard camera

def port_ranges(ports) -> str:
    """'19418-19420,19430' for sorted runs of consecutive ports."""
    runs: list[list[int]] = []
    for p in sorted(ports):
        if runs and p == runs[-1][1] + 1:
            runs[-1][1] = p
        else:
            runs.append([p, p])
    return ",".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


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
    p.add_argument("--positions", choices=POSITION_SOURCES, default="truth",
                   help="bearings from SIH ground truth (HIL_STATE_QUATERNION on the truth ports; default) "
                        "or PX4's estimate (GLOBAL_POSITION_INT on the GCS link)")
    p.add_argument("--truth-port", type=int, default=None,
                   help="SIH display-link base port: sysid s on truth-port + s - 1 (default 19410 + port offset)")
    p.add_argument("--truth-host", default="127.0.0.1", help="address to bind the truth ports on (default 127.0.0.1)")
    p.add_argument("--record", default=None, metavar="PATH",
                   help="CSV of every estimate and truth position sample (reference in PATH.json)")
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
                                   rng=args.seed, positions=args.positions, truth=args.record is not None or None,
                                   truth_host=args.truth_host, truth_port=args.truth_port)
    except (FormationError, ValueError) as exc:
        print(f"offboard camera: {exc}", file=sys.stderr)
        return 2
    try:
        if args.record:
            camera.recorder = SampleRecorder(args.record)
    except OSError as exc:
        print(f"offboard camera: --record: cannot write {args.record}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_serve(camera, args.stats_every))
    except TruthBindError as exc:
        print(f"offboard camera: {exc.strerror} (another camera or truth reader on it?)", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"offboard camera: cannot bind UDP {camera.gcs_host}:{camera.gcs_port}: {exc} "
              f"(is QGroundControl or another camera using it?)", file=sys.stderr)
        return 1
    finally:
        if camera.recorder is not None:
            camera.recorder.close()


async def _serve(camera: SitlVirtualCamera, stats_every: float) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    ports = ", ".join(f"{a}->{camera.send_host}:{p}" for a, p in camera.send_ports.items())
    async with camera:
        truth = ""
        if camera.truth is not None:
            truth = f", truth on {camera.truth.host}:{port_ranges(camera.truth.bound_ports().values())}"
        print(f"offboard camera: listening on {camera.gcs_host}:{camera.gcs_port}{truth}, "
              f"{camera.params.rate_hz:g} Hz, bearings from {camera.positions}, sending {ports}",
              file=sys.stderr, flush=True)
        async with asyncio.TaskGroup() as tg:
            if stats_every > 0:
                tg.create_task(_report(camera, stats_every, stop))
            if camera.truth is not None:
                tg.create_task(_watch_truth(camera, stop))
            await stop.wait()
    s = camera.stats
    rec = camera.recorder
    recorded = (f"; recorded {rec.total} rows (estimate {rec.counts['estimate']}, truth {rec.counts['truth']}) "
                f"to {rec.path}" if rec is not None else "")
    truth = f", {s['truth_samples']} truth samples, {s['truth_bad_data']} bad truth datagrams" if camera.truth is not None else ""
    print(f"offboard camera: stopped; {s['frames']} frames, {s['bearings']} bearings, "
          f"{s['positions']} estimates, {s['bad_data']} bad datagrams{truth}{recorded}", file=sys.stderr, flush=True)
    return 0


async def _watch_truth(camera: SitlVirtualCamera, stop: asyncio.Event) -> None:
    """Say once, NO_TRUTH_AFTER_S after start, which truth ports stayed silent."""
    try:
        await asyncio.wait_for(stop.wait(), NO_TRUTH_AFTER_S + 0.05)
    except asyncio.TimeoutError:
        problem = camera.truth_problem()
        if problem:
            print(f"offboard camera: {problem} (PX4 SIH not running, other instance indices, or wrong "
                  f"--truth-port / --sysid-map? SIH instance i sends to 19410+i)", file=sys.stderr, flush=True)


async def _report(camera: SitlVirtualCamera, every: float, stop: asyncio.Event) -> None:
    last = Counter(camera.stats)
    loop = asyncio.get_running_loop()
    t_last = loop.time()
    while not stop.is_set():
        try:
            await asyncio.wait_for(stop.wait(), every)
        except asyncio.TimeoutError:
            pass
        s = camera.stats
        dt = max(loop.time() - t_last, 1e-3)  # the last interval (at stop) may be short
        t_last = loop.time()
        frames = s["frames"] - last["frames"]
        n = camera.formation.n
        truth = problem = ""
        if camera.truth is not None:
            off = camera.offsets()
            worst = f", estimate-truth max {np.nanmax(off):.2f} m" if np.isfinite(off).any() else ""
            truth = (f", truth {camera.seen_truth()}/{n} ({(s['truth_samples'] - last['truth_samples']) / dt:.0f}/s, "
                     f"bad {s['truth_bad_data']}){worst}")
            problem = camera.truth_problem()
            problem = f"; {problem}" if problem else ""
        print(f"offboard camera: bearings from {camera.positions}; estimate {camera.seen()}/{n} "
              f"({(s['positions'] - last['positions']) / dt:.0f}/s){truth}, "
              f"{frames / dt:.1f} frames/s, {(s['bearings'] - last['bearings']) / max(frames, 1):.1f} "
              f"bearings/frame, bad data {s['bad_data']}, unknown sysid {s['unknown_sysid']}{problem}",
              file=sys.stderr, flush=True)
        last = Counter(s)
