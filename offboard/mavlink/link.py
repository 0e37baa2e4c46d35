"""One MAVLink 2 link: pymavlink's codec over an asyncio datagram endpoint or a serial tty.

No mavutil, no threads: the event loop calls the link's receiver when bytes arrive (the one
receive path the link owns), it parses them with its own ``MAVLink`` object and hands every
message to the subscriber queues. Malformed input is counted in ``stats``, never raised.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import socket
import time
from collections.abc import AsyncIterator, Iterable


from pymavlink.dialects.v20 import common as mavlink2

from .. import signing as _signing
from .. import udp
from ..core import clock
from .url import Endpoint, parse_url

log = logging.getLogger(__name__)

QUEUE_SIZE = 512
DRAIN_BATCH = 256  # datagrams read per ``drain`` at most (a flood must not hold the flight loop)
# A followed autopilot's address moves only after it has been silent this long (PX4 or the simulator
# restarted on another port); while it speaks, a frame with its sysid from elsewhere is refused.
RETARGET_SILENCE_S = 2.0
_NOT_AUTOPILOT_TYPES = (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER)


def is_autopilot_heartbeat(m) -> bool:
    """A HEARTBEAT an autopilot sends (not a ground station's or a companion's)."""
    return (m.get_type() == "HEARTBEAT" and m.type not in _NOT_AUTOPILOT_TYPES
            and m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID)


def rx_time(msg) -> float:
    """UNIX time at which the link received ``msg`` (set on every received message)."""
    return getattr(msg, "_rx_time", float("nan"))


class _MAVLink(mavlink2.MAVLink):
    """pymavlink's codec with one fix: the signature is checked *before* the stream timestamp is
    advanced (pymavlink records the timestamp first, so one forged frame with a future timestamp
    made every genuine frame after it look like a replay); rejections counted by reason."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        return _signing.check_signature(self, msgbuf, srcSystem, srcComponent)


class LinkClosed(ConnectionError):
    """Raised by ``send`` after ``close``."""


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, link: MavlinkLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr) -> None:
        self.link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable
        self.link._stats["rx_errors"] += 1


