"""Asynchronous bearing sources. One protocol, ``BearingSource``:

    async with UdpBearingSource("127.0.0.1", 15540, observer_id=1) as src:
        async for frame in src:          # frame: list[BearingMeasurement], one per datagram
            book.ingest(frame, clock.now(), attitude)

``start()`` binds/starts, ``close()`` stops and ends the iteration; ``__aiter__`` yields one list
of measurements per camera frame (possibly empty: the camera is alive but saw nothing). A slow
consumer never blocks the source: beyond ``queue_size`` frames the oldest is dropped and counted
(``stats["overflow"]``). Sources never raise on bad input; they count it.

``UdpBearingSource`` is the network edge of the bearing feed: bind address, sender allow-list,
HMAC-SHA256 authentication and the replay window (``BearingFeedSecurity``), then the pure decoder
(``offboard.core.bearing_wire``) validates every field. Only frames that pass everything reach the
queue, so invalid datagrams cannot displace real ones; the work per datagram is bounded (size and
bearing count) and the socket is drained in batches.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import math
import os
import socket
from collections import Counter, OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import AsyncIterator, Protocol, runtime_checkable

from ..config import BearingsConfig
from ..core import clock
from ..core.bearing_wire import MAX_DATAGRAM, WireError, decode_frame
from ..core.measurement import BearingMeasurement
from ..signing import KeyFileError, read_private_file
from ..udp import drain, enable_arrival_stamps
from .book import ArrivedFrame

_CLOSED = object()
AUTH_MAGIC = b"BHS1"  # authenticated datagram: AUTH_MAGIC + HMAC-SHA256(key, payload) (32 bytes) + payload
AUTH_TAG = 32
DRAIN_BATCH = 256  # datagrams read per wake-up at most: other tasks run between batches
DRAIN_INTERVAL_S = 0.005  # after a wake-up the reader rests this long: a flood costs <= 200 wake-ups/s
# receive buffers (the kernel doubles them, capped at 2 x net.core.rmem_max): the shared socket's
# is small, so that a flood waits at most ~0.2 s there (older garbage is dropped by the kernel, the
# cheapest rejection there is, and a new camera's first frame is not stale); a lane's is large
RCVBUF = 1 << 18
LANE_RCVBUF = 1 << 20
MAX_SENDERS = 1024  # replay state kept for at most this many authenticated senders
MAX_LANES = 8  # proven senders with a socket of their own (least recently proven closed first)
KERNEL_DROPS_EVERY_S = 1.0  # /proc/net/udp read at most this often (the kernel's per-socket drop count)

# Rejections made here, before the decoder (counted in ``rejected_frames`` with the decoder's).
SOURCE_REASONS = ("not_allowed", "rate_limited", "unauthenticated", "bad_signature", "replayed")


_CONFIG = BearingsConfig()  # the feed's defaults: the drone config's dataclass is their one place


@dataclass(frozen=True)
class BearingFeedSecurity:
    """Network settings of one bearing feed (drone config section ``bearings``).

    ``host``: local address to bind (loopback by default: only this machine can send);
    ``allowed_senders``: source addresses or networks ("192.168.1.20", "10.0.0.0/24") allowed to
    send, empty = any that can reach ``host``; ``key_file``: file holding this drone's HMAC key
    (hex, >= 16 bytes, permissions 0600 or stricter); ``require_auth``: reject unauthenticated
    frames (needs ``key_file``); ``replay_window_s``: an authenticated frame's ``t`` must be
    within this of the receive time, and its ``seq`` newer than the last accepted from its sender.

    Flood budget (datagrams/s, token buckets holding half a second): a sender (address and port)
    that has delivered a valid frame may send ``sender_rate_hz``; all other senders together
    ``unproven_rate_hz``. Datagrams beyond the budget are dropped before any parsing
    ("rate_limited"), so a flood costs one receive call per datagram and cannot take the time the
    real camera's frames need. The defaults are the drone config's (``offboard.config.BearingsConfig``).
    """

    host: str = _CONFIG.host
    allowed_senders: tuple = _CONFIG.allowed_senders
    key_file: str | None = _CONFIG.key_file
    require_auth: bool = _CONFIG.require_auth
    replay_window_s: float = _CONFIG.replay_window_s
    sender_rate_hz: float = _CONFIG.sender_rate_hz
    unproven_rate_hz: float = _CONFIG.unproven_rate_hz

    KEYS = ("host", "allowed_senders", "key_file", "require_auth", "replay_window_s", "sender_rate_hz",
            "unproven_rate_hz")

    def __post_init__(self):
        def bad(field: str, why: str):
            raise ValueError(f"bearings.{field}: {why}")

        if not isinstance(self.host, str):
            bad("host", f"must be an IP address, got {self.host!r}")
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            bad("host", f"must be an IP address to bind (127.0.0.1, 0.0.0.0, a local interface), got {self.host!r}")
        senders = self.allowed_senders
        if isinstance(senders, str) or not isinstance(senders, (tuple, list)):
            bad("allowed_senders", f"must be a list of addresses or networks, got {senders!r}")
        for k, a in enumerate(senders):
            try:
                ipaddress.ip_network(a, strict=False)
            except (TypeError, ValueError):
                bad(f"allowed_senders[{k}]", f"{a!r} is not an IP address or network")
        object.__setattr__(self, "allowed_senders", tuple(senders))
        if self.key_file is not None and not (isinstance(self.key_file, (str, os.PathLike)) and str(self.key_file)):
            bad("key_file", f"must be a file path, got {self.key_file!r}")
        if not isinstance(self.require_auth, bool):
            bad("require_auth", f"must be true or false, got {self.require_auth!r}")
        if self.require_auth and self.key_file is None:
            bad("require_auth", "needs bearings.key_file (the drone's HMAC key)")
        for name in ("replay_window_s", "sender_rate_hz", "unproven_rate_hz"):
            w = getattr(self, name)
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w > 0):
                bad(name, f"must be a number > 0, got {w!r}")

    @classmethod
    def from_dict(cls, d: dict) -> "BearingFeedSecurity":
        """From the drone config's ``bearings`` keys in ``KEYS`` (``host``, ``allowed_senders``,
        ``key_file``, ``require_auth``, ``replay_window_s``, ``sender_rate_hz``,
        ``unproven_rate_hz``); any other key is an error naming it."""
        for k in d:
            if k not in cls.KEYS:
                raise ValueError(f"bearings.{k}: unknown key (expected one of {sorted(cls.KEYS)})")
        return cls(**d)

    def load_key(self) -> bytes | None:
        return None if self.key_file is None else load_key(self.key_file)


def load_key(path) -> bytes:
    """The HMAC key in ``path`` (hex text, at least 32 hex digits; the secret-file checks of
    offboard.signing.read_private_file: owner only, named in the error)."""
    p = Path(path)
    data = read_private_file(p, "bearing key file")
    try:
        key = bytes.fromhex(data.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        raise KeyFileError(f"bearing key file {p}: must hold the key as hex digits on one line "
                           f"(python3 -c 'import secrets; print(secrets.token_hex(32))')") from None
    if len(key) < 16:
        raise KeyFileError(f"bearing key file {p}: key of {len(key)} bytes is too short (at least 16)")
    return key


def sign(key: bytes, payload: bytes) -> bytes:
    """An authenticated datagram: ``AUTH_MAGIC + HMAC-SHA256(key, payload) + payload``."""
    return AUTH_MAGIC + hmac.new(key, payload, "sha256").digest() + payload


@runtime_checkable
class BearingSource(Protocol):
    async def start(self) -> None: ...

    async def close(self) -> None: ...

    def __aiter__(self) -> AsyncIterator[list[BearingMeasurement]]: ...


class FrameQueue:
    """Bounded frame queue shared by the sources: newest frames win, iteration ends on close."""

    def __init__(self, queue_size: int, stats: Counter):
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self._q: asyncio.Queue = asyncio.Queue(queue_size + 1)  # +1: room for the close marker
        self._size = queue_size
        self._stats = stats
        self._closed = False

    def put(self, frame: list[BearingMeasurement]) -> None:
        if self._closed:
            return
        while self._q.qsize() >= self._size:
            self._q.get_nowait()
            self._stats["overflow"] += 1
        self._q.put_nowait(frame)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._q.put_nowait(_CLOSED)

    async def __aiter__(self) -> AsyncIterator[list[BearingMeasurement]]:
        while True:
            frame = await self._q.get()
            if frame is _CLOSED:
                self._q.put_nowait(_CLOSED)  # a second iterator also ends
                return
            yield frame


class _Allowed:
    """Sender allow-list: exact addresses in a set, networks tested only for the rest."""

    def __init__(self, senders):
        nets = [ipaddress.ip_network(a, strict=False) for a in senders]
        self.exact = {str(n.network_address) for n in nets if n.num_addresses == 1}
        self.nets = [n for n in nets if n.num_addresses > 1]
        self.any = not nets

    def __contains__(self, host: str) -> bool:
        if self.any or host in self.exact:
            return True
        if not self.nets:
            return False
        try:
            a = ipaddress.ip_address(host)
        except ValueError:
            return False
        return any(a in n for n in self.nets)


class _Budget:
    """Token buckets (datagrams/s, holding ``burst_s`` seconds): one per proven sender, one
    shared by all others. ``proven`` is bounded (least recently seen evicted)."""

    def __init__(self, rate: float, unproven_rate: float, burst_s: float = 0.5):
        self.rate, self.burst = rate, max(1.0, rate * burst_s)
        self.shared = [max(1.0, unproven_rate * burst_s), None]  # [tokens, last time]
        self.shared_rate, self.shared_burst = unproven_rate, self.shared[0]
        self.proven: OrderedDict = OrderedDict()

    @staticmethod
    def _take(b: list, rate: float, burst: float, now: float) -> bool:
        tokens = burst if b[1] is None else min(burst, b[0] + (now - b[1]) * rate)
        b[1] = now
        if tokens < 1.0:
            b[0] = tokens
            return False
        b[0] = tokens - 1.0
        return True

    def allow(self, sender, now: float) -> bool:
        b = self.proven.get(sender)
        if b is not None:
            return self._take(b, self.rate, self.burst, now)
        return self._take(self.shared, self.shared_rate, self.shared_burst, now)

    def prove(self, sender, now: float) -> None:
        if sender in self.proven:
            self.proven.move_to_end(sender)
            return
        self.proven[sender] = [self.burst, now]
        if len(self.proven) > MAX_SENDERS:
            self.proven.popitem(last=False)


class UdpBearingSource:
    """Wire-format datagrams (docs/bearings.md) on ``bind_host:port`` (``bind_host`` None:
    ``security.host``, loopback by default; port 0: any free port, read ``port`` after ``start``).

    ``observer_id``: keep only this observer's frames ("wrong_observer"); ``neighbours``: reject
    bearings to other ids ("unknown_neighbour"); ``max_age_s`` / ``max_future_s``: reject stale /
    future stamps against the receive time (use the book's limits); None skips a check (the book
    still makes it). ``security``: allow-list, key, replay window (``BearingFeedSecurity``).

    Counters: ``stats`` (datagrams, frames and measurements queued, emptied: frames whose every
    bearing was rejected, overflow, socket_errors, kernel_drops; every datagram is one of frames,
    emptied or a ``rejected_frames`` entry),
    ``rejected_frames`` (reason -> datagrams: ``SOURCE_REASONS`` + ``bearing_wire.FRAME_REASONS``),
    ``rejected_bearings`` (reason -> bearings: ``bearing_wire.BEARING_REASONS``).
    ``last_error``: one line naming the sender, the field and the reason.
    """

    def __init__(self, bind_host: str | None = None, port: int = 0, observer_id: int | None = None, *,
                 neighbours=None, max_age_s: float | None = None, max_future_s: float | None = None,
                 unit_tol: float = 1e-3, security: BearingFeedSecurity | None = None, queue_size: int = 64):
        self.security = security or BearingFeedSecurity()
        self.bind_host = bind_host if bind_host is not None else self.security.host
        self._port = int(port)
        self.observer_id = observer_id
        self.neighbours = None if neighbours is None else tuple(int(a) for a in neighbours)
        self.max_age_s, self.max_future_s, self.unit_tol = max_age_s, max_future_s, unit_tol
        self._key = self.security.load_key()  # KeyFileError (naming the file) here, at construction
        self._allowed = _Allowed(self.security.allowed_senders)
        self._budget = _Budget(self.security.sender_rate_hz, self.security.unproven_rate_hz)
        self._last_seq: OrderedDict = OrderedDict()  # sender host -> last accepted seq
        self.stats: Counter = Counter()
        self.rejected_frames: Counter = Counter()
        self.rejected_bearings: Counter = Counter()
        self.last_error: str | None = None
        self._queue_size = queue_size
        self._queue: FrameQueue | None = None
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._rest: asyncio.TimerHandle | None = None
        self._lanes: OrderedDict = OrderedDict()  # proven sender -> its connected socket
        self._drops: dict = {}  # socket inode -> kernel drop count (kept after a lane closes)
        self._drops_t = -math.inf
        self._lane_inodes: set = set()

    @classmethod
    def for_drone(cls, cfg, security: BearingFeedSecurity | None = None) -> "UdpBearingSource":
        """The feed of one drone config: its port, observer id, neighbours and the book's limits.
        ``security``: default ``cfg.bearing_security`` (the config's, key path absolute)."""
        b = cfg.bearings
        sec = security or cfg.bearing_security or BearingFeedSecurity(host=b.host)
        return cls(sec.host, b.port, observer_id=cfg.vehicle.id, neighbours=cfg.neighbours,
                   max_age_s=b.max_age_s, max_future_s=b.max_future_s, security=sec)

    @property
    def port(self) -> int:
        if self._sock is not None:
            return self._sock.getsockname()[1]
        return self._port

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected_frames.values()) + sum(self.rejected_bearings.values())

    def _socket(self, port: int, peer=None) -> socket.socket:
        family = socket.AF_INET6 if ":" in self.bind_host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF if peer is None else LANE_RCVBUF)
            if hasattr(socket, "SO_REUSEPORT"):  # lanes: connected sockets on the same port
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            enable_arrival_stamps(sock)
            sock.bind((self.bind_host, port))
            if peer is not None:
                sock.connect(peer)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        return sock

    async def start(self) -> None:
        if self._sock is not None:
            return
        self._queue = FrameQueue(self._queue_size, self.stats)
        self._sock = self._socket(self._port)
        self._loop = asyncio.get_running_loop()
        self._rearm()

    def _rearm(self) -> None:
        if self._sock is not None:
            self._loop.add_reader(self._sock.fileno(), self._readable)

    def _readable(self) -> None:
        """Drain, then rest DRAIN_INTERVAL_S before listening again. A wake-up of the event loop
        costs more than reading and rejecting a datagram, so a flood arriving one datagram at a
        time is read in batches; a lone camera frame is still read as soon as it arrives."""
        self._loop.remove_reader(self._sock.fileno())
        self._drain(self._sock)
        self._rest = self._loop.call_later(DRAIN_INTERVAL_S, self._rearm)

    def _open_lane(self, peer) -> None:
        """A socket of its own for a proven sender: connected to it and bound to the same port
        (SO_REUSEPORT), the kernel delivers that sender's datagrams there, into their own
        buffer, so no flood from another socket can delay or drop them (Linux: a connected
        socket wins the lookup over the unconnected one)."""
        try:
            lane = self._socket(self.port, peer)
        except OSError as exc:
            self.stats["lane_errors"] += 1
            self.last_error = f"{peer[0]}:{peer[1]}: no lane ({exc})"
            return
        self._lanes[peer] = lane
        self._loop.add_reader(lane.fileno(), self._drain, lane)
        self.stats["lanes"] = len(self._lanes)
        if len(self._lanes) > MAX_LANES:
            _, old = self._lanes.popitem(last=False)
            self._close_socket(old)

    def _close_socket(self, sock: socket.socket) -> None:
        self._loop.remove_reader(sock.fileno())
        sock.close()

    async def close(self) -> None:
        if self._sock is not None:
            self.refresh_kernel_drops()
            if self._rest is not None:
                self._rest.cancel()
            for lane in self._lanes.values():
                self._close_socket(lane)
            self._lanes.clear()
            self._close_socket(self._sock)
            self._sock = None
        if self._queue is not None:
            self._queue.close()

    async def __aenter__(self) -> "UdpBearingSource":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    def __aiter__(self) -> AsyncIterator[list[BearingMeasurement]]:
        if self._queue is None:
            raise RuntimeError("UdpBearingSource: call start() before iterating")
        return self._queue.__aiter__()

    def _drain(self, sock: socket.socket) -> None:
        """Read up to DRAIN_BATCH datagrams (the next wake-up reads the rest)."""
        now = clock.now()
        if now - self._drops_t > KERNEL_DROPS_EVERY_S:
            self._drops_t = now
            self.refresh_kernel_drops()
        _, err = drain(sock, DRAIN_BATCH, self._arrived, MAX_DATAGRAM + 1)
        if err is not None:
            self.stats["socket_errors"] += 1

    def _arrived(self, data: bytes, addr, arrival: float | None) -> None:
        self.datagram(data, addr, arrival if arrival is not None else clock.now())

    def refresh_kernel_drops(self) -> int:
        """``stats["kernel_drops"]``: datagrams the kernel dropped on a full receive buffer, over
        this feed's sockets, ``stats["lane_kernel_drops"]`` those of the lanes (proven senders)
        (Linux ``/proc/net/udp``; elsewhere 0)."""
        lanes = {str(os.fstat(s.fileno()).st_ino) for s in self._lanes.values()}
        self._lane_inodes |= lanes
        inodes = lanes | ({str(os.fstat(self._sock.fileno()).st_ino)} if self._sock is not None else set())
        for table in ("/proc/net/udp", "/proc/net/udp6"):
            try:
                with open(table) as f:
                    next(f)
                    for line in f:
                        col = line.split()
                        if len(col) > 12 and col[9] in inodes:
                            self._drops[col[9]] = int(col[12])
            except (OSError, ValueError, StopIteration):
                pass
        self.stats["kernel_drops"] = sum(self._drops.values())
        self.stats["lane_kernel_drops"] = sum(v for k, v in self._drops.items() if k in self._lane_inodes)
        return self.stats["kernel_drops"]

    def _reject(self, reason: str, addr, what: str) -> None:
        self.rejected_frames[reason] += 1
        self.last_error = f"{addr[0]}:{addr[1]}: {what} ({reason})"

    def datagram(self, data: bytes, addr, now: float) -> None:
        """One datagram from ``addr`` that arrived at ``now`` (UNIX s; the kernel's arrival stamp
        when available): check, decode, count, queue."""
        self.stats["datagrams"] += 1
        if addr[0] not in self._allowed:
            return self._reject("not_allowed", addr, "sender is not in bearings.allowed_senders")
        sender = addr[:2]
        if not self._budget.allow(sender, now):
            self.rejected_frames["rate_limited"] += 1  # no last_error: the cheapest path, taken by floods
            return
        signed = data[:4] == AUTH_MAGIC
        if signed:
            if self._key is None:
                return self._reject("unauthenticated", addr, "authenticated frame but no bearings.key_file")
            if len(data) < 4 + AUTH_TAG or not hmac.compare_digest(
                    data[4:4 + AUTH_TAG], hmac.new(self._key, data[4 + AUTH_TAG:], "sha256").digest()):
                return self._reject("bad_signature", addr, "HMAC does not match this drone's key")
            data = data[4 + AUTH_TAG:]
        elif self.security.require_auth:
            return self._reject("unauthenticated", addr, "frame is not authenticated (bearings.require_auth)")
        try:
            # the sender stamps with this host's system clock: its stamps come onto ours by its step
            wf = decode_frame(data, observer=self.observer_id, neighbours=self.neighbours, now=now,
                              max_age_s=self.max_age_s, max_future_s=self.max_future_s, unit_tol=self.unit_tol,
                              clock_offset=clock.system_step())
        except WireError as exc:
            return self._reject(exc.reason, addr, str(exc))
        except Exception as exc:  # never let one datagram stop the feed
            return self._reject("bad_json", addr, f"undecodable ({type(exc).__name__}: {exc})")
        if signed:  # replay check (the counter advances below, only for a frame that is queued)
            last = self._last_seq.get(addr[0])
            if wf.seq is None:
                return self._reject("replayed", addr, "authenticated frame without seq")
            if last is not None and wf.seq <= last:
                return self._reject("replayed", addr, f"seq {wf.seq} not newer than {last}")
            if abs(now - wf.t) > self.security.replay_window_s:
                return self._reject("replayed", addr, f"t is {now - wf.t:.3f} s from now "
                                                      f"(window {self.security.replay_window_s} s)")
        for r in wf.rejected:
            self.rejected_bearings[r.reason] += 1
        if wf.rejected:
            self.last_error = f"{addr[0]}:{addr[1]}: vehicle {wf.vehicle}: {wf.rejected[0]}"
            if not wf.measurements:
                self.stats["emptied"] += 1  # nothing valid in it: it never reaches the queue
                return
        if signed:  # only a frame that is queued advances its sender's counter
            self._last_seq[addr[0]] = wf.seq
            self._last_seq.move_to_end(addr[0])
            if len(self._last_seq) > MAX_SENDERS:
                self._last_seq.popitem(last=False)
        self._budget.prove(sender, now)
        if self._sock is not None and sender not in self._lanes and hasattr(socket, "SO_REUSEPORT"):
            self._open_lane(sender)
        self.stats["frames"] += 1
        self.stats["measurements"] += len(wf.measurements)
        assert self._queue is not None
        self._queue.put(ArrivedFrame(wf.measurements, now))  # now: the kernel's arrival stamp
