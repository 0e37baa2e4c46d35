"""Telemetry senders: the due streams of many links encoded at once (``send_streams``, the
batched fast path of sim_bridge.framing), and PX4 SIH's display link (``TruthLink``). The
pymavlink per-message sender these are checked against lives in tests/test_sim_bridge_fastpath.py.
"""

from __future__ import annotations

import socket
from collections import Counter

import numpy as np

from sim_bridge import telemetry as tm
from sim_bridge.links import AUTOPILOT_COMPONENT


def send_streams(links: np.ndarray, cols: np.ndarray, snap: tm.Snapshot, link_pairs, counters: list[Counter],
                 vehicles) -> None:
    """The due streams (``links`` ascending, ``cols`` ascending per link, as StreamSchedule.due
    gives them; link index 2k + kind of ``link_pairs[k][kind]``): every message type encoded for
    all its links at once, the same bytes, sequence numbers and datagrams as pymavlink's
    ``msg.pack`` one message at a time, each link's frames batched into datagrams."""
    m = len(links)
    starts = np.flatnonzero(np.r_[True, links[1:] != links[:-1]])
    counts = np.diff(np.r_[starts, m])
    run = np.repeat(np.arange(len(starts)), counts)
    used = [link_pairs[li >> 1][li & 1] for li in links[starts].tolist()]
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
            errors = np.array([counters[k]["bad_frames"] + counters[k]["malformed"] for k in kk.tolist()])
        rec = tm.fill(msg_id, enc.payloads(len(idx)), snap, kk, vehicles, errors)
        for i, f in zip(idx.tolist(), enc.frames(rec, seq[idx], kk + 1, AUTOPILOT_COMPONENT)):
            frames[i] = f
    for ln, s, cnt in zip(used, starts.tolist(), counts.tolist()):
        ln.send_frames(frames[s:s + cnt])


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
