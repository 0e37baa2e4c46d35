"""UDP receive with the kernel's arrival stamp (Linux SO_TIMESTAMPNS), shared by the MAVLink link
and the bearing feed: a datagram is judged (and its telemetry stamped) when it arrived, not when
a busy daemon got round to reading it."""

from __future__ import annotations

import socket
import sys

from .core import clock

# SO_TIMESTAMPNS = SCM_TIMESTAMPNS = 35 on Linux; None elsewhere (no stamps: the reader's clock)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
MAX_DATAGRAM = 65535


def enable_arrival_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp every datagram ``sock`` receives; False where it cannot."""
    if SO_TIMESTAMPNS is None:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def recv_stamped(sock: socket.socket, bufsize: int = MAX_DATAGRAM) -> tuple[bytes, tuple, float | None]:
    """One datagram of a non-blocking ``sock``: (data, sender address, arrival on
    ``offboard.core.clock`` or None when the kernel gave no stamp). Raises BlockingIOError when
    none is waiting, OSError as recvmsg."""
    data, anc, _, addr = sock.recvmsg(bufsize, 64)
    for level, kind, value in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= 16:
            return data, addr, clock.from_kernel(int.from_bytes(value[:8], "little", signed=True)
                                                 + int.from_bytes(value[8:16], "little", signed=True) * 1e-9)
    return data, addr, None


def drain(sock: socket.socket, limit: int, handle, bufsize: int = MAX_DATAGRAM) -> tuple[int, OSError | None]:
    """Hand up to ``limit`` datagrams waiting on non-blocking ``sock`` to ``handle(data, addr,
    arrival)``; returns (how many, the OSError that stopped the reading or None)."""
    n = 0
    while n < limit:
        try:
            data, addr, arrival = recv_stamped(sock, bufsize)
        except (BlockingIOError, InterruptedError):
            return n, None
        except OSError as e:  # e.g. ICMP port unreachable reported on the socket
            return n, e
        n += 1
        handle(data, addr, arrival)
    return n, None
