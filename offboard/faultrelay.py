"""A UDP fault-injection relay for one MAVLink link (daemon <-> autopilot or simulator):
loss, latency with jitter, duplication, reordering and blackouts, each direction on its own
seeded random stream. See docs/faults.md.

    FaultSpec   what to inject (frozen, validated)
    FaultModel  the pure part: arrival times in -> (which datagram, delivery time) out, vectorised
    FaultRelay  the asyncio socket part: two UDP endpoints, one FaultModel per direction

``offboard relay --bind HOST:PORT --to HOST:PORT [--loss 0.1 --latency-ms 100 ...]``: datagrams
arriving on --bind go to --to; the replies go back to whoever sent to --bind last (or --peer).
"""

from __future__ import annotations

import argparse
import asyncio
import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FaultSpec:
    """Faults for one direction. Probabilities are per datagram; times in s.

    ``latency_s + jitter_s * N(0, 1)`` (clipped at 0) delays each copy, so jitter alone reorders;
    ``reorder`` holds a datagram back a further ``reorder_s``; ``duplicate`` sends a second copy
    (its own delay); ``blackouts`` ((start, duration), ...) in relay time drop everything."""

    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.03
    blackouts: tuple[tuple[float, float], ...] = ()

    def __post_init__(self):
        for name in ("loss", "duplicate", "reorder"):
            p = getattr(self, name)
            if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
                raise ValueError(f"FaultSpec.{name}: a probability in [0, 1], got {p!r}")
        for name in ("latency_s", "jitter_s", "reorder_s"):
            x = getattr(self, name)
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x >= 0):
                raise ValueError(f"FaultSpec.{name}: a finite time >= 0 s, got {x!r}")
        for b in self.blackouts:
            if len(b) != 2 or not all(math.isfinite(v) for v in b) or b[1] < 0:
                raise ValueError(f"FaultSpec.blackouts: (start_s, duration_s >= 0) pairs, got {b!r}")


class FaultModel:
    """The fault model of one direction, without sockets: ``plan(arrivals)`` says which datagrams
    are delivered when. Seeded, so its statistics are reproducible."""

    def __init__(self, spec: FaultSpec, seed: int = 0):
        self.spec = spec
        self.rng = np.random.default_rng(seed)
        self.blackouts: list[tuple[float, float]] = [(float(s), float(s + d)) for s, d in spec.blackouts]

    def add_blackout(self, start_s: float, duration_s: float) -> None:
        self.blackouts.append((float(start_s), float(start_s + duration_s)))

    def in_blackout(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        if not self.blackouts:
            return np.zeros(t.shape, bool)
        w = np.asarray(self.blackouts)
        return np.any((t[:, None] >= w[None, :, 0]) & (t[:, None] < w[None, :, 1]), axis=1)

    def _delays(self, n: int) -> np.ndarray:
        s = self.spec
        d = s.latency_s + (s.jitter_s * self.rng.standard_normal(n) if s.jitter_s > 0 else 0.0)
        if s.reorder > 0:
            d = d + s.reorder_s * (self.rng.random(n) < s.reorder)
        return np.maximum(d, 0.0) * np.ones(n)

    def plan(self, arrivals) -> tuple[np.ndarray, np.ndarray, dict]:
        """``arrivals`` (n,) relay times -> (index into arrivals, delivery time) of every copy sent,
        sorted by delivery time, and counts {received, blackout, lost, duplicated, sent}."""
        t = np.asarray(arrivals, float).reshape(-1)
        n = t.size
        dark = self.in_blackout(t)
        lost = (self.rng.random(n) < self.spec.loss) & ~dark
        keep = ~(dark | lost)
        dup = keep & (self.rng.random(n) < self.spec.duplicate)
        idx = np.concatenate([np.flatnonzero(keep), np.flatnonzero(dup)])
        at = t[idx] + self._delays(idx.size)
        order = np.argsort(at, kind="stable")
        counts = {"received": n, "blackout": int(dark.sum()), "lost": int(lost.sum()),
                  "duplicated": int(dup.sum()), "sent": int(idx.size)}
        return idx[order], at[order], counts


@dataclass
class DirectionStats:
    received: int = 0
    blackout: int = 0
    lost: int = 0
    duplicated: int = 0
    sent: int = 0
    max_gap_s: float = 0.0  # longest time between two arrivals (0 until two arrived)
    last_arrival: float | None = None
    gaps: list = field(default_factory=list)  # (arrival time, gap) of gaps > 0.1 s

    def add(self, counts: dict, t: float) -> None:
        for k, v in counts.items():
            setattr(self, k, getattr(self, k) + v)
        if self.last_arrival is not None:
            gap = t - self.last_arrival
            self.max_gap_s = max(self.max_gap_s, gap)
            if gap > 0.1:
                self.gaps.append((t, gap))
        self.last_arrival = t

    def as_dict(self) -> dict:
        return {"received": self.received, "blackout": self.blackout, "lost": self.lost,
                "duplicated": self.duplicated, "sent": self.sent, "max_gap_s": round(self.max_gap_s, 4)}


class FaultRelay:
    """Relay one UDP link with faults. ``bind``: the address the first peer sends to (for the
    built-in simulator: the vehicle's offboard client port); ``to``: where its datagrams go (the
    daemon's ``udpin`` port). Datagrams back from ``to`` go to ``peer`` or, if None, to the
    last sender on ``bind``. ``forward`` faults bind -> to, ``backward`` to -> bind."""

    def __init__(self, bind: tuple[str, int], to: tuple[str, int], *, forward: FaultSpec | None = None,
                 backward: FaultSpec | None = None, peer: tuple[str, int] | None = None, seed: int = 0):
        self.bind, self.to, self.peer = bind, to, peer
        self._learn = peer is None  # reply to the latest sender on ``bind`` unless ``peer`` was given
        self.models = {"forward": FaultModel(forward or FaultSpec(), seed),
                       "backward": FaultModel(backward or FaultSpec(), seed + 1)}
        self.stats = {"forward": DirectionStats(), "backward": DirectionStats()}
        self._t0 = 0.0
        self._loop = None
        self._a = self._b = None

    @property
    def now(self) -> float:
        """Relay time, s since start (the blackout clock)."""
        return self._loop.time() - self._t0

    def blackout(self, duration_s: float, start_s: float | None = None) -> None:
        """Drop everything, both ways, for ``duration_s`` from ``start_s`` (default: now)."""
        start = self.now if start_s is None else start_s
        for m in self.models.values():
            m.add_blackout(start, duration_s)

    async def start(self) -> FaultRelay:
        self._loop = asyncio.get_running_loop()
        self._t0 = self._loop.time()
        relay = self

        class Side(asyncio.DatagramProtocol):
            def __init__(self, direction):
                self.direction = direction

            def datagram_received(self, data, addr):
                relay._received(self.direction, data, addr)

        self._a, _ = await self._loop.create_datagram_endpoint(lambda: Side("forward"), local_addr=self.bind)
        self._b, _ = await self._loop.create_datagram_endpoint(lambda: Side("backward"), local_addr=(self.to[0], 0))
        self.bind = self._a.get_extra_info("sockname")[:2]
        return self

    def _received(self, direction: str, data: bytes, addr) -> None:
        if direction == "forward":
            if self._learn:
                self.peer = addr
            out, dest = self._b, self.to
        else:
            if addr[1] != self.to[1]:
                return  # only the far end's datagrams are relayed back
            if self.peer is None:
                return  # nobody to send to yet
            out, dest = self._a, self.peer
        t = self.now
        idx, at, counts = self.models[direction].plan(np.array([t]))
        self.stats[direction].add(counts, t)
        for when in at:
            delay = when - t
            if delay <= 0:
                out.sendto(data, dest)
            else:
                self._loop.call_later(delay, self._send_late, out, data, dest)

    @staticmethod
    def _send_late(out, data, dest) -> None:
        if not out.is_closing():
            out.sendto(data, dest)

    def counts(self) -> dict:
        return {k: s.as_dict() for k, s in self.stats.items()}

    def close(self) -> None:
        for t in (self._a, self._b):
            if t is not None:
                t.close()

    async def __aenter__(self) -> FaultRelay:
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------- command line

def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)


