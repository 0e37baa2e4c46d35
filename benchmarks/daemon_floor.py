"""The floor under the daemon's CPU: what a Python asyncio process costs that does only the I/O a
daemon must do at its rates, and nothing of the daemon's own work.

This process plays N autopilots and a camera: per receiver, the telemetry the daemon's link gets
from the simulator in ``benchmarks/daemon_cpu.py`` (messages/s by id, pymavlink-encoded) and a
30 Hz bearing frame of 4 bearings (the real wire encoder). Each receiver is a subprocess at one of
these levels:

- ``plain``: no event loop: ``time.sleep`` to each 50 Hz slot and one ``sendto`` of a packed
  SET_POSITION_TARGET_LOCAL_NED (the daemon's encoder);
- ``tick``: the same in an asyncio loop: a drift-free 50 Hz loop that sends one packed SET_POSITION_TARGET_LOCAL_NED (the
  daemon's encoder) and receives nothing;
- ``io``: the same, plus the telemetry and bearing datagrams read and dropped unparsed;
- ``decode``: the same, plus every telemetry datagram through pymavlink's ``parse_buffer`` and
  every bearing frame through ``bearing_wire.decode_frame``;
- ``batched``: ``decode`` with the telemetry read before each tick and each bearing frame
  instead of at each datagram (the daemon's ``vehicle.receive: batched``).

Each receiver measures its own CPU with ``os.times`` over the window; N receivers at once give the
contention of the demo (8 daemons, one simulator, one camera on 2 cores).

    python benchmarks/daemon_floor.py [--n 8] [--duration 20] [--levels tick,io,decode]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# messages/s by id on a daemon's link in flight (benchmarks/daemon_cpu.py, 2026-12-15)
TELEMETRY_HZ = {"LOCAL_POSITION_NED": 30.0, "ATTITUDE_QUATERNION": 30.0, "ATTITUDE": 10.0,
                "EXTENDED_SYS_STATE": 2.0, "HEARTBEAT": 1.0}
CAMERA_HZ = 30.0
RATE_HZ = 50.0
LEVELS = ("plain", "tick", "io", "decode", "batched")


def _free_udp_ports(k: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(k)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


# ---- the receiver (a subprocess)

class _Setpoints:
    """The 50 Hz setpoint stream and the measured window (from 2 s in, after the senders started)."""

    WARMUP = int(2.0 * RATE_HZ)

    def __init__(self, duration: float, counts: dict):
        from pymavlink.dialects.v20 import common as mavlink2

        from offboard.mavlink.setpoint_frame import PackedSetpoint

        self.packed, self.duration, self.counts = PackedSetpoint, duration, counts
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.k, self.c0 = 0, None

    def next_delay(self, t0: float, now: float) -> float:
        self.k += 1
        return t0 + self.k / RATE_HZ - now

    def frame(self) -> bytes:
        """This slot's SET_POSITION_TARGET_LOCAL_NED; starts the window at its slot."""
        if self.c0 is None and self.k == self.WARMUP:
            self.c0, self.w0, self.before = os.times(), time.monotonic(), dict(self.counts)
        k = self.k
        data = self.packed(k, 1, 1, 1, 3527, 0.0, 0.0, 0.0, 0.1 * k % 1.0, 0.2, -0.1, 0.0, 0.0, 0.0, 0.0,
                           0.0).pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def over(self) -> bool:
        return self.c0 is not None and time.monotonic() - self.w0 >= self.duration

    def result(self, level: str) -> dict:
        c1, w1 = os.times(), time.monotonic()
        wall = w1 - self.w0
        return {"level": level, "cpu_pct": 100.0 * ((c1.user - self.c0.user) + (c1.system - self.c0.system)) / wall,
                "user_s": c1.user - self.c0.user, "sys_s": c1.system - self.c0.system,
                "ticks_per_s": (self.k - self.WARMUP) / wall,
                **{key: (n - self.before[key]) / wall for key, n in self.counts.items()}}


def _plain(autopilot_port: int, duration: float) -> dict:
    sp = _Setpoints(duration, {"telemetry": 0, "bearings": 0, "messages": 0})
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    print("ready", flush=True)
    t0 = time.monotonic()
    while not sp.over():
        if (delay := sp.next_delay(t0, time.monotonic())) > 0:
            time.sleep(delay)
        out.sendto(sp.frame(), ("127.0.0.1", autopilot_port))
    return sp.result("plain")


async def _receive(level: str, telemetry_port: int, camera_port: int, autopilot_port: int, duration: float) -> dict:
    from pymavlink.dialects.v20 import common as mavlink2

    from offboard.core import bearing_wire

    loop = asyncio.get_running_loop()
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)  # the telemetry's parser
    counts = {"telemetry": 0, "bearings": 0, "messages": 0}
    sp = _Setpoints(duration, counts)

    class Telemetry(asyncio.DatagramProtocol):
        def datagram_received(self, data, addr):
            counts["telemetry"] += 1
            if level != "io":
                counts["messages"] += len(mav.parse_buffer(data) or ())

    telemetry = Telemetry()

    def drain():
        while True:
            try:
                data, addr = tsock.recvfrom(65535)
            except BlockingIOError:
                return
            telemetry.datagram_received(data, addr)

    class Camera(asyncio.DatagramProtocol):
        def datagram_received(self, data, addr):
            counts["bearings"] += 1
            if level == "batched":
                drain()
            if level != "io":
                bearing_wire.decode_frame(data, observer=3, neighbours=(1, 2, 4, 7), now=time.time(), max_age_s=1.0,
                                          max_future_s=0.5)

    out, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0))
    tsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tsock.bind(("127.0.0.1", telemetry_port))
    tsock.setblocking(False)
    if level != "tick":
        if level != "batched":
            await loop.create_datagram_endpoint(lambda: telemetry, sock=tsock)
        await loop.create_datagram_endpoint(Camera, local_addr=("127.0.0.1", camera_port))
    print("ready", flush=True)
    t0 = loop.time()
    while not sp.over():
        if (delay := sp.next_delay(t0, loop.time())) > 0:
            await asyncio.sleep(delay)
        if level == "batched":
            drain()
        out.sendto(sp.frame(), ("127.0.0.1", autopilot_port))
    return sp.result(level)


