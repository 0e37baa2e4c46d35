"""MAVLink 2 signing shared by the daemon's link and the simulator (no pymavlink import here, so
sim_bridge may use it): the key file, the persisted timestamp store, signature verification with
the rejection counted by reason, and signing of frames encoded without pymavlink (the simulator's
fast telemetry path). The pymavlink wiring is in offboard/mavlink/signing.py; docs/mavlink.md "Signing".

A MAVLink 2 signed frame: the incompat flag 0x01 in header byte 2, then after the CRC
``link_id (1) + timestamp (6, little endian, 10 us units since 2015-01-01) + signature (6)``,
signature = ``sha256(key + frame up to and including the timestamp)[:6]``.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
import struct
import time
from collections import Counter
from pathlib import Path

from fastcrc.crc16 import mcrf4xx

SIGNING_EPOCH = 1420070400  # MAVLink signing timestamps count 10 us units from 2015-01-01
UNITS_PER_S = 100_000
KEY_BYTES = 32
REASONS = ("unsigned", "wrong_key", "replayed", "old")  # why a frame was rejected
NEW_STREAM_WINDOW = 6000 * 1000  # a new stream more than 60 s behind our timestamp is rejected (as pymavlink)
RESTART_MARGIN = 10 * UNITS_PER_S  # persisted + this on start: covers what was sent after the last save
_TS = struct.Struct("<Q")


class KeyFileError(ValueError):
    """A signing key file that is missing, unreadable, too open or malformed (names file and mode)."""


def signing_timestamp(now: float | None = None) -> int:
    """The MAVLink 2 signing timestamp for UNIX time ``now`` (a peer rejects the default 0)."""
    return int(((time.time() if now is None else now) - SIGNING_EPOCH) * UNITS_PER_S)


def read_private_file(path: str | Path, what: str) -> bytes:
    """The bytes of a secret file (``what`` names it in errors: "MAVLink signing key file"). Refuses
    a file that is missing, not regular, not owned by this user or whose mode lets group/other
    access it, naming the file and its mode."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise KeyFileError(f"{what} {p}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{what} {p}: not a regular file")
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise KeyFileError(f"{what} {p}: owned by uid {st.st_uid}, not by this user (uid {os.getuid()})")
    if st.st_mode & 0o077:
        raise KeyFileError(f"{what} {p}: mode {stat.S_IMODE(st.st_mode):04o} lets group/other "
                           f"access it; run chmod 600 {p}")
    try:
        return p.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{what} {p}: {exc.strerror}") from None


def load_key(path: str | Path) -> bytes:
    """The 32-byte key in ``path``: 64 hex digits (one line) or 32 raw bytes (read_private_file's checks)."""
    p = Path(path)
    data = read_private_file(p, "MAVLink signing key file")
    if len(data) == KEY_BYTES:
        return data
    try:
        key = bytes.fromhex(data.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"MAVLink signing key file {p}: must hold a 32-byte key as 64 hex digits or 32 raw "
                           f"bytes ({len(data)} bytes found); make one with "
                           f"python -m offboard.mavlink.signing --new-key {p}")
    return key


def write_new_key(path: str | Path) -> bytes:
    """A fresh random key written to ``path`` as 64 hex digits, mode 0600; never overwrites."""
    key = secrets.token_bytes(KEY_BYTES)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key


