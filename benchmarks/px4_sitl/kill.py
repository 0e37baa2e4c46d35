"""SIGKILL a flying daemon on real PX4 SITL (or the built-in simulator): the autopilot's offboard-loss
failsafe takes over, then the restarted daemon rejoins.

One vehicle (agent 1 of the triangle: a leader holding its reference 5 m up), one `offboard run`
daemon whose link runs through a recording relay here (the arrival time and fields of every
setpoint the daemon sent), and an observer on the autopilot's GCS link (MAVLink, sysid 250):
COM_OF_LOSS_T and COM_OBL_RC_ACT read with PARAM_REQUEST_READ, HEARTBEAT asked for at 20 Hz with
MAV_CMD_REQUEST_MESSAGE (so a mode change is seen within ~50 ms, not PX4's 1 Hz), STATUSTEXT.
Steps: fly until OFFBOARD and above 4 m, 3 s more; SIGKILL the daemon; the time from the last
setpoint the relay passed on to the first HEARTBEAT not in OFFBOARD, and that mode; 2 s in the
failsafe; restart the daemon (same config, same --start-at); time to OFFBOARD, setpoint
continuity; 5 s of flight; SIGINT (exit code, the on-stop HOLD).

    python benchmarks/px4_sitl/kill.py --out /tmp/kill                 # PX4 SIH (private namespace, root)
    python benchmarks/px4_sitl/kill.py --out /tmp/kill --backend sim   # the built-in simulator
    options: --obl-act N (COM_OBL_RC_ACT set at boot, default 5 = Hold; -1 keeps the autopilot's own)

Prints one JSON line of figures (also OUT/kill.json).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

os.environ.setdefault("MAVLINK20", "1")

from offboard import px4_sitl  # noqa: E402
from offboard.demo.setup import swarm_documents  # noqa: E402

TRIANGLE = ROOT / "configs" / "drones" / "px4-sitl" / "triangle.yaml"
HOMES = [(4.0, 0.0), (4.0, 4.0), (-2.0, 5.0)]  # as setups.yaml "triangle"; only agent 1 flies
SETPOINT_ID = 84
OBSERVER_SYSID = 250


class Relay:
    """UDP between the autopilot's offboard link and the daemon: ``vehicle_port`` is where the
    autopilot sends (the daemon's usual port), the daemon listens on ``daemon_port``. Records every
    SET_POSITION_TARGET_LOCAL_NED the daemon sends: (UNIX time, type_mask, x, y, z, vx, vy, vz)."""

    def __init__(self, vehicle_port: int, daemon_port: int):
        from pymavlink.dialects.v20 import common as mavlink2
        self.vehicle_port, self.daemon_port = vehicle_port, daemon_port
        self.vehicle_addr = None
        self.setpoints: list[tuple] = []
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.a = self.b = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        relay = self

        class FromVehicle(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                relay.vehicle_addr = addr
                relay.b.sendto(data, ("127.0.0.1", relay.daemon_port))

        class FromDaemon(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                now = time.time()
                p = relay.parser
                p.buf, p.buf_index = bytearray(), 0
                for m in p.parse_buffer(data) or []:
                    if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                        relay.setpoints.append((now, m.type_mask, m.x, m.y, m.z, m.vx, m.vy, m.vz))
                if relay.vehicle_addr is not None:
                    relay.a.sendto(data, relay.vehicle_addr)

            def error_received(self, exc):  # the daemon was killed: ICMP port unreachable
                pass

        self.a, _ = await loop.create_datagram_endpoint(FromVehicle, local_addr=("127.0.0.1", self.vehicle_port))
        self.b, _ = await loop.create_datagram_endpoint(FromDaemon, local_addr=("127.0.0.1", 0))

    def close(self) -> None:
        for t in (self.a, self.b):
            if t is not None:
                t.close()

    def last_before(self, t: float) -> tuple | None:
        before = [s for s in self.setpoints if s[0] <= t]
        return before[-1] if before else None

    def after(self, t: float) -> list[tuple]:
        return [s for s in self.setpoints if s[0] > t]


class Observer:
    """The GCS-link observer: modes (HEARTBEAT of the autopilot component), STATUSTEXT, positions."""

    def __init__(self, port: int, sysid: int):
        self.port, self.sysid = port, sysid
        self.modes: list[tuple] = []  # (UNIX time, mode, armed)
        self.texts: list[tuple] = []  # (UNIX time, severity, text)
        self.positions: list[tuple] = []  # (UNIX time, x, y, z, vx, vy, vz) LOCAL_POSITION_NED

    async def open(self) -> None:
        from offboard.mavlink.link import MavlinkLink
        from offboard.mavlink.px4 import MavlinkVehicle, mode_name
        self.link = await MavlinkLink.open(f"udpin://127.0.0.1:{self.port}", source_system=OBSERVER_SYSID,
                                           source_component=190)
        self.v = MavlinkVehicle(self.link, self.sysid)
        self._mode_name = mode_name

        def on(m):
            if m.get_srcSystem() != self.sysid:
                return
            name, now = m.get_type(), time.time()
            if name == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.modes.append((now, mode_name(m.custom_mode), bool(m.base_mode & 128)))
            elif name == "STATUSTEXT":
                self.texts.append((now, int(m.severity), str(m.text)))
            elif name == "LOCAL_POSITION_NED":
                self.positions.append((now, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        self.link.add_listener(on)
        self.tasks = [asyncio.create_task(self.v.run()), asyncio.create_task(self._poll())]
        await self.v.wait_heartbeat(30.0)

    async def _poll(self, hz: float = 20.0) -> None:
        from pymavlink.dialects.v20 import common as mavlink2
        while not self.link.closed:
            self.link.send(self.link.mav.command_long_encode(self.sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                                             mavlink2.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0))
            await asyncio.sleep(1.0 / hz)

    def mode(self) -> tuple | None:
        return self.modes[-1] if self.modes else None

    def position(self) -> tuple | None:
        return self.positions[-1] if self.positions else None

    async def wait(self, pred, timeout: float) -> bool:
        end = time.time() + timeout
        while time.time() < end:
            if pred():
                return True
            await asyncio.sleep(0.02)
        return pred()

    async def close(self) -> None:
        for t in self.tasks:
            t.cancel()
        await self.link.close()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def daemon(cfg: Path, start_at: float, out: Path, name: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "offboard.cli", "run", str(cfg), "--start-at", f"{start_at:.3f}"],
                            stdout=open(out / f"{name}.out", "wb"), stderr=subprocess.STDOUT, cwd=ROOT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _sp(s: tuple) -> dict:
    return {"t": s[0], "type_mask": s[1], "pos": [round(v, 3) for v in s[2:5]], "vel": [round(v, 3) for v in s[5:8]]}


async def run(out: Path, backend: str, obl_act: int, first: int | None, lead: float) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    sim = backend == "sim"
    params = {} if obl_act < 0 else {"COM_OBL_RC_ACT": obl_act}
    homes_ne = HOMES
    if sim:
        from offboard.core.ports import PortPlan
        from offboard.ports import find_free_offset
        from trial import SimSwarm
        first = find_free_offset(3) if first is None else first
        plan = PortPlan(first)
        swarm = SimSwarm(TRIANGLE, homes_ne, out / "sim", first, params, seed=1)
        sysid, vehicle_port, gcs_port = 1, plan.client_offboard(0), plan.gcs()
    else:
        build = px4_sitl.find_build()
        if build is None:
            raise SystemExit(px4_sitl.why_unavailable())
        first = px4_sitl.free_first_index(1) if first is None else first
        if first is None:
            raise SystemExit("no free PX4 instance index")
        swarm = px4_sitl.SihSwarm(build, homes_ne[:1], out / "px4", first=first, params=params)
        sysid, vehicle_port, gcs_port = first + 1, 14540 + first, 14550
    daemon_port = free_udp_port()
    homes_ned = np.array([[h[0], h[1], 0.0] for h in homes_ne])
    doc = swarm_documents(TRIANGLE, port_offset=first, law="ndo_px4", setpoint="velocity", rate_hz=50.0,
                          homes=homes_ned, altitude=5.0, log_dir=str(out / "logs"), host="127.0.0.1")[0]
    doc["vehicle"].update(sysid=sysid, url=f"udpin://127.0.0.1:{daemon_port}")
    cfg = out / "drone1.yaml"
    cfg.write_text(yaml.safe_dump(doc, sort_keys=False))
    res: dict = {"backend": backend, "sysid": sysid, "params_set": params}
    res["boot_s"] = round(swarm.start(), 2)
    relay, obs, procs = Relay(vehicle_port, daemon_port), Observer(gcs_port, sysid), []
    t_kill = t_restart = float("nan")
    try:
        await relay.start()
        await obs.open()
        res["COM_OF_LOSS_T"] = float(await obs.v.get_param("COM_OF_LOSS_T"))
        res["COM_OBL_RC_ACT"] = int(await obs.v.get_param("COM_OBL_RC_ACT"))
        try:
            await obs.v.request_message_interval(32, 10.0, timeout=0.5, retries=1)  # LOCAL_POSITION_NED 10 Hz
        except Exception as exc:  # the default rate is enough for the altitude checks
            res["position_rate_request"] = str(exc)
        start_at = time.time() + lead
        procs.append(daemon(cfg, start_at, out, "daemon1"))
        ok = await obs.wait(lambda: obs.mode() is not None and obs.mode()[1] == "OFFBOARD"
                            and obs.position() is not None and -obs.position()[3] > 4.0
                            and time.time() > start_at + 3.0, lead + 60.0)
        if not ok:
            raise RuntimeError(f"not flying: mode {obs.mode()}, position {obs.position()}")
        t0 = time.time()
        n0 = len(obs.modes)
        await asyncio.sleep(2.0)
        res["heartbeats_per_s"] = round((len(obs.modes) - n0) / (time.time() - t0), 1)

        # ---- SIGKILL
        t_kill = time.time()
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait()
        ok = await obs.wait(lambda: obs.mode()[1] != "OFFBOARD", 10.0)
        last = relay.last_before(t_kill + 0.5)
        t_fs, fs_mode, fs_armed = next(m for m in obs.modes if m[0] > t_kill and m[1] != "OFFBOARD") if ok else \
            (float("nan"), obs.mode()[1], obs.mode()[2])
        last_offboard_hb = max((m[0] for m in obs.modes if m[0] < t_fs and m[1] == "OFFBOARD"), default=float("nan"))
        pos_fs = obs.position()
        res["kill"] = {"last_setpoint_before_kill_s": round(t_kill - last[0], 3), "failsafe_mode": fs_mode,
                       "armed": fs_armed, "last_setpoint_to_failsafe_s": round(t_fs - last[0], 3),
                       "last_offboard_heartbeat_to_failsafe_s": round(t_fs - last_offboard_hb, 3),
                       "altitude_m": round(-pos_fs[3], 2), "last_setpoint": _sp(last),
                       "statustext": [[round(t - last[0], 3), sev, txt] for t, sev, txt in obs.texts
                                      if t > t_kill - 0.5]}
        await asyncio.sleep(2.0)
        pos_hold = obs.position()
        res["kill"]["drift_in_failsafe_m"] = round(float(np.linalg.norm(np.subtract(pos_hold[1:4], pos_fs[1:4]))), 3)
        res["kill"]["mode_after_2s"] = obs.mode()[1]

        # ---- restart
        t_restart = time.time()
        procs.append(daemon(cfg, start_at, out, "daemon1-restart"))
        ok = await obs.wait(lambda: obs.mode()[1] == "OFFBOARD", 60.0)
        t_off = time.time()
        if not ok:
            raise RuntimeError(f"the restarted daemon did not re-enter OFFBOARD: {obs.mode()}")
        await asyncio.sleep(5.0)
        mode_flying = obs.mode()[1]
        t_stop = time.time()  # the rejoin's window ends here: the on-stop hold is not part of it
        procs[1].send_signal(signal.SIGINT)
        for _ in range(300):
            if procs[1].poll() is not None:
                break
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.5)
        sps = [sp for sp in relay.after(t_restart) if sp[0] < t_stop]
        masks = np.array([sp[1] for sp in sps], int)
        pos_used, vel_used = (masks & 7) == 0, (masks & 56) == 0  # type_mask ignore bits (PX4 facts)
        pos = np.array([sp[2:5] for sp in sps])[pos_used]
        vel = np.array([sp[5:8] for sp in sps])[vel_used]
        pos_at_restart = obs.positions[max(i for i, p in enumerate(obs.positions) if p[0] <= t_restart)]
        last_pos = np.array(last[2:5]) if (last[1] & 7) == 0 else np.full(3, np.nan)

        def norm(a) -> float | None:
            return round(float(np.linalg.norm(a)), 3) if np.size(a) else None

        def largest_step(a) -> float | None:
            return round(float(np.max(np.linalg.norm(np.diff(a, axis=0), axis=1))), 3) if len(a) > 1 else None

        res["rejoin"] = {
            "restart_to_offboard_s": round(t_off - t_restart, 2),  # includes the process start
            "first_setpoint_to_offboard_s": round(t_off - sps[0][0], 2), "mode_flying": mode_flying,
            "first_setpoint": _sp(sps[0]), "first_position_setpoint": _sp(sps[int(np.argmax(pos_used))])
            if pos_used.any() else None, "vehicle_at_restart": [round(v, 3) for v in pos_at_restart[1:4]],
            "first_position_target_to_vehicle_m": norm(pos[0] - pos_at_restart[1:4]) if len(pos) else None,
            "first_position_target_to_last_before_kill_m": norm(pos[0] - last_pos) if len(pos) else None,
            "largest_position_target_step_m": largest_step(pos),
            # between consecutive velocity commands (a position target's velocity is feed-forward)
            "largest_velocity_step_mps": largest_step(np.array([sp[5:8] for sp in sps])[vel_used & ~pos_used]),
            "max_speed_setpoint_mps": round(float(np.max(np.linalg.norm(vel, axis=1))), 3) if len(vel) else None,
            "setpoint_kinds": sorted({int(m) for m in masks}), "setpoints_first_5s": len(sps)}
        res["stop"] = {"exit_code": procs[1].returncode, "final_mode": obs.mode()[1]}
        try:
            lines = (out / "daemon1-restart.out").read_text(errors="replace").strip().splitlines()
            res["stop"]["summary"] = json.loads(lines[-1])
        except (OSError, IndexError, json.JSONDecodeError):
            pass
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        relay.close()
        if getattr(obs, "link", None) is not None:
            await obs.close()
        swarm.stop()
        if not sim:
            import shutil
            shutil.rmtree(out / "px4" / "px4", ignore_errors=True)
    (out / "setpoints.json").write_text(json.dumps({"t_kill": t_kill, "t_restart": t_restart,
                                                    "setpoints": relay.setpoints}))
    (out / "kill.json").write_text(json.dumps(res, indent=1, default=float))
    return res


def main(argv=None) -> int:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--backend", choices=("px4", "sim"), default="px4")
    p.add_argument("--obl-act", type=int, default=5, help="COM_OBL_RC_ACT set at boot (default 5, Hold; -1: keep)")
    p.add_argument("--first-index", type=int, default=None, help="PX4 instance index / simulator port offset")
    p.add_argument("--lead", type=float, default=15.0, help="seconds from daemon start to mission start")
    p.add_argument("--host-network", action="store_true", help="PX4 on the host network (ports must be free)")
    a = p.parse_args(argv)
    if a.backend == "px4" and not a.host_network:
        px4_sitl.enter_private_network()
    res = asyncio.run(run(a.out.resolve(), a.backend, a.obl_act, a.first_index, a.lead))
    print(json.dumps(res, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
