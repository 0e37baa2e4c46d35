"""How many vehicles one sim_bridge process keeps in real time on one core.

Setup per trial (N vehicles): the simulator runs in a child process pinned to one CPU core, at
250 Hz physics with its default telemetry (LOCAL_POSITION_NED and ATTITUDE_QUATERNION at 30 Hz plus
the rest, docs/simulator.md) on both links, estimate error and setpoint delay on, camera off
(``--camera`` turns it on). This process, pinned to another core, is every vehicle's offboard
program: it streams velocity setpoints at 50 Hz to each vehicle (pre-encoded pymavlink frames),
switches all of them to OFFBOARD and arms them, and drains (counts, does not parse) all telemetry.
The child reports its sim clock, worst lag and CPU time over the measurement window.

"Keeps real time": over the window the sim clock advanced >= 99 % of the wall time, the worst lag
behind the schedule stayed < 50 ms, and every vehicle was in OFFBOARD. On a shared machine other
processes steal the core, so the script also reports the CPU time the server needed per sim
second ("core/s"); the CPU capacity is the largest N needing <= 0.9 core (10 % headroom). Ports: N >= 40 overlaps PX4's
14540+k / 14580+k ranges, so the trial uses offboard.core.ports.CustomPortPlan with separate bases.

After the table, a second instrumented run per N splits the CPU into sections (SectionTimer):
physics, the MAVLink codec (encode: payload records and frame bytes/CRC; decode: the setpoint
fast path and pymavlink), setpoint handling, telemetry assembly, socket send, link receive, rest.

    python benchmarks/sim_bridge_capacity.py [--counts 50,100,150,200,250] [--seconds 8] [--no-sections]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np


MAX_VEHICLES = 255  # MAVLink system ids are one byte; vehicle k is system k + 1


def grid_formation(n: int):
    from offboard.formation import make_formation
    side = int(np.ceil(np.sqrt(n)))
    ids = list(range(1, n + 1))
    pos = np.array([[2.0 * (k // side), 2.0 * (k % side)] for k in range(n)])
    edges = []
    for k in range(n):
        for dk in (1, side, side + 1):
            j = k + dk
            if j < n and (dk == side or (k % side) + 1 < side or dk == side):
                edges.append((ids[k], ids[j]))
    return make_formation(f"grid{n}", ids, ids[:2], edges, None, "ned", nominal_positions=pos)


def port_plan(n: int, offset: int):
    from offboard.core.ports import CustomPortPlan
    return CustomPortPlan(offset, vehicle_base=20000, client_base=20000 + n + 10, gcs_vehicle_base=20000 + 2 * n + 20,
                          gcs_port=20000 + 3 * n + 30, camera_base=20000 + 3 * n + 40,
                          truth_base=20000 + 4 * n + 50)


# ------------------------------------------------------------------ child: the simulator

async def serve(n: int, offset: int, seconds: float, warmup: float, camera: bool) -> None:
    from sim_bridge.server import SimBridge
    f = grid_formation(n)
    async with SimBridge(f, None, port_plan(n, offset), speed=1.0, camera=camera) as sim:
        print(json.dumps({"ready": True}), flush=True)
        await asyncio.sleep(warmup)
        loop = asyncio.get_running_loop()
        t0, w0, c0, b0 = sim.t, loop.time(), time.process_time(), sim.busy_s
        sent0 = sum(c["sent"] for c in sim.counters)
        sp0 = sum(c["setpoints"] for c in sim.counters)
        sim.max_lag_s = 0.0
        await asyncio.sleep(seconds)
        w1 = loop.time()
        lag_now = (w1 - w0) - (sim.t - t0)
        modes = [sim.mode(k) for k in range(n)]
        sent = sum(c["sent"] for c in sim.counters) - sent0
        sp = sum(c["setpoints"] for c in sim.counters) - sp0
        print(json.dumps({"n": n, "sim_s": sim.t - t0, "wall_s": w1 - w0, "cpu_s": time.process_time() - c0,
                          "busy_s": sim.busy_s - b0, "max_lag_s": sim.max_lag_s, "lag_end_s": lag_now,
                          "offboard": modes.count("OFFBOARD"), "armed": sum(sim.armed(k) for k in range(n)),
                          "messages_sent": sent, "setpoints_received": sp}), flush=True)


# ------------------------------------------------------------------ parent: the load

class Drain(asyncio.DatagramProtocol):
    def __init__(self, stats):
        self.stats = stats

    def datagram_received(self, data, addr):
        self.stats[0] += 1
        self.stats[1] = addr


async def load(n: int, offset: int, proc, seconds: float) -> dict:
    from pymavlink.dialects.v20 import common as mavlink2
    pp = port_plan(n, offset)
    loop = asyncio.get_running_loop()
    stats = [[0, None] for _ in range(n)]
    transports = []
    for k in range(n):
        tr, _ = await loop.create_datagram_endpoint(lambda k=k: Drain(stats[k]), local_addr=("127.0.0.1", pp.client_offboard(k)))
        transports.append(tr)
    gcs, _ = await loop.create_datagram_endpoint(lambda: Drain([0, None]), local_addr=("127.0.0.1", pp.gcs()))
    enc = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    frames = [enc.set_position_target_local_ned_encode(0, k + 1, 1, 1, 3527, 0, 0, 0, 0.3, 0.0, -0.5, 0, 0, 0, 0, 0).pack(enc)
              for k in range(n)]
    mode = [enc.command_long_encode(k + 1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0).pack(enc) for k in range(n)]
    arm = [enc.command_long_encode(k + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc) for k in range(n)]
    line = await loop.run_in_executor(None, proc.stdout.readline)
    if not line:
        raise RuntimeError(f"simulator child for N={n} exited: {proc.wait()}")

    async def stream():
        period = 1.0 / 50.0
        t_next = loop.time()
        while True:
            for k in range(n):
                transports[k].sendto(frames[k], ("127.0.0.1", pp.vehicle_offboard(k)))
            t_next += period
            await asyncio.sleep(max(0.0, t_next - loop.time()))

    task = asyncio.create_task(stream())
    await asyncio.sleep(1.5)  # > 1 s of proof-of-life stream
    for k in range(n):
        transports[k].sendto(mode[k], ("127.0.0.1", pp.vehicle_offboard(k)))
        transports[k].sendto(arm[k], ("127.0.0.1", pp.vehicle_offboard(k)))
    line = await loop.run_in_executor(None, proc.stdout.readline)
    task.cancel()
    if not line:
        raise RuntimeError(f"simulator child for N={n} exited: {proc.wait()}")
    for tr in transports:
        tr.close()
    gcs.close()
    res = json.loads(line)
    res["telemetry_datagrams_received"] = sum(s[0] for s in stats)
    return res


def trial(n: int, seconds: float, camera: bool, pin: bool) -> dict:
    from offboard.ports import udp_port_free
    for attempt in range(20):
        offset = 100 * attempt
        pp = port_plan(n, offset)
        ports = [pp.vehicle_offboard(k) for k in range(n)] + [pp.client_offboard(k) for k in range(n)] + \
                [pp.vehicle_gcs(k) for k in range(n)] + [pp.gcs()]
        if all(udp_port_free(p) for p in ports):
            break
    warmup = 3.0
    cmd = [sys.executable, __file__, "--serve", str(n), "--offset", str(offset), "--seconds", str(seconds),
           "--warmup", str(warmup)] + (["--camera"] if camera else [])
    cpus = sorted(os.sched_getaffinity(0))
    pin = pin and len(cpus) > 1
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True,
                            preexec_fn=(lambda: os.sched_setaffinity(0, {cpus[0]})) if pin else None)
    if pin:
        os.sched_setaffinity(0, set(cpus[1:]))
    try:
        return asyncio.run(load(n, offset, proc, seconds))
    finally:
        proc.wait(timeout=30)


# ------------------------------------------------------------------ sections: where the CPU goes

SECTIONS = ("physics", "codec encode", "codec decode", "setpoint handling", "telemetry assembly",
            "socket send", "link receive")


class SectionTimer:
    """Exclusive thread-CPU time per section: the named functions are wrapped (benchmark only) and
    a nested wrapped call's time goes to its own section, not its caller's. The wrappers' own
    cost (calibrated per call at start) is reported, not hidden; what no section claims (the event
    loop, recvfrom, vehicle timers, the truth link's send) is "rest"."""

    def __init__(self):
        self.cpu = dict.fromkeys(SECTIONS, 0.0)
        self.calls = 0
        self._stack: list[float] = []  # per open call: CPU of the nested wrapped calls
        self._undo: list[tuple] = []
        self.per_call = self._calibrate()

    def _wrapper(self, fn, section: str):
        clock, stack, cpu = time.thread_time, self._stack, self.cpu

        def timed(*args, **kwargs):
            stack.append(0.0)
            c0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = clock() - c0
                inner = stack.pop()
                cpu[section] += dt - inner
                if stack:
                    stack[-1] += dt
                self.calls += 1
        return timed

    def _calibrate(self, n: int = 20000) -> float:
        def noop():
            return None
        timed = self._wrapper(noop, "physics")
        c0 = time.thread_time()
        for _ in range(n):
            noop()
        c1 = time.thread_time()
        for _ in range(n):
            timed()
        c2 = time.thread_time()
        self.cpu["physics"] = 0.0
        self.calls = 0
        return max(0.0, ((c2 - c1) - (c1 - c0)) / n)

    def wrap(self, owner, name: str, section: str) -> None:
        fn = getattr(owner, name)
        self._undo.append((owner, name, owner.__dict__[name] if isinstance(owner, type) else fn))
        setattr(owner, name, self._wrapper(fn, section))

    def install(self, sim) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        import sim_bridge.dispatch
        import sim_bridge.framing
        import sim_bridge.links
        import sim_bridge.server
        import sim_bridge.telemetry
        for owner, name in ((type(sim.fleet), "step"), (type(sim.fleet), "command_rows"),
                            (type(sim.parts.delay), "due_arrays"), (type(sim.parts.estimator), "estimate")):
            self.wrap(owner, name, "physics")
        self.wrap(sim_bridge.telemetry, "fill", "codec encode")  # payload records from the state
        self.wrap(sim_bridge.framing.FrameEncoder, "frames", "codec encode")  # header, truncation, CRC
        self.wrap(sim_bridge.links, "decode_set_position_target_local_ned", "codec decode")
        self.wrap(mavlink2.MAVLink, "decode", "codec decode")
        self.wrap(mavlink2.MAVLink, "parse_buffer", "codec decode")
        self.wrap(sim_bridge.dispatch.Dispatcher, "handle_setpoint", "setpoint handling")
        self.wrap(sim_bridge.telemetry.StreamSchedule, "due", "telemetry assembly")
        self.wrap(sim_bridge.server, "send_streams", "telemetry assembly")
        self.wrap(sim_bridge.links.Link, "send_frames", "telemetry assembly")
        self.wrap(sim_bridge.links.Link, "_send_datagram", "socket send")  # asyncio transport + sendto
        self.wrap(sim_bridge.links.Link, "datagram_received", "link receive")

    def uninstall(self) -> None:
        for owner, name, orig in reversed(self._undo):
            setattr(owner, name, orig)
        self._undo = []

    def reset(self) -> None:
        for k in self.cpu:  # in place: the wrappers hold this dict
            self.cpu[k] = 0.0
        self.calls = 0


# ------------------------------------------------------------------ lockstep: CPU per sim second

async def lockstep(n: int, sim_seconds: float, camera: bool, drain: bool = False, truth_link: bool = True,
                   sections: bool = False) -> dict:
    """CPU time one process needs per sim second, independent of other load on the machine: the
    simulator's clock task is replaced by stepping it here, with real UDP in and out. Every 5th step
    (50 Hz of sim time) each vehicle gets one setpoint datagram; the loop then delivers them before
    the next step. The cost of *generating* the setpoints is measured and subtracted. The telemetry
    goes to bound sockets nobody reads (``drain``: this process's loop reads it, as before 2026-12-14,
    which adds the clients' receive cost to the figure). ``sections``: the CPU split by
    SectionTimer (a second, instrumented run; its total is a little above the plain run's)."""
    from pymavlink.dialects.v20 import common as mavlink2

    from offboard.ports import udp_port_free
    from sim_bridge.server import SimBridge
    f = grid_formation(n)
    for attempt in range(40):
        offset = 37 * attempt
        pp = port_plan(n, offset)
        ports = [p(k) for p in (pp.vehicle_offboard, pp.client_offboard, pp.vehicle_gcs, pp.truth) for k in range(n)]
        if all(udp_port_free(p) for p in ports + [pp.gcs()]):
            break
    loop = asyncio.get_running_loop()
    sinks = []
    truth_ports = [pp.truth(k) for k in range(n)] if truth_link else []
    for port in [pp.client_offboard(k) for k in range(n)] + [pp.gcs()] + truth_ports:  # telemetry lands here
        if drain:  # read (and discard) by this process's event loop: the clients' cost counts too
            tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", port))
        else:  # never read: the kernel drops what overflows the small buffer; no client cost here
            tr = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            tr.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            tr.bind(("127.0.0.1", port))
            tr.setblocking(False)
        sinks.append(tr)
    enc = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    # two alternating setpoints per vehicle: every datagram is a new value (a controller's stream),
    # so the simulator's shortcut for re-sent identical setpoints never applies here
    frames2 = [[enc.set_position_target_local_ned_encode(0, k + 1, 1, 1, 3527, 0, 0, 0, vx, 0.0, -0.5, 0, 0, 0, 0, 0)
                .pack(enc) for k in range(n)] for vx in (0.3, 0.31)]
    cmds = [enc.command_long_encode(k + 1, 1, c, 0, 1, p2, 0, 0, 0, 0, 0).pack(enc)
            for c, p2 in ((176, 6), (400, 0)) for k in range(n)]
    sim = SimBridge(f, None, pp, speed=1.0, camera=camera, truth_link=truth_link)
    await sim.start()
    sim._task.cancel()  # we drive the clock
    timer = SectionTimer() if sections else None
    if timer is not None:
        timer.install(sim)
    steps_per_sp = max(1, round(250 / 50))
    gen_cpu = 0.0

    async def run(steps: int, send_cmds: bool = False) -> None:
        nonlocal gen_cpu
        for i in range(steps):
            if i % steps_per_sp == 0:
                c0 = time.process_time()
                frames = frames2[(i // steps_per_sp) % 2]
                for k in range(n):
                    sinks[k].sendto(frames[k], ("127.0.0.1", pp.vehicle_offboard(k)))
                gen_cpu += time.process_time() - c0
                await asyncio.sleep(0)
                await asyncio.sleep(0)
            sim._step()
        if send_cmds:
            for i, b in enumerate(cmds):
                sinks[i % n].sendto(b, ("127.0.0.1", pp.vehicle_offboard(i % n)))
                if i % 50 == 49:
                    await asyncio.sleep(0)
            for _ in range(5):
                await asyncio.sleep(0)

    try:
        await run(int(1.5 * 250), send_cmds=True)  # proof of life, then OFFBOARD + arm
        await run(250)
        gen_cpu = 0.0
        if timer is not None:
            timer.reset()
        t0, c0, sp0 = sim.t, time.process_time(), sum(c["setpoints"] for c in sim.counters)
        sent0 = sum(c["sent"] for c in sim.counters)
        await run(int(sim_seconds * 250))
        cpu = time.process_time() - c0 - gen_cpu
        dt = sim.t - t0
        split = None
        if timer is not None:
            split = {k: v / dt for k, v in timer.cpu.items()}
            split["instrumentation"] = timer.calls * timer.per_call / dt
            split["rest"] = cpu / dt - sum(split.values())
        return {"n": n, "sim_s": dt, "cpu_s": cpu, "core_per_s": cpu / dt, "sections": split,
                "offboard": sum(sim.mode(k) == "OFFBOARD" for k in range(n)),
                "setpoints_per_s": (sum(c["setpoints"] for c in sim.counters) - sp0) / dt,
                "messages_per_s": (sum(c["sent"] for c in sim.counters) - sent0) / dt}
    finally:
        if timer is not None:
            timer.uninstall()
        await sim.stop()
        for tr in sinks:
            tr.close()


def keeps_real_time(r: dict) -> bool:
    return r["sim_s"] >= 0.99 * r["wall_s"] and r["max_lag_s"] < 0.05 and r["offboard"] == r["n"]


def core_per_sim_second(r: dict) -> float:
    return r["cpu_s"] / max(r["sim_s"], 1e-9)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="50,100,150,200,250")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--camera", action="store_true")
    ap.add_argument("--no-truth-link", action="store_true", help="lockstep: without the SIH display link (25 Hz truth)")
    ap.add_argument("--pin", action="store_true", help="pin the simulator to one core and the load to the others "
                    "(only meaningful on an otherwise idle machine; the simulator is single-threaded anyway)")
    ap.add_argument("--serve", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--offset", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--warmup", type=float, default=3.0, help=argparse.SUPPRESS)
    ap.add_argument("--wall", action="store_true", help="wall-clock trials with a load process (idle machine only)")
    ap.add_argument("--drain", action="store_true", help="lockstep: read the telemetry in this process "
                    "(counts the clients' receive cost too; the method of the first measurements)")
    ap.add_argument("--no-sections", action="store_true", help="lockstep: skip the instrumented run that splits "
                    "the CPU into physics, codec encode/decode, setpoint handling, telemetry assembly, socket I/O")
    a = ap.parse_args()
    counts = [int(x) for x in a.counts.split(",")]
    too_many = [n for n in counts if n > MAX_VEHICLES]
    if too_many:
        print(f"N = {', '.join(map(str, too_many))}: skipped: one simulator process speaks MAVLink for "
              f"system ids 1..{MAX_VEHICLES} (8-bit), so it serves at most {MAX_VEHICLES} vehicles; "
              "more need a second process (and a second core)")
        counts = [n for n in counts if n <= MAX_VEHICLES]
    if a.serve:
        asyncio.run(serve(a.serve, a.offset, a.seconds, a.warmup, a.camera))
        return 0
    if a.wall:
        best = 0
        print(f"sim_bridge capacity (wall clock): 250 Hz physics, default telemetry, 50 Hz setpoints per vehicle, "
              f"camera {'on' if a.camera else 'off'}, server {'pinned to one core' if a.pin else 'unpinned'}")
        print(f"{'N':>5} {'sim/wall':>8} {'max lag ms':>10} {'core/s':>6} {'offboard':>8} "
              f"{'tx msg/s':>9} {'rx sp/s':>8}  real time")
        for n in counts:
            r = trial(n, a.seconds, a.camera, a.pin)
            ok = keeps_real_time(r)
            print(f"{n:>5} {r['sim_s'] / r['wall_s']:>8.3f} {r['max_lag_s'] * 1000:>10.1f} {core_per_sim_second(r):>6.2f} "
                  f"{r['offboard']:>8} {r['messages_sent'] / r['wall_s']:>9.0f} {r['setpoints_received'] / r['wall_s']:>8.0f}"
                  f"  {'yes' if ok else 'NO'}", flush=True)
            if ok:
                best = max(best, n)
        print(f"capacity: {best} vehicles kept in real time (wall clock) by one process")
        return 0
    best = 0
    print(f"sim_bridge capacity (CPU per sim second, lockstep): 250 Hz physics, default telemetry on both links, "
          f"50 Hz setpoints per vehicle over UDP, all in OFFBOARD, camera {'on' if a.camera else 'off'}, "
          f"telemetry {'drained in-process' if a.drain else 'not read'}, "
          f"truth link {'off' if a.no_truth_link else 'on'}")
    print(f"{'N':>5} {'core/s':>7} {'offboard':>8} {'tx msg/s':>9} {'rx sp/s':>8}  fits one core (<= 0.9)")
    splits = []
    for n in counts:
        r = asyncio.run(lockstep(n, a.seconds, a.camera, a.drain, not a.no_truth_link))
        ok = r["core_per_s"] <= 0.9 and r["offboard"] == n
        print(f"{n:>5} {r['core_per_s']:>7.3f} {r['offboard']:>8} {r['messages_per_s']:>9.0f} "
              f"{r['setpoints_per_s']:>8.0f}  {'yes' if ok else 'NO'}", flush=True)
        if ok:
            best = max(best, n)
        if not a.no_sections:
            splits.append((n, asyncio.run(lockstep(n, a.seconds, a.camera, a.drain, not a.no_truth_link,
                                                   sections=True))))
    print(f"capacity: {best} vehicles in real time on one core (<= 0.9 core per sim second)")
    if splits:
        cols = list(SECTIONS) + ["instrumentation", "rest"]
        print("\nwhere the CPU goes (core per sim second, exclusive thread CPU per section; instrumented run):")
        print(f"{'N':>5} {'total':>6} " + " ".join(f"{c:>{max(8, len(c))}}" for c in cols) + "  codec share")
        for n, r in splits:
            sp = r["sections"]
            codec = sp["codec encode"] + sp["codec decode"]
            print(f"{n:>5} {r['core_per_s']:>6.3f} " + " ".join(f"{sp[c]:>{max(8, len(c))}.3f}" for c in cols)
                  + f"  {100 * codec / r['core_per_s']:>5.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