class TimestampStore:
    """The signing timestamp persisted across restarts in a small file (written atomically, mode
    0600). ``initial()`` = max(clock, persisted + RESTART_MARGIN): a restart never reuses a
    timestamp, even with a clock that went back (companion computers often have no RTC)."""

    def __init__(self, path: str | Path, margin: int = RESTART_MARGIN):
        self.path = Path(path)
        self.margin = int(margin)
        self.saved: int | None = None

    def load(self) -> int | None:
        try:
            text = self.path.read_text("ascii").strip()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise KeyFileError(f"MAVLink signing timestamp file {self.path}: {exc.strerror}") from None
        try:
            return int(text)
        except ValueError:
            raise KeyFileError(f"MAVLink signing timestamp file {self.path}: not an integer ({text[:40]!r})") from None

    def initial(self, now: float | None = None) -> int:
        persisted = self.load()
        clock = signing_timestamp(now)
        return clock if persisted is None else max(clock, persisted + self.margin)

    def save(self, timestamp: int) -> None:
        """Write ``timestamp`` (skipped if unchanged) via a temporary file and ``os.replace``."""
        timestamp = int(timestamp)
        if timestamp == self.saved:
            return
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(f"{timestamp}\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self.saved = timestamp


def verify(signing, msgbuf, src_system: int, src_component: int) -> str | None:
    """Check a signed frame against pymavlink's ``MAVLinkSigning`` state ``signing``: None if good
    (the stream's timestamp then advances), else the reason: ``wrong_key`` (signature does not
    match), ``replayed`` (timestamp not newer than the stream's last), ``old`` (a new stream more
    than a minute behind both our timestamp and the clock). The signature is checked first, so a forged frame never moves a stream."""
    h = hashlib.sha256(signing.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != msgbuf[-6:]:
        return "wrong_key"
    timestamp = _TS.unpack(bytes(msgbuf[-12:-6]) + b"\0\0")[0]
    key = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(key)
    if last is not None and timestamp <= last:
        return "replayed"
    if last is None and timestamp + NEW_STREAM_WINDOW < min(signing.timestamp, signing_timestamp()):
        return "old"  # min with the clock: a persisted timestamp ahead of the clock must not lock a peer out
    signing.stream_timestamps[key] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return None


def configure(signing, key: bytes, link_id: int = 0, timestamp: int | None = None,
              accept_unsigned_ids=frozenset()) -> None:
    """Turn signing on in a pymavlink ``MAVLinkSigning``: sign outgoing, verify incoming, count
    rejections by reason in ``signing.rejected`` (a Counter over REASONS)."""
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_BYTES:
        raise ValueError(f"MAVLink signing key must be 32 bytes, got "
                         f"{len(key) if isinstance(key, (bytes, bytearray)) else type(key).__name__}")
    if not 0 <= int(link_id) <= 255:
        raise ValueError(f"MAVLink signing link_id must be 0..255, got {link_id}")
    allowed = frozenset(accept_unsigned_ids)
    signing.secret_key = bytes(key)
    signing.link_id = int(link_id)
    signing.timestamp = signing_timestamp() if timestamp is None else int(timestamp)
    signing.sign_outgoing = True
    signing.rejected = Counter()
    signing.last_reason = None

    def allow_unsigned(_mav, msg_id: int) -> bool:
        # pymavlink calls this for an unsigned frame and for a signed one that failed verify()
        reason, signing.last_reason = signing.last_reason or "unsigned", None
        if msg_id in allowed:
            return True
        signing.rejected[reason] += 1
        return False

    signing.allow_unsigned_callback = allow_unsigned


def check_signature(mav, msgbuf, src_system: int, src_component: int) -> bool:
    """The body of a ``MAVLink.check_signature`` override: ``verify`` with the reason recorded."""
    reason = verify(mav.signing, msgbuf, src_system, src_component)
    mav.signing.last_reason = reason
    return reason is None


def rejections(signing) -> dict[str, int]:
    """Rejected frames by reason (zeros included) of a signing state set up by ``configure``."""
    counts = getattr(signing, "rejected", Counter())
    return {r: int(counts[r]) for r in REASONS}


def sign_frame(frame: bytes, signing, crc_extra: int) -> bytes:
    """Sign one unsigned MAVLink 2 frame encoded elsewhere (same bytes as pymavlink would produce
    with ``signing``), advancing ``signing.timestamp`` as pymavlink does."""
    b = bytearray(frame[:-2])
    b[2] |= 0x01
    crc = mcrf4xx(bytes(b[1:]) + bytes((crc_extra,)))
    b += struct.pack("<H", crc)
    b += _TS.pack(signing.link_id | (signing.timestamp << 8))[:7]
    b += hashlib.sha256(signing.secret_key + b).digest()[:6]
    signing.timestamp += 1
    return bytes(b)
