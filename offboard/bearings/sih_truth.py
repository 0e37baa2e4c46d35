"""Ground truth of PX4 SIH vehicles from the SIH display link (HIL_STATE_QUATERNION).

Every PX4 SIH instance i streams HIL_STATE_QUATERNION (lat/lon degE7, alt mm AMSL, attitude
quaternion body FRD -> NED, vx/vy/vz cm/s NED) at 25 Hz from UDP 19450+i to 19410+i, unasked.
``SihTruthReceiver`` binds one port per vehicle and keys samples by the port they arrived on
(PX4 stamps them with sysid i+1, as its other links; a different header sysid is counted, not
trusted). ``TruthTable`` holds the per-vehicle state as numpy arrays; ``parse_datagram``,
``truth_sample`` and ``extrapolate`` are pure. SIH's ``time_usec`` is 0, so samples are stamped
on arrival (``offboard.core.clock.now()``, UNIX s that never step).
"""

from __future__ import annotations



import asyncio
import math
from collections import Counter
from typing import Callable, Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from offboard.core import clock
from offboard.core.geodesy import GeoReference

TRUTH_BASE = 19410  # SIH instance i sends its display link to 19410+i
_HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION


class TruthBindError(OSError):
    """A truth port could not be bound (the message names it)."""


def parse_datagram(parser: "mavlink2.MAVLink", data: bytes) -> tuple[list, int]:
    """(messages, number of bad pieces) of one UDP datagram; never raises. A datagram holds
    whole frames, so leftover bytes are garbage, not a prefix, and the parser is reset."""
    bad = 0
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:  # robust_parsing should prevent this
        msgs, bad = [], 1
    if parser.buf_len():
        bad += 1
        parser.buf, parser.buf_index = bytearray(), 0
        parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
    good = [m for m in msgs if m.get_type() != "BAD_DATA"]
    return good, bad + len(msgs) - len(good)


def other_v2_frame(data: bytes, msg_id: int) -> bool:
    """True for a datagram that is exactly one MAVLink 2 frame of another message id (skipped
    undecoded: SIH also sends HIL_ACTUATOR_CONTROLS at 120 Hz on this link)."""
    if len(data) < 12 or data[0] != 0xFD:
        return False
    size = 10 + data[1] + 2 + (13 if data[2] & 1 else 0)  # header, payload, CRC, signature
    return len(data) == size and int.from_bytes(data[7:10], "little") != msg_id


def truth_sample(msg) -> tuple | None:
    """(lat deg, lon deg, alt m, q (w,x,y,z) unit, v NED m/s) of a HIL_STATE_QUATERNION, or None."""
    lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
    if not (abs(lat) <= 90 and abs(lon) <= 180):
        return None
    q = tuple(msg.attitude_quaternion)
    norm = math.sqrt(sum(x * x for x in q))
    if not (math.isfinite(norm) and norm > 0.5):
        return None
    return lat, lon, alt, tuple(x / norm for x in q), (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)