class _SerialPort:
    """A raw, non-blocking tty driven by loop.add_reader/add_writer (no pyserial)."""

    def __init__(self, link: MavlinkLink, device: str, baud: int) -> None:
        import termios
        import tty

        self.link = link
        self.loop = asyncio.get_running_loop()
        self.fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(self.fd)
            attrs = termios.tcgetattr(self.fd)
            speed = getattr(termios, f"B{baud}", None)
            if speed is None:
                raise ValueError(f"serial {device}: baud rate {baud} not supported by this system")
            attrs[4] = attrs[5] = speed
            attrs[2] |= termios.CLOCAL | termios.CREAD
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except BaseException:
            os.close(self.fd)
            raise
        self.out = bytearray()
        self.loop.add_reader(self.fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return
        except OSError as e:  # EIO when the other end of a pty went away
            self.link._stats["rx_errors"] += 1
            if e.errno == errno.EIO:
                self.loop.remove_reader(self.fd)
            return
        if data:
            self.link._on_stream(data)

    def write(self, data: bytes) -> None:
        if self.out:  # keep order behind what is already queued
            self.out += data
            return
        try:
            n = os.write(self.fd, data)
        except BlockingIOError:
            n = 0
        if n < len(data):
            self.out += data[n:]
            self.loop.add_writer(self.fd, self._writable)

    def _writable(self) -> None:
        try:
            n = os.write(self.fd, self.out)
        except BlockingIOError:
            return
        del self.out[:n]
        if not self.out:
            self.loop.remove_writer(self.fd)

    def close(self) -> None:
        self.loop.remove_reader(self.fd)
        self.loop.remove_writer(self.fd)
        os.close(self.fd)


class MavlinkLink:
    """A MAVLink 2 link to one peer (autopilot or simulator).

    ``udpin``: replies go to the followed autopilot (``follow``): its address is taken from its
    first autopilot HEARTBEAT (its sysid and component, a vehicle type, a real autopilot) and kept;
    frames of other systems never move it, and a frame with its sysid from another address is
    refused (counted ``retarget_refused``, logged once per address) unless the known address has
    been silent for ``RETARGET_SILENCE_S`` and the frame is such a HEARTBEAT (``retargets``).
    Without ``follow``: the last address that sent a valid frame (garbage never steals the link).
    ``udpout``: always to the given remote. ``serial``: the tty.
    """

    def __init__(self, endpoint: Endpoint, mav: mavlink2.MAVLink) -> None:
        self.endpoint = endpoint
        self.mav = mav
        self.remote: tuple | None = (endpoint.host, endpoint.port) if endpoint.scheme == "udpout" else None
        self.peers: dict[int, tuple] = {}  # udpin: sysid -> address it last spoke from
        self.autopilots: dict[int, float] = {}  # sysid -> UNIX time of its last autopilot HEARTBEAT (heard)
        self.followed: dict[int, int] = {}  # sysid -> autopilot component id: only these move ``remote``
        self._peer_seen: dict[int, float] = {}  # followed sysid -> monotonic time it last spoke from peers[sysid]
        self._autopilot_addr: dict[int, tuple] = {}  # sysid -> (address, compid) of its last autopilot HEARTBEAT
        self._refused_logged: set = set()
        self._transport: asyncio.DatagramTransport | None = None
        self._sock: socket.socket | None = None  # the UDP socket under _transport (``drain`` reads it)
        self._batched = False
        self._serial: _SerialPort | None = None
        self._subs: list[tuple[asyncio.Queue, frozenset[str] | None]] = []
        self._listeners: list = []
        self._closed = False
        self.opened = time.monotonic()
        self.rx_by_id: dict[int, int] = {}  # every frame seen, by message id (peeked, parsed or not)
        self.skipped_by_id: dict[int, int] = {}  # frames not decoded (decode_only), by message id
        self._decode: frozenset[int] | None = None  # None: decode every message
        self._skip_listeners: list = []
        self._stats = dict(rx=0, tx=0, rx_bytes=0, tx_bytes=0, datagrams=0, bad_crc=0, parse_errors=0,
                           bad_signature=0, unknown=0, dropped=0, tx_unrouted=0, tx_errors=0, rx_errors=0,
                           listener_errors=0, retargets=0, retarget_refused=0, before_heartbeat=0)

    # ----- opening and closing -----
    @classmethod
    async def open(cls, url: str | Endpoint, source_system: int = 1, source_component: int = 191,
                   signing_key: bytes | None = None, *, link_id: int = 0,
                   accept_unsigned: Iterable[str] = ()) -> MavlinkLink:
        """Open a link. ``signing_key`` (32 bytes) signs everything sent and rejects every
        unsigned, wrong-key or replayed frame except message types in ``accept_unsigned``."""
        ep = url if isinstance(url, Endpoint) else parse_url(url)
        for name, v in (("source_system", source_system), ("source_component", source_component)):
            if not 1 <= int(v) <= 255:
                raise ValueError(f"MavlinkLink: {name} must be 1..255, got {v}")
        mav = _MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        mav.robust_parsing = True  # bad bytes come back as BAD_DATA messages instead of exceptions
        if signing_key is not None:
            setup_signing(mav, signing_key, link_id=link_id, accept_unsigned=accept_unsigned)
        link = cls(ep, mav)
        loop = asyncio.get_running_loop()
        if ep.scheme == "serial":
            link._serial = _SerialPort(link, ep.device, ep.baud)
        else:
            host = ep.host if ep.scheme == "udpin" else "0.0.0.0"
            sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
            try:
                try:  # a telemetry burst must not overflow the default ~200 kB
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                except OSError:
                    pass
                udp.enable_arrival_stamps(sock)
                sock.bind((host, ep.port if ep.scheme == "udpin" else ep.local_port))
                sock.setblocking(False)
                link._transport, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(link), sock=sock)
            except BaseException:
                sock.close()
                raise
            link._sock = sock
        return link

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._transport is not None:
            self._transport.close()
        if self._serial is not None:
            self._serial.close()
        for q, _ in self._subs:  # wake every reader: None means "link closed"
            if q.full():
                q.get_nowait()
            q.put_nowait(None)
        self._subs.clear()

    async def __aenter__(self) -> MavlinkLink:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # ----- receiving in batches -----
    def batch_receive(self, on: bool) -> bool:
        """``on``: the event loop no longer wakes for each datagram; ``drain`` reads what has
        arrived (each message stamped with its kernel arrival time). Off: everything waiting is
        read first, then the loop wakes per datagram again. Returns whether batching is on (a
        serial link never batches)."""
        if self._transport is None or self._sock is None or self._closed:
            self._batched = False
            return False
        if on and not self._batched:
            self._transport.pause_reading()
            self._batched = True
        elif not on and self._batched:
            self.drain()
            self._batched = False
            if not self._transport.is_closing():
                self._transport.resume_reading()
        return self._batched

    def drain(self, limit: int = DRAIN_BATCH) -> int:
        """Read up to ``limit`` waiting datagrams while batching (else nothing); returns how many."""
        if not self._batched:
            return 0
        n, err = udp.drain(self._sock, limit, self._on_datagram)
        if err is not None:  # e.g. ICMP port unreachable after a send to a dead peer
            self._stats["rx_errors"] += 1
            log.debug("MAVLink link %s: receive error %s", self.endpoint, err)
        return n

    @property
    def local_address(self) -> tuple | None:
        return self._transport.get_extra_info("sockname") if self._transport else None

    @property
    def stats(self) -> dict:
        """Counters: rx/tx (messages), rx_bytes/tx_bytes, datagrams, bad_crc, parse_errors,
        bad_signature, unknown (ids not in the dialect), dropped (subscriber queue full),
        tx_unrouted (udpin before any peer spoke), tx_errors, rx_errors; retargets (a followed
        autopilot's address changed), retarget_refused (frames with its sysid from another address,
        dropped), before_heartbeat (its frames before its first HEARTBEAT, dropped); signing counts."""
        s = dict(self._stats)
        if self.mav.signing.secret_key is not None:
            s.update(sig_good=self.mav.signing.goodsig_count, sig_bad=self.mav.signing.badsig_count,
                     sig_rejected_unsigned=self.mav.signing.rejected["unsigned"],
                     **{f"sig_{k}": v for k, v in _signing.rejections(self.mav.signing).items()})
        return s

    # ----- sending -----
    def send(self, msg: mavlink2.MAVLink_message) -> None:
        """Encode (and sign, if a key is set) ``msg`` and send it now. Never blocks."""
        if self._closed:
            raise LinkClosed(f"MAVLink link {self.endpoint} is closed")
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        if self._serial is not None:
            self._serial.write(buf)
        else:
            dest = self._destination(msg)
            if dest is None:
                self._stats["tx_unrouted"] += 1
                return
            try:
                self._transport.sendto(buf, dest)
            except OSError:
                self._stats["tx_errors"] += 1
                return
        self._stats["tx"] += 1
        self._stats["tx_bytes"] += len(buf)

    # ----- receiving -----
    def subscribe(self, type_names: Iterable[str] | None = None, maxsize: int = QUEUE_SIZE) -> asyncio.Queue:
        """A queue receiving every message (or those whose type is in ``type_names``).
        When it is full the oldest message is dropped (counted); ``None`` arrives on close."""
        q: asyncio.Queue = asyncio.Queue(maxsize)
        if self._closed:
            q.put_nowait(None)
            return q
        self._subs.append((q, frozenset(type_names) if type_names is not None else None))
        return q

    def add_listener(self, fn) -> None:
        """Call ``fn(msg)`` synchronously for every received message (state trackers, ACK
        waiters: no task, no queue, nothing dropped). ``fn`` must be quick and must not raise."""
        self._listeners.append(fn)

    def decode_only(self, msg_ids: Iterable[int] | None) -> None:
        """Parse (CRC, signature, fields) only these message ids from now on; other frames are
        counted by id in ``skipped_by_id`` and never reach listeners or queues. None: parse all."""
        self._decode = None if msg_ids is None else frozenset(int(m) for m in msg_ids)

    def follow(self, sysid: int, compid: int = 1) -> None:
        """Route to autopilot ``sysid`` (component ``compid``) only at the address its autopilot
        HEARTBEAT comes from, and take its frames only from there (see the class docstring)."""
        self.followed[int(sysid)] = int(compid)
        known = self.peers.get(sysid)
        if known is not None and self._autopilot_addr.get(sysid) == (known, compid):
            self._peer_seen[sysid] = time.monotonic()  # its HEARTBEAT came before we were told to follow
            if self.endpoint.scheme == "udpin":
                self.remote = known
        else:
            self.peers.pop(sysid, None)  # learnt from an unverified frame: wait for its HEARTBEAT
            if self.endpoint.scheme == "udpin" and len(self.followed) == 1:
                self.remote = None

    def add_skip_listener(self, fn) -> None:
        """Call ``fn(sysid, now)`` for a skipped frame whose sender address is where that sysid's
        last *parsed* (verified) frame came from: link health counts what it did not decode."""
        self._skip_listeners.append(fn)

    def remove_listener(self, fn) -> None:
        # ==, not is: each ``obj.method`` is a new bound-method object (they compare equal)
        self._listeners = [f for f in self._listeners if f != fn]
        self._skip_listeners = [f for f in self._skip_listeners if f != fn]

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self._subs = [(s, f) for s, f in self._subs if s is not q]

    async def messages(self, type_names: Iterable[str] | None = None) -> AsyncIterator[mavlink2.MAVLink_message]:
        """``async for msg in link.messages(): ...`` until the link closes."""
        q = self.subscribe(type_names)
        try:
            while (msg := await q.get()) is not None:
                yield msg
        finally:
            self.unsubscribe(q)

    def _on_datagram(self, data: bytes, addr, arrival: float | None = None) -> None:
        """One datagram from ``addr``; ``arrival``: its kernel receive stamp (on offboard.core.clock), else now."""
        self._stats["datagrams"] += 1
        data = self._peek(data, addr, arrival)
        if not data:
            return
        self._dispatch(self._parse(data), addr, arrival)
        # A datagram carries whole frames: a truncated tail must not poison the next one.
        if self.mav.buf_len():
            self._stats["parse_errors"] += 1
            self._reset_parser()

    def _peek(self, data: bytes, addr, now: float | None = None) -> bytes:
        """Walk the frames of one datagram by their headers alone: count them by message id and,
        with ``decode_only``, drop the unused ones before pymavlink parses (or verifies) anything.
        Bytes that do not look like a frame are handed on whole (the parser counts them)."""
        i, n, keep, kept, skipped = 0, len(data), self._decode, [], False
        rx_by_id = self.rx_by_id
        while i + 8 <= n:
            magic = data[i]
            if magic == 0xFD and i + 12 <= n:
                size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
                msg_id, sysid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16, data[i + 5]
            elif magic == 0xFE:
                size, msg_id, sysid = 8 + data[i + 1], data[i + 5], data[i + 3]
            else:
                break
            if i + size > n:
                break
            rx_by_id[msg_id] = rx_by_id.get(msg_id, 0) + 1
            if keep is None or msg_id in keep:
                kept.append(data[i:i + size])
            else:
                skipped = True
                self.skipped_by_id[msg_id] = self.skipped_by_id.get(msg_id, 0) + 1
                if self._skip_listeners and self.peers.get(sysid) == addr:
                    now = now or clock.now()
                    for fn in self._skip_listeners:
                        fn(sysid, now)
            i += size
        if not skipped:
            return data
        self._stats["rx_bytes"] += n - sum(map(len, kept)) - (n - i)
        return b"".join(kept) + data[i:]

    def _on_stream(self, data: bytes) -> None:
        self._dispatch(self._parse(data))

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _parse(self, data: bytes) -> list:
        self._stats["rx_bytes"] += len(data)
        try:
            return self.mav.parse_buffer(data) or []
        except Exception:  # robust_parsing should prevent this; count it and start afresh
            self._stats["parse_errors"] += 1
            self._reset_parser()
            return []

    def _destination(self, msg) -> tuple | None:
        """udpin: a message addressed to a sysid goes where that sysid spoke from (several PX4
        instances may share one port: SITL instances > 9 all send to 14549); else the last sender."""
        if self.endpoint.scheme == "udpin" and self.peers:
            target = getattr(msg, "target_system", 0)
            if target and target in self.peers:
                return self.peers[target]
        return self.remote

    def _dispatch(self, msgs: list, addr=None, now: float | None = None) -> int:
        good = 0
        now = clock.now() if now is None else now
        for m in msgs:
            name = m.get_type()
            if name == "BAD_DATA":
                reason = str(getattr(m, "reason", ""))
                key = ("bad_crc" if "CRC" in reason else "bad_signature" if "signature" in reason
                       else "parse_errors")
                self._stats[key] += 1
                continue
            if name.startswith("UNKNOWN_"):
                self._stats["unknown"] += 1
                continue
            if addr is not None and not self._route(m, name, addr):
                continue
            good += 1
            self._stats["rx"] += 1
            m._rx_time = now
            if name == "HEARTBEAT" and is_autopilot_heartbeat(m):
                self.autopilots[m.get_srcSystem()] = now
            for fn in self._listeners:
                try:
                    fn(m)
                except Exception:  # a broken listener must not take the link down
                    self._stats["listener_errors"] += 1
                    log.exception("MAVLink listener %r failed on %s", fn, name)
            for q, names in self._subs:
                if names is not None and name not in names:
                    continue
                if q.full():  # keep the newest: a slow reader loses the oldest message
                    q.get_nowait()
                    self._stats["dropped"] += 1
                q.put_nowait(m)
        return good

    def _route(self, m, name: str, addr) -> bool:
        """Learn where ``m``'s sender speaks from; False: a followed sysid from a foreign address
        (the frame is dropped and counted)."""
        src = m.get_srcSystem()
        udpin = self.endpoint.scheme == "udpin"
        autopilot_hb = name == "HEARTBEAT" and is_autopilot_heartbeat(m)
        if autopilot_hb:
            self._autopilot_addr[src] = (addr, m.get_srcComponent())
        want = self.followed.get(src)
        if want is None:  # a system we do not follow: its own replies only, never the stream
            self.peers[src] = addr
            if udpin and not self.followed:
                self.remote = addr
            return True
        known, now = self.peers.get(src), time.monotonic()
        if known == addr:
            self._peer_seen[src] = now
            if udpin:
                self.remote = addr
            return True
        silent = now - self._peer_seen.get(src, -float("inf"))
        if autopilot_hb and m.get_srcComponent() == want and (known is None or silent > RETARGET_SILENCE_S):
            if known is None:
                log.info("MAVLink %s: autopilot sysid %d at %s:%s", self.endpoint, src, *addr[:2])
            else:
                self._stats["retargets"] += 1
                log.warning("MAVLink %s: autopilot sysid %d moved from %s:%s to %s:%s (silent %.1f s)",
                            self.endpoint, src, *known[:2], *addr[:2], silent)
            self.peers[src], self._peer_seen[src] = addr, now
            if udpin:
                self.remote = addr
            return True
        if known is None:
            self._stats["before_heartbeat"] += 1
            return False
        self._stats["retarget_refused"] += 1
        if addr not in self._refused_logged and len(self._refused_logged) < 64:
            self._refused_logged.add(addr)
            log.warning("MAVLink %s: refused %s claiming sysid %d from %s:%s: its autopilot is at %s:%s "
                        "(counted as retarget_refused; not logged again for this address)",
                        self.endpoint, name, src, *addr[:2], *known[:2])
        return False


def setup_signing(mav: mavlink2.MAVLink, key: bytes, *, link_id: int = 0,
                  accept_unsigned: Iterable[str] = (), timestamp: int | None = None) -> None:
    """MAVLink 2 signing on a pymavlink ``MAVLink`` object: sign outgoing, verify incoming."""
    from .signing import setup_signing as setup

    setup(mav, key, link_id=link_id, accept_unsigned=accept_unsigned, timestamp=timestamp)


async def send_heartbeats(link: MavlinkLink, period: float = 1.0) -> None:
    """Our own 1 Hz HEARTBEAT (onboard controller), as MAVSDK sends; run it as a task."""
    while not link.closed:
        link.send(link.mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                            mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE))
        await asyncio.sleep(period)
