"""A flood of invalid bearing datagrams at one flying follower: does it move, are real frames lost?

Setup: the square formation (2 leaders, 2 followers) on the built-in simulator (in this process,
real MAVLink over UDP on free ports, estimate error and delay models on), one daemon process per
vehicle (as in the field), each with its bearing feed built as ``UdpBearingSource.for_drone(cfg)`` (the
observer, neighbours and the book's stale/future limits). After the formation has settled, the
follower agent 3 flies a calm window of T seconds, then a flood window of the same T while a
separate process sends N invalid datagrams at ``rate_x`` times the camera rate (30 Hz x 100 =
3000/s by default, T = N / rate) to its bearing port, from another socket than the simulator's
camera. Every flood datagram is invalid in exactly one way (a frame reason, or one bad bearing,
or a duplicated pair), over every reason the decoder knows; its bearings point in random
directions at the follower's real neighbours with fresh stamps, the worst case for the law.

Printed (and written with --json): flood datagrams/s absorbed, CPU (the flooded daemon's
process, and the sender's), its max RSS and RSS growth during the flood, rejection counts by reason
against what was sent, real frames accepted per second (calm vs flood) and displaced (kernel
drops, queue overflow, any bearing the book dropped), and the follower's motion in both windows:
RMS and max distance from the window's median position, the shift of that median between the
windows, and the formation's truth bearing error (median per window).

    python benchmarks/bearing_flood.py [--datagrams 1000000] [--rate-x 100] [--settle 30] [--json out.json]
    python benchmarks/bearing_flood.py --costs    (the feed's CPU per datagram by path, no flight)
    python benchmarks/bearing_flood.py --sender HOST PORT N RATE OBSERVER NEIGHBOURS SEED   (the flood process)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import resource
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import rss_mb, run_dumping, start_dumping_daemons, stop_daemons  # noqa: E402

SQUARE = ROOT / "configs" / "drones" / "px4-sitl" / "square.yaml"
CAMERA_HZ = 30.0
FOLLOWER = 2  # index k of the flooded follower (agent 3 of the square)
PHYSICS_HZ = 125.0
EXTRA = {"bearings": {"max_age_s": 1.5}, "timeouts": {"link_loss_s": 5.0, "bearing_loss_s": 1.0}}
RATE_HZ = 25.0


# ----------------------------------------------------------------------------- the flood

def _frame(vehicle, t, bearings, frame="ned", **extra) -> dict:
    return {"type": "bearings", "v": 1, "vehicle": vehicle, "t": t, "frame": frame, "bearings": bearings, **extra}


def _unit(rng) -> list:
    v = rng.normal(size=3)
    return (v / np.linalg.norm(v)).tolist()


def garbage(rng, observer: int, neighbours: list[int], now: float, kind: int | None = None):
    """One invalid datagram: (bytes, {("frame"|"bearing", reason): count}). ``kind`` picks the
    fault (cycled by the caller so that every one occurs)."""
    n = neighbours[int(rng.integers(len(neighbours)))]
    other = max(neighbours + [observer]) + 1 + int(rng.integers(5))
    b = {"id": n, "u": _unit(rng), "sigma": 0.005}
    kinds = FAULTS
    k = int(rng.integers(len(kinds))) if kind is None else kind % len(kinds)
    level, reason = kinds[k]
    if level == "frame":
        msg = _frame(observer, now, [b])
        if reason == "bad_json":
            raw = json.dumps(msg).encode()
            return raw[: int(rng.integers(1, len(raw) - 1))], {(level, reason): 1}
        if reason == "oversize":
            return b" " * 65001, {(level, reason): 1}
        if reason == "bad_type":
            msg["type"] = "bearing"
        elif reason == "bad_version":
            msg["v"] = 2
        elif reason == "bad_id":
            msg["vehicle"] = str(observer)
        elif reason == "bad_timestamp":
            msg["t"] = float("nan")
        elif reason == "bad_frame":
            msg["frame"] = "enu"
        elif reason == "bad_bearings":
            msg["bearings"] = b
        elif reason == "bad_seq":
            msg["seq"] = -1
        elif reason == "wrong_observer":
            msg["vehicle"] = other
        elif reason == "stale":
            msg["t"] = now - 5.0
        elif reason == "future":
            msg["t"] = now + 5.0
        return json.dumps(msg).encode(), {(level, reason): 1}
    count = 1
    if reason == "bad_bearing":
        b = [1, 2, 3]
    elif reason == "bad_id":
        b["id"] = str(n)
    elif reason == "bad_shape":
        b["u"] = b["u"][:2]
    elif reason == "nan":
        b["u"][int(rng.integers(3))] = float("nan")
    elif reason == "zero":
        b["u"] = [0.0, 0.0, 0.0]
    elif reason == "non_unit":
        b["u"] = (np.asarray(b["u"]) * (1.01 + rng.random())).tolist()
    elif reason == "bad_timestamp":
        b["t"] = float("inf")
    elif reason == "bad_sigma":
        b["sigma"] = -float(rng.random()) - 1e-3 if rng.random() < 0.5 else float("nan")
    elif reason == "bad_covariance":  # finite and not PSD: the hole of issue 11
        del b["sigma"]
        a = float(rng.random()) + 1e-3
        b["cov"] = [[-a, 0.0], [0.0, -a]] if rng.random() < 0.5 else [[a, 2 * a], [2 * a, a]]
    elif reason == "bad_predicted":
        b["predicted"] = 1
    elif reason == "self_bearing":
        b["id"] = observer
    elif reason == "duplicate":
        b = [b, {"id": n, "u": _unit(rng), "sigma": 0.005}]
        count = 2
    elif reason == "unknown_neighbour":
        b["id"] = other
    elif reason == "stale":
        b["t"] = now - 5.0
    elif reason == "future":
        b["t"] = now + 5.0
    items = b if isinstance(b, list) and reason == "duplicate" else [b]
    return json.dumps(_frame(observer, now, items)).encode(), {(level, reason): count}


FRAME_FAULTS = ("bad_json", "bad_type", "bad_version", "bad_id", "bad_timestamp", "bad_frame", "bad_bearings",
                "bad_seq", "wrong_observer", "stale", "future")
BEARING_FAULTS = ("bad_bearing", "bad_id", "bad_shape", "nan", "zero", "non_unit", "bad_timestamp", "bad_sigma",
                  "bad_covariance", "bad_predicted", "self_bearing", "duplicate", "unknown_neighbour", "stale",
                  "future")
# bad_covariance weighted x4 (the hole), oversize rare (its 65 kB would dominate the bytes)
FAULTS = ([("frame", r) for r in FRAME_FAULTS] + [("bearing", r) for r in BEARING_FAULTS]
          + [("bearing", "bad_covariance")] * 3)


T_NOW, T_STALE, T_FUTURE = b"1000000000.0", b"999999995.0", b"1000000005.0"  # stamps in the templates


def flood_pool(rng, observer: int, neighbours: list[int], size: int = 4096):
    """``size`` pre-encoded invalid datagrams cycling over FAULTS, stamped with the placeholders
    T_NOW / T_STALE / T_FUTURE (replaced at send time: the sender costs a few µs per datagram)."""
    pool = []
    for k in range(size):
        data, what = garbage(rng, observer, neighbours, 1e9, kind=k)
        pool.append((data, {f"{lv}.{r}": c for (lv, r), c in what.items()}))
    return pool


def run_sender(host: str, port: int, n: int, rate: float, observer: int, neighbours: list[int], seed: int) -> dict:
    """Send ``n`` invalid datagrams at ``rate`` per second (in 10 ms batches); returns what was sent."""
    rng = np.random.default_rng(seed)
    pool = flood_pool(rng, observer, neighbours)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    sent: Counter = Counter()
    oversize = b" " * 65001
    t0 = time.time()
    cpu0 = time.process_time()
    k = 0
    now = time.time()
    stamps = (repr(now).encode(), repr(now - 5.0).encode(), repr(now + 5.0).encode())
    while k < n:
        due = min(n, int((time.time() - t0) * rate) + 1)
        while k < due:
            if k % 64 == 0:  # fresh stamps: a batch after a stall of the sender is long
                now = time.time()
                stamps = (repr(now).encode(), repr(now - 5.0).encode(), repr(now + 5.0).encode())
            if k % 1000 == 999:
                data, what = oversize, {"frame.oversize": 1}
            else:
                data, what = pool[k % len(pool)]
                data = data.replace(T_NOW, stamps[0]).replace(T_STALE, stamps[1]).replace(T_FUTURE, stamps[2])
            try:
                sock.sendto(data, (host, port))
            except OSError:
                sent["send_error"] += 1
            sent.update(what)
            k += 1
        time.sleep(max(0.0, t0 + k / rate - time.time()) if k < n else 0.0)
    wall = time.time() - t0
    return {"sent": n, "wall_s": wall, "cpu_s": time.process_time() - cpu0, "rate": n / wall, "by_reason": dict(sent)}


# ----------------------------------------------------------------------------- the flight

def motion(samples: np.ndarray) -> dict:
    """samples (m, 3) truth positions at 10 Hz: spread about the median position."""
    med = np.median(samples, axis=0)
    d = np.linalg.norm(samples - med, axis=1)
    return {"median": med.tolist(), "rms_m": float(np.sqrt(np.mean(d ** 2))), "max_m": float(d.max()),
            "path_m": float(np.linalg.norm(np.diff(samples, axis=0), axis=1).sum())}


def _delta(a: dict, b: dict) -> dict:
    return {k: v - a.get(k, 0) for k, v in b.items() if v - a.get(k, 0)}


async def run_daemon(doc_path: str, stats_path: str, start_at: float, duration: float) -> int:
    """One daemon in this process, its bearing feed built from the whole drone config
    (``UdpBearingSource.for_drone``: the wiring of issue 11); counters dumped every 0.25 s."""
    from offboard.bearings.sources import UdpBearingSource
    from offboard.config import config_from_dict
    from offboard.daemon import Daemon
    from offboard.safety import Mode

    class FeedDaemon(Daemon):
        source = None

        def _make_source(self):
            self.source = UdpBearingSource.for_drone(self.cfg)
            return self.source

    import signal
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGINT, stop.set)  # as `offboard run`: on-stop action
    d = FeedDaemon(config_from_dict(json.loads(Path(doc_path).read_text())), start_at=start_at, duration=duration,
                   stop=stop)

    def snapshot() -> dict:
        src = d.source
        st = {"t": time.time(), "cpu_s": time.process_time(), "rss_mb": rss_mb(),
              "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, "mode": d.sup.mode.value,
              "hold_bearings": sum(1 for t in d.sup.transitions if t.new == Mode.HOLD_BEARINGS),
              "book_accepted": d.book.accepted_total, "book_dropped": dict(d.book.dropped_totals),
              "port": src.port if src else None, "neighbours": list(d.neighbours), "id": d.id}
        if src is not None:
            st.update(stats=dict(src.stats), rejected_frames=dict(src.rejected_frames),
                      rejected_bearings=dict(src.rejected_bearings), lanes=[list(p) for p in src._lanes])
        return st

    return await run_dumping(d, snapshot, stats_path)


async def fly(n: int, rate_x: float, settle: float, seed: int = 1, log_dir: str | None = None,
              progress=print) -> dict:
    """Fly the square (one daemon process per vehicle), a calm window then a flood window of
    n / (rate_x * CAMERA_HZ) seconds each, at the follower FOLLOWER."""
    import tempfile

    from offboard.demo.setup import swarm_documents
    from offboard.formation import bearing_error, bearings
    from offboard.formation_file import load_formation
    try:
        from offboard.core.ports import PortPlan, find_free_offset
    except ImportError:
        from offboard.core.ports import PortPlan
        from offboard.ports import find_free_offset
    from sim_bridge.server import SimBridge
    try:
        from sim_bridge.world_config import WorldConfig
    except ImportError:
        from sim_bridge.world_config import WorldConfig

    rate = rate_x * CAMERA_HZ
    window = n / rate
    f = load_formation(SQUARE)
    plan = PortPlan(find_free_offset(32))
    world = WorldConfig.default(f)
    tmp = Path(log_dir or tempfile.mkdtemp(prefix="bearing_flood_"))
    docs = swarm_documents(SQUARE, port_offset=plan.offset, homes=world.home_ned, altitude=5.0, log_dir=str(tmp),
                           extra=EXTRA, rate_hz=RATE_HZ)
    fn = f.embed_3d().to_frame("ned")

    def truth_error(sim) -> float:
        g, _ = bearings(sim.fleet.pos, fn.edges)
        return float(bearing_error(g, fn.bearings))

    out: dict = {"datagrams": n, "rate_x": rate_x, "flood_rate": rate, "window_s": window}
    start_at = time.time() + 15.0
    duration = 3600.0  # stopped by SIGINT at the end (a lagging simulator must not outlast it)
    procs: list = []
    async with SimBridge(f, world, plan, physics_hz=PHYSICS_HZ, seed=seed) as sim:
        # count the real camera's datagrams to the follower where the simulator sends them
        real_log = [(time.time(), 0)]  # (UNIX time, cumulative datagrams), appended on change
        camera_due = sim.parts.camera_due

        def counted(t, t_wall):
            due = camera_due(t, t_wall)
            m = sum(1 for k, _ in due if k == FOLLOWER)
            if m:
                real_log.append((time.time(), real_log[-1][1] + m))
            return due
        sim.parts.camera_due = counted

        def real_sent(t: float) -> int:
            return next((c for tt, c in reversed(real_log) if tt <= t), 0)

        try:
            stats = await start_dumping_daemons(__file__, docs, tmp, start_at, duration, procs, sim, ROOT)
            progress(f"flying; settling {settle:.0f} s, then calm {window:.1f} s and flood {window:.1f} s")
            await asyncio.sleep(settle)
            fs = stats[FOLLOWER]

            async def window_run(flood: bool) -> dict:
                s0, t0 = fs.read(), time.time()
                proc = None
                if flood:
                    nb = ",".join(str(a) for a in s0["neighbours"])
                    proc = subprocess.Popen([sys.executable, __file__, "--sender", "127.0.0.1", str(s0["port"]),
                                             str(n), str(rate), str(s0["id"]), nb, str(seed)],
                                            stdout=subprocess.PIPE, text=True)
                pos, err = [], []
                while True:
                    await asyncio.sleep(0.1)
                    pos.append(sim.fleet.pos[FOLLOWER].copy())
                    err.append(truth_error(sim))
                    if proc is None and time.time() - t0 >= window:
                        break
                    if proc is not None and proc.poll() is not None:
                        break
                sender = None
                if proc is not None:
                    sender = json.loads(proc.communicate()[0].strip().splitlines()[-1])
                    await asyncio.sleep(0.5)  # the last datagrams in the socket buffer, one more dump
                s1 = fs.read()
                wall = s1["t"] - s0["t"]
                st = _delta(s0["stats"], s1["stats"])
                sent_real = real_sent(s1["t"]) - real_sent(s0["t"])
                return {"real_sent": sent_real,
                        "real_displaced": sent_real - st.get("frames", 0),"wall_s": wall, "cpu_s": s1["cpu_s"] - s0["cpu_s"], "rss_before_mb": s0["rss_mb"],
                        "rss_after_mb": s1["rss_mb"], "max_rss_mb": s1["max_rss_mb"],
                        "datagrams": st.get("datagrams", 0), "datagrams_per_s": st.get("datagrams", 0) / wall,
                        "real_frames": st.get("frames", 0), "real_frames_per_s": st.get("frames", 0) / wall,
                        "emptied": st.get("emptied", 0),
                        "book_accepted": s1["book_accepted"] - s0["book_accepted"],
                        "kernel_drops": st.get("kernel_drops", 0) - st.get("lane_kernel_drops", 0),
                        "displaced": {"lane_kernel_drops": st.get("lane_kernel_drops", 0),
                                      "overflow": st.get("overflow", 0),
                                      "book_dropped": _delta(s0["book_dropped"], s1["book_dropped"])},
                        "rejected_frames": _delta(s0["rejected_frames"], s1["rejected_frames"]),
                        "rejected_bearings": _delta(s0["rejected_bearings"], s1["rejected_bearings"]),
                        "hold_bearings": s1["hold_bearings"] - s0["hold_bearings"],
                        "motion": motion(np.array(pos)), "truth_error_median": float(np.median(err)),
                        "sender": sender}

            out["calm"] = await window_run(False)
            progress(f"calm: {json.dumps(out['calm']['motion'])}")
            out["flood"] = await window_run(True)
            last = fs.read()
            out["mode_after"], out["lanes"] = last["mode"], last.get("lanes")
            out["camera_sender"] = list(sim.links[FOLLOWER][0].transport.get_extra_info("sockname")) \
                if hasattr(sim, "links") else None
        finally:
            errs = await stop_daemons(procs)
    out["exit_codes"] = [p.returncode for p in procs]
    if any(out["exit_codes"]):
        out["stderr"] = errs
    f_ = out["flood"]
    f_["flood_arrived"] = f_["datagrams"] - f_["real_frames"]
    f_["lost_before_socket"] = f_["sender"]["sent"] - f_["flood_arrived"] - f_["kernel_drops"]
    c, fl = out["calm"]["motion"], out["flood"]["motion"]
    out["median_shift_m"] = float(np.linalg.norm(np.subtract(fl["median"], c["median"])))
    return out


def expected_counts(sender: dict) -> tuple[Counter, Counter]:
    frames, bearings_ = Counter(), Counter()
    for key, v in sender["by_reason"].items():
        level, reason = key.split(".", 1)
        (frames if level == "frame" else bearings_)[reason] += v
    return frames, bearings_


def report(out: dict) -> str:
    c, f = out["calm"], out["flood"]
    s = f["sender"]
    ef, eb = expected_counts(s)
    lines = [
        f"flood: {s['sent']} invalid datagrams in {s['wall_s']:.1f} s ({s['rate']:.0f}/s sent, "
        f"{f['datagrams_per_s']:.0f}/s absorbed by the follower's feed), sender CPU {s['cpu_s']:.1f} s",
        f"CPU of the flooded daemon: calm {c['cpu_s'] / c['wall_s']:.3f} core, flood {f['cpu_s'] / f['wall_s']:.3f} core",
        f"RSS of the flooded daemon: {f['rss_before_mb']:.1f} MB before the flood, {f['rss_after_mb']:.1f} MB after; "
        f"max RSS {f['max_rss_mb']:.1f} MB",
        "rejected frames by reason (counted / sent): " + ", ".join(
            f"{r} {f['rejected_frames'].get(r, 0)}/{ef[r]}" for r in sorted(set(ef) | set(f["rejected_frames"]))),
        "rejected bearings by reason (counted / sent): " + ", ".join(
            f"{r} {f['rejected_bearings'].get(r, 0)}/{eb[r]}" for r in sorted(set(eb) | set(f["rejected_bearings"]))),
        f"real frames sent / accepted (displaced): calm {c['real_sent']} / {c['real_frames']} ({c['real_displaced']}), "
        f"flood {f['real_sent']} / {f['real_frames']} ({f['real_displaced']}); at the feed during the flood: "
        f"{f['displaced']}; calm: {c['displaced']}; flood datagrams the kernel dropped (buffer full, unread): "
        f"{f['kernel_drops']}; lost before the socket (loopback backlog, softnet): {f['lost_before_socket']}",
        f"follower motion (distance from the window's median position): calm rms {c['motion']['rms_m']:.3f} m, "
        f"max {c['motion']['max_m']:.3f} m; flood rms {f['motion']['rms_m']:.3f} m, max {f['motion']['max_m']:.3f} m; "
        f"median shift {out['median_shift_m']:.3f} m",
        f"truth bearing error (median): calm {c['truth_error_median']:.3f}, flood {f['truth_error_median']:.3f}; "
        f"hold_bearings during the flood: {f['hold_bearings']}; mode after: {out['mode_after']}",
    ]
    return "\n".join(lines)


def feed_costs(n: int = 3000, repeats: int = 5) -> dict:
    """CPU per datagram through ``UdpBearingSource.datagram`` (process time, best of ``repeats``;
    no socket): the flood mix validated, the flood dropped by the budget, a valid 3-bearing frame
    plain and authenticated, a wrong-key frame. Budgets lifted where the path is not the budget."""
    import tempfile

    from offboard.bearings.sources import BearingFeedSecurity, UdpBearingSource, sign
    from offboard.core.bearing_wire import encode

    now = time.time()
    key = bytes(range(32))
    kf = Path(tempfile.mkdtemp()) / "k.key"
    kf.write_text(key.hex())
    os.chmod(kf, 0o600)
    open_budget = dict(unproven_rate_hz=1e12, sender_rate_hz=1e12)

    def feed(**kw):
        src = UdpBearingSource(port=0, observer_id=3, neighbours=[1, 2, 4], max_age_s=1.5, max_future_s=0.05,
                               security=BearingFeedSecurity(**kw))
        src._queue = type("Sink", (), {"put": lambda self, frame: None})()  # measure the feed, not a queue
        return src

    def cost(make, data) -> float:
        best = math.inf
        for _ in range(repeats):
            src = make()
            c0 = time.process_time()
            for d in data:
                src.datagram(d, ("127.0.0.1", 5), now)
            best = min(best, (time.process_time() - c0) / len(data))
        return best * 1e6

    stamps = (repr(now).encode(), repr(now - 5.0).encode(), repr(now + 5.0).encode())
    pool = [d.replace(T_NOW, stamps[0]).replace(T_STALE, stamps[1]).replace(T_FUTURE, stamps[2])
            for d, _ in flood_pool(np.random.default_rng(0), 3, [1, 2, 4], n)]

    def limited():
        src = feed(unproven_rate_hz=1e-6)
        src.datagram(b"{", ("127.0.0.1", 5), now)  # spends the burst
        return src
    good = encode(3, now, "frd", [1, 2, 4], np.eye(3), sigma=0.01)
    signed = [sign(key, encode(3, now, "frd", [1, 2, 4], np.eye(3), sigma=0.01, seq=i)) for i in range(n)]
    auth = dict(open_budget, key_file=str(kf), require_auth=True)
    return {"flood_validated_us": cost(lambda: feed(**open_budget), pool),
            "flood_rate_limited_us": cost(limited, pool),
            "valid_frame_us": cost(lambda: feed(**open_budget), [good] * n),
            "authenticated_frame_us": cost(lambda: feed(**auth), signed),
            "wrong_key_us": cost(lambda: feed(**auth), [sign(bytes(32), good)] * n)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--datagrams", type=int, default=1_000_000)
    ap.add_argument("--rate-x", type=float, default=100.0, help="flood rate as a multiple of the 30 Hz camera")
    ap.add_argument("--settle", type=float, default=30.0, help="seconds of flight before the calm window")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--costs", action="store_true", help="only the feed's CPU per datagram, no flight")
    ap.add_argument("--daemon", nargs=4, metavar=("DOC_JSON", "STATS_JSON", "START_AT", "DURATION"))
    ap.add_argument("--sender", nargs=7, metavar=("HOST", "PORT", "N", "RATE", "OBSERVER", "NEIGHBOURS", "SEED"))
    a = ap.parse_args(argv)
    if a.sender:
        host, port, n, rate, obs, nb, seed = a.sender
        print(json.dumps(run_sender(host, int(port), int(n), float(rate), int(obs),
                                    [int(x) for x in nb.split(",")], int(seed))))
        return 0
    os.environ.setdefault("MAVLINK20", "1")
    if a.costs:
        for k, v in feed_costs().items():
            print(f"{k}: {v:.2f}")
        return 0
    if a.daemon:
        doc, sp, start, dur = a.daemon
        return asyncio.run(run_daemon(doc, sp, float(start), float(dur)))
    out = asyncio.run(fly(a.datagrams, a.rate_x, a.settle, a.seed))
    print(report(out))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