# ---- the senders (this process)

def _telemetry_bytes() -> list[tuple[float, bytes]]:
    from pymavlink.dialects.v20 import common as m

    mav = m.MAVLink(None, srcSystem=3, srcComponent=1)
    msgs = {"LOCAL_POSITION_NED": m.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -5.0, 0.1, 0.2, -0.1),
            "ATTITUDE_QUATERNION": m.MAVLink_attitude_quaternion_message(1000, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                                         [0.0] * 4),
            "ATTITUDE": m.MAVLink_attitude_message(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            "EXTENDED_SYS_STATE": m.MAVLink_extended_sys_state_message(0, 2),
            "HEARTBEAT": m.MAVLink_heartbeat_message(2, 12, 157, 393216, 4, 3)}
    return [(TELEMETRY_HZ[name], msg.pack(mav)) for name, msg in msgs.items()]


async def _send(targets: list[tuple[int, int]], stop: asyncio.Event) -> None:
    from offboard.core import bearing_wire

    loop = asyncio.get_running_loop()
    tx, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0))
    streams = [(hz, data, ("127.0.0.1", tport)) for tport, _ in targets for hz, data in _telemetry_bytes()]
    streams += [(CAMERA_HZ, None, ("127.0.0.1", cport)) for _, cport in targets]
    t0 = loop.time()
    due = [t0 + i * 1e-3 for i in range(len(streams))]
    vectors = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.6, 0.8, 0.0], [0.0, 0.6, 0.8]]
    while not stop.is_set():
        now = loop.time()
        for i, (hz, data, addr) in enumerate(streams):
            if now >= due[i]:
                due[i] += 1.0 / hz
                tx.sendto(data if data is not None else bearing_wire.encode(3, time.time(), "frd", (1, 2, 4, 7), vectors,
                                                                        sigma=0.005), addr)
        await asyncio.sleep(max(0.0, min(due) - loop.time()))


async def _run_level(level: str, n: int, duration: float) -> list[dict]:
    ports = _free_udp_ports(3 * n)
    targets = [(ports[3 * i], ports[3 * i + 1]) for i in range(n)]
    procs = [await asyncio.create_subprocess_exec(
        sys.executable, __file__, "--receiver", level, str(targets[i][0]), str(targets[i][1]), str(ports[3 * i + 2]),
        str(duration), stdout=asyncio.subprocess.PIPE, cwd=ROOT) for i in range(n)]
    for p in procs:
        assert (await p.stdout.readline()).strip() == b"ready"
    stop = asyncio.Event()
    sender = asyncio.create_task(_send(targets, stop))
    results = [json.loads((await p.stdout.read()).decode().strip().splitlines()[-1]) for p in procs]
    for p in procs:
        await p.wait()
    stop.set()
    await sender
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=8, help="receivers at once (the demo's cube: 8)")
    ap.add_argument("--duration", type=float, default=20.0, help="measured seconds per level")
    ap.add_argument("--levels", default=",".join(LEVELS))
    ap.add_argument("--receiver", nargs=5, metavar=("LEVEL", "TELEMETRY", "CAMERA", "AUTOPILOT", "DURATION"),
                    help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.receiver:
        level, tport, cport, aport, dur = a.receiver
        r = _plain(int(aport), float(dur)) if level == "plain" else \
            asyncio.run(_receive(level, int(tport), int(cport), int(aport), float(dur)))
        print(json.dumps(r))
        return 0
    levels = [x for x in a.levels.split(",") if x]
    bad = [x for x in levels if x not in LEVELS]
    if bad:
        ap.error(f"--levels: unknown {bad}; choose from {LEVELS}")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; {a.n} receivers, "
          f"{a.duration:g} s per level, {RATE_HZ:g} Hz setpoints, telemetry {sum(TELEMETRY_HZ.values()):g}/s, "
          f"bearing frames {CAMERA_HZ:g}/s")
    print(f"{'level':>7} {'CPU % mean':>10} {'min':>6} {'max':>6} {'user/sys s':>11} {'ticks/s':>8} "
          f"{'telemetry/s':>11} {'frames/s':>8}")
    for level in levels:
        print(f"  running {level} ...", file=sys.stderr, flush=True)
        rs = asyncio.run(_run_level(level, a.n, a.duration))
        cpu = [r["cpu_pct"] for r in rs]
        print(f"{level:>7} {sum(cpu) / len(cpu):10.2f} {min(cpu):6.2f} {max(cpu):6.2f} "
              f"{sum(r['user_s'] for r in rs) / len(rs):5.2f}/{sum(r['sys_s'] for r in rs) / len(rs):4.2f} "
              f"{sum(r['ticks_per_s'] for r in rs) / len(rs):8.2f} "
              f"{sum(r['telemetry'] for r in rs) / len(rs):11.1f} {sum(r['bearings'] for r in rs) / len(rs):8.1f}")
    print(f"load average {os.getloadavg()[0]:.2f} at end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
