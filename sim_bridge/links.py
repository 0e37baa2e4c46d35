"""The simulator's MAVLink UDP links. Per vehicle k two links, as PX4 SITL: offboard (binds
PortPlan.vehicle_offboard(k), sends to client_offboard(k)) and GCS (binds vehicle_gcs(k), sends to
gcs()). Each link answers the client that last addressed this vehicle (a frame with target_system =
its sysid and component 0 or 1, or a client's HEARTBEAT: GCS, onboard controller or no autopilot);
frames for other systems, other vehicles' HEARTBEATs and garbage never move it (counted as
``peer_refused`` when they come from another address). It falls back to the default remote after
``peer_timeout_s`` of silence from the peer. (PX4 SITL locks onto the sender of the first datagram
it gets, garbage included, for the rest of its run: mavlink_receiver.cpp, set_client_source_initialized;
a client on the default port sees no difference.)
Datagrams are handled in the protocol callbacks; no threads, no polling.
"""

from __future__ import annotations



import asyncio
import logging
import math
import socket
import time
from collections import Counter

from pymavlink.dialects.v20 import common as mavlink2

from offboard import signing
from sim_bridge.framing import decode_set_position_target_local_ned

log = logging.getLogger("sim_bridge.links")

AUTOPILOT_COMPONENT = 1
OFFBOARD_LINK, GCS_LINK = 0, 1
MAX_DATAGRAM = 1400  # bytes of MAVLink frames batched into one telemetry datagram (below a 1500 MTU)
CRC_EXTRA = {mid: cls.crc_extra for mid, cls in mavlink2.mavlink_map.items()}
_CLIENT_TYPES = (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER)
BROADCAST_OK = ("COMMAND_LONG", "COMMAND_INT")  # the messages PX4 also takes with target_system 0


def addressed(k: int, target_system: int, target_component: int, broadcast_ok: bool) -> bool:
    """Whether a frame with these targets is for vehicle index ``k`` (system id k + 1)."""
    return ((target_system == k + 1 or (broadcast_ok and target_system == 0))
            and target_component in (0, AUTOPILOT_COMPONENT))


class _VerifyingMAVLink(mavlink2.MAVLink):
    """pymavlink's parser with offboard.signing's verify (signature before timestamp, reasons counted)."""

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        return signing.check_signature(self, msgbuf, srcSystem, srcComponent)