def _blackout(text: str) -> tuple[float, float]:
    try:
        start, dur = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START_S:DURATION_S, got {text!r}") from None
    if not (math.isfinite(start) and math.isfinite(dur) and dur >= 0):
        raise argparse.ArgumentTypeError(f"expected START_S:DURATION_S with DURATION_S >= 0, got {text!r}")
    return start, dur


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bind", type=_address, required=True,
                   help="HOST:PORT the autopilot or simulator sends to (built-in simulator: 14540 + offset + k)")
    p.add_argument("--to", type=_address, required=True, help="HOST:PORT of the daemon (its vehicle.url udpin port)")
    p.add_argument("--peer", type=_address, default=None,
                   help="HOST:PORT the daemon's datagrams go to (default: the last sender on --bind)")
    p.add_argument("--loss", type=float, default=0.0, help="probability a datagram is dropped (each way)")
    p.add_argument("--latency-ms", type=float, default=0.0, help="one-way delay, ms")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="delay sigma, ms (reorders by itself)")
    p.add_argument("--duplicate", type=float, default=0.0, help="probability a datagram is sent twice")
    p.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is held back --reorder-ms")
    p.add_argument("--reorder-ms", type=float, default=30.0)
    p.add_argument("--blackout", type=_blackout, action="append", default=[], metavar="START_S:DURATION_S",
                   help="drop everything both ways in this window after the relay starts (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--stats-every", type=float, default=5.0, help="status line period, s (0: never)")


def spec_from_args(args: argparse.Namespace) -> FaultSpec:
    return FaultSpec(loss=args.loss, latency_s=args.latency_ms / 1e3, jitter_s=args.jitter_ms / 1e3,
                     duplicate=args.duplicate, reorder=args.reorder, reorder_s=args.reorder_ms / 1e3,
                     blackouts=tuple(args.blackout))


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    try:
        spec = spec_from_args(args)
    except ValueError as exc:
        print(f"offboard relay: {exc}", file=sys.stderr)
        return 2

    async def main() -> None:
        relay = FaultRelay(args.bind, args.to, forward=spec, backward=spec, peer=args.peer, seed=args.seed)
        try:
            async with relay:
                print(f"relaying {relay.bind[0]}:{relay.bind[1]} <-> {args.to[0]}:{args.to[1]} with {spec}",
                      file=sys.stderr, flush=True)
                loop = asyncio.get_running_loop()
                end = None if args.duration is None else loop.time() + args.duration
                while end is None or loop.time() < end:
                    step = args.stats_every if args.stats_every > 0 else 1.0
                    await asyncio.sleep(step if end is None else max(0.0, min(step, end - loop.time())))
                    if args.stats_every > 0:
                        print(json.dumps(relay.counts()), file=sys.stderr, flush=True)
        finally:
            print(json.dumps(relay.counts()), flush=True)

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        print(f"offboard relay: {exc}", file=sys.stderr)
        return 2
    return 0
