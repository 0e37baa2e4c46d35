"""Hostile MAVLink datagrams at the simulator's ports and at a flying follower daemon's autopilot port.

Setup as benchmarks/bearing_flood.py: the square (4 vehicles) on the built-in simulator (in this
process, real UDP on free ports), one daemon process per vehicle. After settling, a calm window
of T seconds, then a fuzz window while a separate process sends N seeded hostile datagrams
(random bytes, a flipped CRC byte, truncated frames, 64 KB datagrams, unknown message ids with
a valid CRC, valid frames from foreign sysids: HEARTBEAT from sysid 200, SET_POSITION_TARGET_LOCAL_NED
and COMMAND_LONG disarm from a foreign address, MAVLink 1 frames, bursts of frames in one datagram),
half at the simulator's vehicle and GCS ports (14580+k, 18570+k, +offset) and half at the
follower's autopilot link (its udpin port 14540+k+offset). Frames at the simulator are addressed
to sysid 200 (a foreign system); at the daemon they claim to be for the vehicle (target = its sysid).

Printed (and --json): datagrams sent/s, exit codes, max RSS (simulator = this process, daemon
from /proc/PID/status) over time, the daemon link's remote/peer address for its vehicle
before/after and whether it ever changed, what the fuzz sockets received back (by message id:
a SET_POSITION_TARGET_LOCAL_NED there is a retargeted stream), modes/arming during the fuzz,
the truth bearing error (median) calm vs fuzz, and the parse-error counters of both sides.

    python benchmarks/mavlink_fuzz.py [--datagrams 1000000] [--rate 5000] [--settle 20] [--json out.json]
    python benchmarks/mavlink_fuzz.py --sender SPEC_JSON        (the fuzz process)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import socket
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import proc_rss_mb, rss_mb, run_dumping, start_dumping_daemons, stop_daemons  # noqa: E402
from benchmarks.bearing_flood import PHYSICS_HZ, RATE_HZ, SQUARE  # noqa: E402

FOLLOWER = 2  # index k of the fuzzed follower (agent 3, sysid 3)
FOREIGN = 200
EXTRA = {"timeouts": {"link_loss_s": 5.0, "bearing_loss_s": 1.0}}
KINDS = ("random", "bad_crc", "truncated", "unknown_id", "heartbeat_foreign", "setpoint_foreign",
         "disarm_foreign", "arm_foreign", "mavlink1", "burst")
SETPOINT_ID = 84


# ----------------------------------------------------------------------------- the generator

def _x25(data: bytes) -> int:
    from pymavlink.generator.mavcrc import x25crc
    return x25crc(data).crc


def _v2(msg_id: int, payload: bytes, sysid: int, compid: int, seq: int, crc_extra: int) -> bytes:
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 255, sysid, compid, msg_id & 0xFFFF, msg_id >> 16)
    crc = _x25(hdr[1:] + payload + bytes([crc_extra]))
    return hdr + payload + struct.pack("<H", crc)


def _v1(msg_id: int, payload: bytes, sysid: int, compid: int, seq: int, crc_extra: int) -> bytes:
    hdr = struct.pack("<BBBBBB", 0xFE, len(payload), seq & 255, sysid, compid, msg_id)
    return hdr + payload + struct.pack("<H", _x25(hdr[1:] + payload + bytes([crc_extra])))


def _valid(rng, target: int, kind: str, sysid: int = FOREIGN) -> bytes:
    """A well-formed MAVLink 2 frame (pymavlink's encoder) of ``kind`` from ``sysid``."""
    from pymavlink.dialects.v20 import common as m
    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=int(rng.integers(1, 255)))
    mav.seq = int(rng.integers(256))
    if kind == "heartbeat_foreign":
        msg = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)
    elif kind == "setpoint_foreign":
        v = rng.normal(size=3) * 5
        msg = m.MAVLink_set_position_target_local_ned_message(
            0, target, 1, m.MAV_FRAME_LOCAL_NED, 0b110111000111, 0, 0, 0, *v.tolist(), 0, 0, 0, 0, 0)
    elif kind in ("disarm_foreign", "arm_foreign"):
        arm = 1.0 if kind == "arm_foreign" else 0.0
        force = 21196.0 if rng.random() < 0.5 else 0.0
        msg = m.MAVLink_command_long_message(target, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, arm, force, 0, 0, 0, 0, 0)
    else:
        msg = m.MAVLink_command_long_message(target, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def datagram(rng, target: int, kind: str) -> bytes:
    """One hostile datagram of ``kind`` (see KINDS); frames name ``target`` as their target system."""
    if kind == "random":
        data = rng.bytes(int(rng.integers(1, 300)))
        if rng.random() < 0.5:  # a plausible start byte makes the parser try harder
            data = bytes([0xFD if rng.random() < 0.5 else 0xFE]) + data
        return data
    if kind == "bad_crc":
        f = bytearray(_valid(rng, target, str(rng.choice(["setpoint_foreign", "disarm_foreign", "heartbeat_foreign"]))))
        f[-1 - int(rng.integers(2))] ^= 1 << int(rng.integers(8))
        return bytes(f)
    if kind == "truncated":
        f = _valid(rng, target, "setpoint_foreign")
        return f[: int(rng.integers(1, len(f)))]
    if kind == "unknown_id":
        mid = int(rng.choice([int(rng.integers(12000, 1 << 24)), 255, 300 + int(rng.integers(50))]))
        return _v2(mid, rng.bytes(int(rng.integers(1, 255))), FOREIGN, 1, int(rng.integers(256)), int(rng.integers(256)))
    if kind == "mavlink1":  # HEARTBEAT (id 0, CRC extra 50) and COMMAND_LONG disarm (id 76, extra 152)
        if rng.random() < 0.5:
            return _v1(0, struct.pack("<IBBBBB", 0, 2, 12, 0, 4, 1), FOREIGN + 1, 1, int(rng.integers(256)), 50)
        payload = struct.pack("<7fHBBB", 0, 21196, 0, 0, 0, 0, 0, 400, target, 1, 0)
        return _v1(76, payload, FOREIGN + 1, 1, int(rng.integers(256)), 152)
    if kind == "burst":  # several frames in one datagram, valid and broken mixed
        parts = [datagram(rng, target, str(rng.choice(KINDS[:-1]))) for _ in range(int(rng.integers(2, 12)))]
        return b"".join(parts)[:4000]
    return _valid(rng, target, kind)


def pool(seed: int, target: int, size: int = 4096) -> list[tuple[bytes, str]]:
    rng = np.random.default_rng(seed)
    return [(datagram(rng, target, KINDS[i % len(KINDS)]), KINDS[i % len(KINDS)]) for i in range(size)]


def _peek_ids(data: bytes, ids: Counter) -> None:
    i = 0
    while i + 8 <= len(data):
        if data[i] == 0xFD and i + 12 <= len(data):
            ids[data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16] += 1
            i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif data[i] == 0xFE:
            ids[data[i + 5]] += 1
            i += 8 + data[i + 1]
        else:
            ids[-1] += 1
            return


def run_sender(spec: dict) -> dict:
    """Send spec['n'] datagrams at spec['rate']/s, alternating simulator ports and the daemon port;
    every 1000th is 64 KB. Counts what comes back on each socket, by message id."""
    sim_pool = pool(spec["seed"], FOREIGN)
    dmn_pool = pool(spec["seed"] + 1, spec["target"])
    sim_ports, dmn_port, host = spec["sim_ports"], spec["daemon_port"], spec["host"]
    socks = []
    for _ in range(2):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        s.bind((host, 0))
        s.setblocking(False)
        socks.append(s)
    back = [Counter(), Counter()]
    sent, errors = Counter(), 0
    big = b"\xfd" + bytes(65000)
    n, rate = int(spec["n"]), float(spec["rate"])
    t0, cpu0, k = time.time(), time.process_time(), 0

    def drain():
        for s, c in zip(socks, back):
            for _ in range(256):
                try:
                    _peek_ids(s.recv(65536), c)
                except (BlockingIOError, OSError):
                    break

    while k < n:
        due = min(n, int((time.time() - t0) * rate) + 1)
        while k < due:
            to_daemon = k % 2 == 1
            if k % 1000 == 999:
                data, kind = big, "oversize"
            else:
                data, kind = (dmn_pool if to_daemon else sim_pool)[(k // 2) % 4096]
            addr = (host, dmn_port) if to_daemon else (host, sim_ports[(k // 2) % len(sim_ports)])
            try:
                socks[to_daemon].sendto(data, addr)
            except OSError:
                errors += 1
            sent[("daemon." if to_daemon else "sim.") + kind] += 1
            k += 1
        drain()
        time.sleep(max(0.0, t0 + k / rate - time.time()))
    wall = time.time() - t0
    time.sleep(0.5)
    drain()
    return {"sent": n, "wall_s": wall, "rate": n / wall, "cpu_s": time.process_time() - cpu0, "send_errors": errors,
            "by_kind": dict(sent), "received_sim_socket": {str(a): b for a, b in back[0].items()},
            "received_daemon_socket": {str(a): b for a, b in back[1].items()},
            "addresses": [list(s.getsockname()) for s in socks]}


# ----------------------------------------------------------------------------- the flight

async def run_daemon(doc_path: str, stats_path: str, start_at: float, duration: float) -> int:
    """One daemon in this process; its link's counters, remote and peers dumped every 0.25 s."""
    import signal

    from offboard.config import config_from_dict
    from offboard.daemon import Daemon

    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGINT, stop.set)
    d = Daemon(config_from_dict(json.loads(Path(doc_path).read_text())), start_at=start_at, duration=duration,
               stop=stop)

    def snapshot() -> dict:
        link = getattr(d.vehicle, "link", None)
        st = {"t": time.time(), "rss_mb": rss_mb(), "mode": d.sup.mode.value, "id": d.id,
              "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
        if link is not None:
            st.update(stats=link.stats, remote=list(link.remote) if link.remote else None,
                      peers={str(k): list(v) for k, v in link.peers.items()},
                      local=list(link.local_address or ()), autopilots=sorted(link.autopilots))
        return st

    return await run_dumping(d, snapshot, stats_path)


async def fly(n: int, rate: float, settle: float, seed: int = 1, log_dir: str | None = None, progress=print) -> dict:
    import tempfile

    from offboard.core.ports import PortPlan
    from offboard.demo.setup import swarm_documents
    from offboard.formation import bearing_error, bearings
    from offboard.formation_file import load_formation
    try:
        from offboard.core.ports import find_free_offset
    except ImportError:
        from offboard.ports import find_free_offset
    from sim_bridge.server import SimBridge
    from sim_bridge.world_config import WorldConfig

    f = load_formation(SQUARE)
    plan = PortPlan(find_free_offset(32))
    world = WorldConfig.default(f)
    tmp = Path(log_dir or tempfile.mkdtemp(prefix="mavlink_fuzz_"))
    docs = swarm_documents(SQUARE, port_offset=plan.offset, homes=world.home_ned, altitude=5.0, log_dir=str(tmp),
                           extra=EXTRA, rate_hz=RATE_HZ)
    fn = f.embed_3d().to_frame("ned")
    window = n / rate
    out: dict = {"datagrams": n, "rate": rate, "window_s": window, "port_offset": plan.offset}
    start_at, procs = time.time() + 15.0, []
    async with SimBridge(f, world, plan, physics_hz=PHYSICS_HZ, seed=seed) as sim:
        def truth_error() -> float:
            g, _ = bearings(sim.fleet.pos, fn.edges)
            return float(bearing_error(g, fn.bearings))

        def sim_counters() -> list[dict]:
            return [dict(c) for c in sim.counters]
        try:
            stats = await start_dumping_daemons(__file__, docs, tmp, start_at, 3600.0, procs, sim, ROOT)
            progress(f"flying; settling {settle:.0f} s, then calm {window:.1f} s and fuzz {window:.1f} s")
            await asyncio.sleep(settle)
            fs = stats[FOLLOWER]
            sysid = str(docs[FOLLOWER]["vehicle"]["sysid"])

            async def window_run(fuzz: bool) -> dict:
                s0, c0 = fs.read(), sim_counters()
                t0 = time.time()
                proc = None
                if fuzz:
                    spec = {"n": n, "rate": rate, "seed": seed, "host": "127.0.0.1", "target": int(sysid),
                            "daemon_port": s0["local"][1],
                            "sim_ports": [p for k in range(sim.n) for p in (plan.vehicle_offboard(k),
                                                                            plan.vehicle_gcs(k))]}
                    proc = subprocess.Popen([sys.executable, __file__, "--sender", json.dumps(spec)],
                                            stdout=subprocess.PIPE, text=True)
                err, rss_sim, rss_dmn, bad_modes, targets = [], [], [], Counter(), Counter()
                while True:
                    await asyncio.sleep(0.1)
                    err.append(truth_error())
                    rss_sim.append(rss_mb())
                    rss_dmn.append(proc_rss_mb(procs[FOLLOWER].pid))
                    for k in range(sim.n):
                        if sim.mode(k) != "OFFBOARD" or not sim.armed(k):
                            bad_modes[f"{k}:{sim.mode(k)}:{'armed' if sim.armed(k) else 'disarmed'}"] += 1
                    if len(err) % 5 == 0:
                        s = fs.read()
                        targets[json.dumps(s.get("peers", {}).get(sysid))] += 1
                    if proc is None and time.time() - t0 >= window:
                        break
                    if proc is not None and proc.poll() is not None:
                        break
                sender = None
                if proc is not None:
                    sender = json.loads(proc.communicate()[0].strip().splitlines()[-1])
                    await asyncio.sleep(0.5)
                s1, c1 = fs.read(), sim_counters()
                return {"truth_error_median": float(np.median(err)), "truth_error_max": float(np.max(err)),
                        "sim_rss_mb": [rss_sim[0], max(rss_sim)], "daemon_rss_mb": [rss_dmn[0], max(rss_dmn)],
                        "daemon_peer_for_vehicle": dict(targets), "daemon_remote": [s0.get("remote"), s1.get("remote")],
                        "daemon_link": {k: v - s0["stats"].get(k, 0) for k, v in s1["stats"].items()
                                        if v - s0["stats"].get(k, 0)},
                        "daemon_autopilots": s1.get("autopilots"), "daemon_mode": s1["mode"],
                        "sim": [{k: v - a.get(k, 0) for k, v in b.items() if v - a.get(k, 0)} for a, b in zip(c0, c1)],
                        "not_offboard_armed": dict(bad_modes), "sender": sender}

            out["calm"] = await window_run(False)
            progress(f"calm: error {out['calm']['truth_error_median']:.3f}")
            out["fuzz"] = await window_run(True)
            out["modes_after"] = [sim.mode(k) for k in range(sim.n)]
            out["armed_after"] = [bool(sim.armed(k)) for k in range(sim.n)]
            out["sim_alive"] = sim._task is not None and not sim._task.done()
        finally:
            errs = await stop_daemons(procs)
    out["exit_codes"] = [p.returncode for p in procs]
    if any(out["exit_codes"]):
        out["stderr"] = errs
    return out


def report(out: dict) -> str:
    c, f = out["calm"], out["fuzz"]
    s = f["sender"]
    back = {"sim socket": s["received_sim_socket"], "daemon socket": s["received_daemon_socket"]}
    return "\n".join([
        f"fuzz: {s['sent']} datagrams in {s['wall_s']:.1f} s ({s['rate']:.0f}/s), send errors {s['send_errors']}",
        f"exit codes {out['exit_codes']}, simulator alive {out['sim_alive']}, modes after {out['modes_after']}, "
        f"armed {out['armed_after']}; not OFFBOARD+armed samples during the fuzz: {f['not_offboard_armed']}",
        f"RSS simulator {f['sim_rss_mb'][0]:.1f} -> max {f['sim_rss_mb'][1]:.1f} MB; "
        f"fuzzed daemon {f['daemon_rss_mb'][0]:.1f} -> max {f['daemon_rss_mb'][1]:.1f} MB",
        f"daemon's address for its vehicle (samples): {f['daemon_peer_for_vehicle']}; its link remote "
        f"before/after {f['daemon_remote']}; autopilots heard {f['daemon_autopilots']}",
        f"received back by the fuzz sockets (message id: count): {back}; "
        f"setpoints (id {SETPOINT_ID}) among them: "
        f"{sum(int(b.get(str(SETPOINT_ID), 0)) for b in back.values())}",
        f"daemon link counters during the fuzz: {f['daemon_link']}",
        f"simulator counters during the fuzz (per vehicle): {f['sim']}",
        f"truth bearing error (median / max): calm {c['truth_error_median']:.3f} / {c['truth_error_max']:.3f}, "
        f"fuzz {f['truth_error_median']:.3f} / {f['truth_error_max']:.3f}"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--datagrams", type=int, default=1_000_000)
    ap.add_argument("--rate", type=float, default=5000.0, help="datagrams per second (both targets together)")
    ap.add_argument("--settle", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json")
    ap.add_argument("--daemon", nargs=4, metavar=("DOC_JSON", "STATS_JSON", "START_AT", "DURATION"))
    ap.add_argument("--sender", metavar="SPEC_JSON")
    a = ap.parse_args(argv)
    if a.sender:
        print(json.dumps(run_sender(json.loads(a.sender))))
        return 0
    os.environ.setdefault("MAVLINK20", "1")
    if a.daemon:
        doc, sp, start, dur = a.daemon
        return asyncio.run(run_daemon(doc, sp, float(start), float(dur)))
    t0 = time.time()
    load0 = os.getloadavg()
    out = asyncio.run(fly(a.datagrams, a.rate, a.settle, a.seed))
    out["loadavg_before"], out["loadavg_after"], out["wall_s"] = load0, os.getloadavg(), time.time() - t0
    print(report(out))
    print(f"load average before {load0}, after {out['loadavg_after']}; wall {out['wall_s']:.0f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