class Link(asyncio.DatagramProtocol):
    """One MAVLink UDP link of one vehicle: a transmit codec (sysid k+1, compid 1), a receive
    parser reset per datagram (a datagram is a unit: a truncated frame never merges into the next),
    and the peer-following remote address. Received messages go to ``dispatcher.handle(link, msg)``;
    a datagram that is exactly one SET_POSITION_TARGET_LOCAL_NED frame takes the fast path
    (sim_bridge.framing, no pymavlink) to ``dispatcher.handle_setpoint(link, fields...)``.

    With ``signing_key`` (32 bytes) the link signs everything it sends (the fast-path telemetry
    frames signed after encoding, ``signing.sign_frame``) and accepts only signed frames with a
    good signature and a new timestamp: the setpoint fast path is off (every frame is verified by
    the pymavlink parser); rejections are counted as ``sig_<reason>`` and logged once per reason."""

    def __init__(self, dispatcher, k: int, kind: int, default_remote: tuple[str, int], counters: Counter,
                 peer_timeout_s: float = 3.0, signing_key: bytes | None = None, link_id: int = 0):
        self.dispatcher = dispatcher
        self.peer_timeout_s = float(peer_timeout_s)
        self.k = k
        self.kind = kind
        self.default_remote = default_remote
        self.peer: tuple[str, int] | None = None
        self.peer_seen = -math.inf
        self.transport: asyncio.DatagramTransport | None = None
        self.mav = mavlink2.MAVLink(self, srcSystem=k + 1, srcComponent=AUTOPILOT_COMPONENT)
        self.parser = _VerifyingMAVLink(None, srcSystem=k + 1, srcComponent=AUTOPILOT_COMPONENT)
        self.parser.robust_parsing = True
        self.signed = signing_key is not None
        if self.signed:
            signing.configure(self.mav.signing, signing_key, link_id)
            self.parser.signing = self.mav.signing  # one state, as one pymavlink object or PX4's channel:
            # a peer's newer timestamp moves ours forward, so we never fall a minute behind it
        self._rejected_total = 0
        self._seen: Counter = Counter()
        self._logged_reasons: set[str] = set()
        self.counters: Counter = counters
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
        if data[:1] == b"\xfd" and not self.signed:
            fast = decode_set_position_target_local_ned(data)
            if fast is not None:  # the hot path: one valid setpoint frame, decoded without pymavlink
                f = fast[2]
                self.counters["frames"] += 1
                self._follow(addr, addressed(self.k, f[13], f[14], False))
                try:
                    self.dispatcher.handle_setpoint(self, f[13], f[14], f[15], f[12], f[1], f[2], f[3], f[4],
                                                    f[5], f[6], f[7], f[8], f[9], f[10], f[11])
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
                    if not (self.signed and self._count_rejections(addr)):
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
        rejected = self.signed and self._count_rejections(addr)
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if not (rejected and "signature" in str(getattr(m, "reason", ""))):
                    self.counters["bad_frames"] += 1
                continue
            self.counters["frames"] += 1
            self._follow(addr, self._addresses_me(m))
            try:
                self.dispatcher.handle(self, m)
            except Exception:
                self.counters["handler_errors"] += 1
                log.exception("vehicle %d: error handling %s", self.k + 1, m.get_type())

    def _addresses_me(self, m) -> bool:
        """A frame a client of this vehicle sends: addressed to it, or a client's HEARTBEAT."""
        target = getattr(m, "target_system", None)
        if target is not None:
            return addressed(self.k, target, getattr(m, "target_component", 0), m.get_type() in BROADCAST_OK)
        return m.get_type() == "HEARTBEAT" and (m.type in _CLIENT_TYPES
                                                or m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID)

    def _follow(self, addr, addresses_me: bool) -> None:
        peer = (addr[0], addr[1])
        if peer == self.peer or addresses_me:
            self.peer = peer
            self.peer_seen = time.monotonic()
        else:
            self.counters["peer_refused"] += 1

    def _count_rejections(self, addr) -> bool:
        """Signing rejections since the last call added to the vehicle's ``sig_<reason>`` counters
        (shared by its two links); True if any. Each reason is logged once per link."""
        rej = self.parser.signing.rejected
        total = sum(rej.values())
        if total == self._rejected_total:
            return False
        self._rejected_total = total
        for reason in signing.REASONS:
            new = rej[reason] - self._seen[reason]
            if not new:
                continue
            self._seen[reason] = rej[reason]
            self.counters[f"sig_{reason}"] += new
            if reason not in self._logged_reasons:
                self._logged_reasons.add(reason)
                log.warning("vehicle %d: rejected a MAVLink frame from %s:%s: %s (signing on; counted as "
                            "sig_%s, not logged again)", self.k + 1, addr[0], addr[1], reason, reason)
        return True

    def error_received(self, exc) -> None:  # e.g. ICMP port unreachable from a closed client
        self.counters["send_errors"] += 1

    # -- file-like for the transmit codec --------------------------------------------------------
    def remote(self) -> tuple[str, int]:
        if self.peer is not None and time.monotonic() - self.peer_seen < self.peer_timeout_s:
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
        if self.signed:  # same bytes as pymavlink's signed pack: flag, CRC again, link id, timestamp, signature
            sg = mav.signing
            frames = [signing.sign_frame(f, sg, CRC_EXTRA[f[7] | f[8] << 8 | f[9] << 16]) for f in frames]
        data = b"".join(frames)
        mav.seq = (mav.seq + n) % 256
        mav.total_packets_sent += n
        mav.total_bytes_sent += len(data)
        self.counters["sent"] += n
        if len(data) <= MAX_DATAGRAM:  # the common case: a tick's frames for this link fit one datagram
            self._send_datagram(data)
            return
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
