"""Microseconds per piece of one follower's 50 Hz work, scripted without a simulator: the
telemetry receive (one datagram each of LOCAL_POSITION_NED, ATTITUDE_QUATERNION, HEARTBEAT
through the real ``MavlinkLink`` datagram path into ``VehicleState``), one bearing frame (wire
decode, ``BearingBook.ingest`` with its attitude lookup) and one flight tick (``flight.tick``:
snapshot, control law, policy, envelope, setpoint encode + ``sendto`` to a local UDP socket,
flight-record row, Perf), each piece also on its own.

The daemon is the real one (``Daemon`` from ``configs/drones/sim-cube/drone3.yaml``: cube
follower 3, ``ndo_px4``, velocity setpoints, three neighbours, frames in FRD), its vehicle a real
``MavlinkVehicle`` on a real link; only the clock is scripted (a tick every 20 ms of simulated
time, a camera frame per tick, telemetry at 30/30/1 Hz as the simulator sends it).

Figures: per piece, the median over ``--blocks`` blocks of the mean CPU time (``process_time``)
of ``--n`` calls (µs): a busy machine inflates single blocks (caches, frequency), not the figure. The "per 50 Hz tick" line is what
the daemon pays per control period; at 50 Hz, 1 % of a core is 200 µs per tick.

    python benchmarks/daemon_tick.py [--n 500] [--blocks 15] [--root DIR]

Before/after: ``git archive 93fad7b | tar -x -C /tmp/before`` (the tree before issue 12's daemon
work), then ``--root /tmp/before``; the same script measures both.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs/drones/sim-cube/drone3.yaml"


def per_call_us(fn, n: int, blocks: int) -> float:
    means = []
    for _ in range(blocks):
        t = time.process_time()
        for _ in range(n):
            fn()
        means.append((time.process_time() - t) / n * 1e6)
    return statistics.median(means)


class Scene:
    """A follower daemon on a real link, a scripted autopilot and camera."""

    async def open(self, tmp: Path) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        from offboard.config import load_config
        from offboard.core import bearing_wire
        from offboard.core.rotation import from_euler
        from offboard.daemon import Daemon
        from offboard.daemon.flight import Perf
        from offboard.daemon.record import FlightRecord
        from offboard.mavlink.link import MavlinkLink
        from offboard.mavlink.px4 import MavlinkVehicle, custom_mode
        from offboard.safety import Mode

        self.sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sink.bind(("127.0.0.1", 0))
        self.sink.setblocking(False)
        cfg = load_config(str(CONFIG))
        d = Daemon(cfg, log_path=tmp / "v3.csv")
        d.record = FlightRecord(d.log_path, d.header(), d.edge_ids, d.neighbours, d.edges.g_star, cfg.log.rate_hz)
        self.link = await MavlinkLink.open(f"udpout://127.0.0.1:{self.sink.getsockname()[1]}", 1, 191)
        d.vehicle = MavlinkVehicle(self.link, cfg.vehicle.sysid)
        d.vehicle.decode_only_used()
        d.sender = d.vehicle.sender(0.8)
        d.perf = Perf(str(tmp / "perf.json"))
        d.start_at = time.time() - 5.0
        d.sup.to(time.time(), Mode.FLYING, "benchmark")
        self.d, self.cfg = d, cfg
        self.addr = self.link.remote
        ap = mavlink2.MAVLink(None, srcSystem=cfg.vehicle.sysid, srcComponent=1)
        self.ap = ap
        f = cfg.formation
        self.p = np.array([0.0, 0.0, -5.0])
        self.q = from_euler(0.02, -0.01, 0.3)
        self.hb = ap.heartbeat_encode(2, 12, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | 1, custom_mode("OFFBOARD"), 4).pack(ap)
        self.mk_pos = lambda p: ap.local_position_ned_encode(0, *p, 0.1, -0.2, 0.0).pack(ap)
        self.mk_att = lambda q: ap.attitude_quaternion_encode(0, *q, 0.0, 0.0, 0.0).pack(ap)
        # the neighbours' bearings in FRD as the simulator's camera sends them
        ids = list(d.edge_ids)
        pos = {a: np.asarray(f.positions[f.ids.index(a)], float) for a in ids} if hasattr(f, "positions") else {}
        g = []
        for k, a in enumerate(ids):
            x = pos.get(a, np.array([1.0 + k, 2.0 - k, 0.5 * k])) - self.p
            g.append(x / np.linalg.norm(x))
        self.g_ned = np.array(g)
        self.ids = ids
        from offboard.core.rotation import rotate_inverse

        self.g_frd = rotate_inverse(self.q, self.g_ned)
        self.encode_frame = lambda t: bearing_wire.encode(cfg.vehicle.id, t, "frd", ids, self.g_frd, 0.01)
        self.decode = lambda data, now: bearing_wire.decode_frame(
            data, observer=cfg.vehicle.id, neighbours=ids, now=now, max_age_s=cfg.bearings.max_age_s,
            max_future_s=cfg.bearings.max_future_s).measurements
        # telemetry so far: 2 s of attitude at 30 Hz, a position, a HEARTBEAT
        for _ in range(60):
            self.link._on_datagram(self.mk_att(self.q), self.addr)
        self.feed_telemetry()

    def feed_telemetry(self) -> None:
        self.link._on_datagram(self.hb, self.addr)
        self.link._on_datagram(self.mk_pos(self.p), self.addr)
        self.link._on_datagram(self.mk_att(self.q), self.addr)

    def drain(self) -> None:
        while True:
            try:
                self.sink.recv(512)
            except BlockingIOError:
                return

    def close(self) -> None:
        self.d.record.close()
        self.sink.close()


async def measure(n: int, blocks: int) -> dict:
    from offboard.daemon import flight, policy
    from offboard.safety import Mode

    tmp = Path(tempfile.mkdtemp(prefix="daemon_tick_"))
    s = Scene()
    await s.open(tmp)
    d = s.d
    loop = asyncio.get_running_loop()
    out = {}
    try:
        pos, att, hb = s.mk_pos(s.p), s.mk_att(s.q), s.hb
        out["rx LOCAL_POSITION_NED"] = per_call_us(lambda: s.link._on_datagram(pos, s.addr), n, blocks)
        out["rx ATTITUDE_QUATERNION"] = per_call_us(lambda: s.link._on_datagram(att, s.addr), n, blocks)
        out["rx HEARTBEAT"] = per_call_us(lambda: s.link._on_datagram(hb, s.addr), n, blocks)
        s.feed_telemetry()  # an attitude sample around the frame's stamp
        data = s.encode_frame(time.time() - 0.03)
        ms = s.decode(data, time.time())
        assert len(ms) == len(s.ids), "benchmark frame not decoded"
        out["bearing wire decode"] = per_call_us(lambda: s.decode(data, time.time()), n, blocks)
        hist = d.vehicle.attitude
        ts = np.array([m.timestamp for m in ms])
        out["  of ingest: AttitudeHistory.at_many"] = per_call_us(lambda: hist.at_many(ts), n, blocks)

        s.feed_telemetry()
        t_in = time.time()
        ms = s.decode(s.encode_frame(t_in - 0.03), t_in)

        def ingest():
            rep = d.book.ingest(ms, t_in, hist)
            assert rep.accepted == len(ms)
        out["BearingBook.ingest"] = per_call_us(ingest, n, blocks)
        now = time.time()
        out["BearingBook.snapshot"] = per_call_us(lambda: d.book.snapshot(now), n, blocks)

        p, v = d.position()
        snap = d.book.snapshot(now)
        v0 = s.cfg.reference.v0(5.0)
        z = np.zeros((1, 3))
        d.ctrl.reset(None)
        out["control law step (P1)"] = per_call_us(
            lambda: d.ctrl.step(0.02, snap.g, snap.valid, v[None], z, z, age=snap.age), n, blocks)
        vc = np.asarray(d.ctrl.velocity_command)[0]
        u = np.zeros(3)
        x = policy.Situation(Mode.FLYING, p, v, 0.02, d.hold_point, u=u, velocity_command=vc)
        out["policy.decide"] = per_call_us(lambda: policy.decide(d.policy, x, policy.State()), n, blocks)
        sp, _ = policy.decide(d.policy, x, policy.State())
        out["Envelope.apply (inside, unsaturated)"] = per_call_us(lambda: d.envelope.apply(sp, p, v), n, blocks)
        big = type(sp).vel(np.array([9.0, -4.0, 3.0]))
        out["Envelope.apply (saturated)"] = per_call_us(lambda: d.envelope.apply(big, p, v), n, blocks)
        safe, _ = d.envelope.apply(sp, p, v)
        clock = [time.monotonic()]

        def send():
            clock[0] += 1e-6
            d.sender.send(safe, clock[0])
        d.sender.clock = lambda: clock[0]
        out["SetpointSender.send (encode + sendto)"] = per_call_us(send, n, blocks)
        s.drain()
        d.sender.clock = time.monotonic
        d.sender.last_time = None
        extra = (v0, None, np.zeros(3))
        out["flight record row"] = per_call_us(lambda: d.row(now, 5.0, snap, safe, extra), n, blocks)
        d.record.flush()
        out["Perf.frame_in + setpoint_out"] = per_call_us(
            lambda: (d.perf.frame_in(now), d.perf.setpoint_out(now, True)), n, blocks)

        # the whole tick, and the whole 50 Hz period's work, with the scripted clock moving on
        state = {"mono": loop.time(), "k": 0}

        def one_tick(fresh: bool = True):
            state["mono"] += 0.02
            t = time.time()
            if fresh:  # the tick alone: keep the held bearings fresh (FLYING, not HOLD_BEARINGS)
                d.book._t[:] = t - 0.03
            flight.tick(d, state["mono"], t, t - d.start_at)
        d.loop_state.last_tick = None
        out["flight.tick (whole)"] = per_call_us(one_tick, n, blocks)
        s.drain()

        def period():
            state["k"] += 1
            k = state["k"]
            link = s.link
            link._on_datagram(pos, s.addr)
            link._on_datagram(att, s.addr)
            if k % 50 == 0:
                link._on_datagram(hb, s.addr)
            t = time.time()
            frame = s.decode(s.encode_frame(t - 0.03), t)
            if d.perf is not None:
                d.perf.frame_in(t)
            d.book.ingest(frame, t, hist)
            one_tick(False)
            if k % 16 == 0:
                s.drain()
        enc = per_call_us(lambda: s.encode_frame(time.time()), n, blocks)
        out["per 50 Hz period: telemetry + frame + tick"] = per_call_us(period, n, blocks) - enc
        d.record.flush()
    finally:
        s.close()
        await s.link.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=500, help="calls per block")
    ap.add_argument("--blocks", type=int, default=15)
    ap.add_argument("--root", type=Path, default=ROOT,
                    help="the source tree to measure (e.g. an older commit: git archive REV | tar -x -C DIR)")
    a = ap.parse_args()
    sys.path.insert(0, str(a.root.resolve()))
    print(f"tree: {a.root.resolve()}")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} (1 min) at start")
    out = asyncio.run(measure(a.n, a.blocks))
    for name, us in out.items():
        print(f"  {name:<48} {us:8.1f} µs")
    per = out["per 50 Hz period: telemetry + frame + tick"]
    print(f"per 50 Hz period {per:.0f} µs = {per * 50 / 1e4:.2f} % of a core (target 2 %: 400 µs), "
          f"law excluded {per - out['control law step (P1)']:.0f} µs; load average {os.getloadavg()[0]:.2f} at end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