def extrapolate(pos: np.ndarray, vel: np.ndarray, t_rx: np.ndarray, t: float, max_age_s: float,
                max_extrapolation_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) moved to ``t`` with their velocities (at most ``max_extrapolation_s``)
    and the (n,) mask of samples no older than ``max_age_s``."""
    age = t - t_rx
    present = age <= max_age_s
    dt = np.clip(np.where(present, age, 0.0), 0.0, max_extrapolation_s)
    return pos + vel * dt[:, None], present


class TruthTable:
    """Latest truth per vehicle index: geodetic ``geo`` (n, 3) lat deg, lon deg, alt m; ``q``
    (n, 4); ``vel`` (n, 3) NED m/s; arrival time ``t`` (n,) (-inf: never); ``count`` (n,)."""

    def __init__(self, n: int):
        self.geo = np.zeros((n, 3))
        self.q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self.vel = np.zeros((n, 3))
        self.t = np.full(n, -np.inf)
        self.count = np.zeros(n, dtype=np.int64)

    def update(self, k: int, now: float, sample: tuple) -> None:
        lat, lon, alt, q, v = sample
        self.geo[k] = (lat, lon, alt)
        self.q[k] = q
        self.vel[k] = v
        self.t[k] = now
        self.count[k] += 1

    def ned(self, reference: GeoReference) -> np.ndarray:
        return reference.to_ned(self.geo[:, 0], self.geo[:, 1], self.geo[:, 2])

    def state_at(self, t: float, reference: GeoReference | None, max_age_s: float,
                 max_extrapolation_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """NED positions (n, 3) at ``t``, attitudes (n, 4) (NaN rows where absent) and the
        (n,) presence mask; nobody is present before a reference exists."""
        n = len(self.t)
        if reference is None:
            return np.zeros((n, 3)), np.full((n, 4), np.nan), np.zeros(n, bool)
        pos, present = extrapolate(self.ned(reference), self.vel, self.t, t, max_age_s, max_extrapolation_s)
        q = self.q.copy()
        q[~present] = np.nan
        return pos, q, present


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, receiver: "SihTruthReceiver", k: int):
        self.receiver, self.k = receiver, k

    def datagram_received(self, data: bytes, addr) -> None:
        self.receiver.handle_datagram(self.k, data)

    def error_received(self, exc: Exception) -> None:
        self.receiver.stats["truth_socket_errors"] += 1


class SihTruthReceiver:
    """HIL_STATE_QUATERNION of vehicle index k on ``host:ports[k]`` (None: no port).

    ``sysids[k]``: the header sysid expected on that port (others are counted in
    ``truth_other_sysid`` and still keyed by port); ``on_sample(k, now, sample)`` is called for
    every accepted sample. ``stats`` counts truth_datagrams, truth_samples, truth_bad_data,
    truth_bad_state, truth_other_sysid, truth_skipped (other messages)."""

    def __init__(self, ports: Sequence[int | None], sysids: Sequence[int | None], host: str = "127.0.0.1",
                 on_sample: Callable[[int, float, tuple], None] | None = None, stats: Counter | None = None):
        self.ports = list(ports)
        self.sysids = list(sysids)
        self.host = host
        self.on_sample = on_sample
        self.stats = Counter() if stats is None else stats
        self.table = TruthTable(len(self.ports))
        self._parsers = []
        for _ in self.ports:
            p = mavlink2.MAVLink(None)
            p.robust_parsing = True
            self._parsers.append(p)
        self._transports: dict[int, asyncio.DatagramTransport] = {}

    def bound_ports(self) -> dict[int, int]:
        """Vehicle index -> bound port of every open socket."""
        return {k: tr.get_extra_info("sockname")[1] for k, tr in self._transports.items()}

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            for k, port in enumerate(self.ports):
                if port is None:
                    continue
                try:
                    tr, _ = await loop.create_datagram_endpoint(lambda k=k: _Protocol(self, k),
                                                                local_addr=(self.host, port))
                except OSError as exc:
                    raise TruthBindError(exc.errno, f"cannot bind UDP {self.host}:{port} (truth, SIH display link): "
                                             f"{exc.strerror or exc}") from exc
                self._transports[k] = tr
        except OSError:
            self.close()
            raise

    def close(self) -> None:
        for tr in self._transports.values():
            tr.close()
        self._transports = {}

    def handle_datagram(self, k: int, data: bytes, now: float | None = None) -> None:
        """One datagram that arrived on vehicle k's port (never raises; bad data is counted)."""
        self.stats["truth_datagrams"] += 1
        if other_v2_frame(data, _HIL_STATE_QUATERNION):
            self.stats["truth_skipped"] += 1
            return
        now = clock.now() if now is None else now
        msgs, bad = parse_datagram(self._parsers[k], data)
        self.stats["truth_bad_data"] += bad
        for msg in msgs:
            if msg.get_msgId() != _HIL_STATE_QUATERNION:
                self.stats["truth_skipped"] += 1
                continue
            sample = truth_sample(msg)
            if sample is None:
                self.stats["truth_bad_state"] += 1
                continue
            if msg.get_srcSystem() != self.sysids[k]:
                self.stats["truth_other_sysid"] += 1
            self.table.update(k, now, sample)
            self.stats["truth_samples"] += 1
            if self.on_sample is not None:
                self.on_sample(k, now, sample)

    def seen(self, now: float, max_age_s: float) -> np.ndarray:
        return now - self.table.t <= max_age_s
