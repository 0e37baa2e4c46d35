"""Fly one PX4 SIH vehicle through a fixed setpoint script and record what it does.

Plain pymavlink on the offboard link (udpin 14540+i) plus the SIH display link (udpin 19410+i,
HIL_STATE_QUATERNION truth at 25 Hz). LOCAL_POSITION_NED, ATTITUDE_QUATERNION and ATTITUDE_TARGET
are asked for at 50 Hz (MAV_CMD_SET_MESSAGE_INTERVAL). 50 Hz setpoints; OFFBOARD after > 1 s of
stream (confirmed from HEARTBEAT main mode 6), arm, climb to 5 m, then the script (``script()``):
position hold 5 s; velocity steps N +1 +2 -1 -2, E the same (height held by a z position
setpoint, mask 3555), D -0.5 +0.5 -1 +1 m/s (pure velocity), 4 s each with 2 s zero-velocity
gaps; acceleration steps (mask 3135) +-1 m/s^2 N and E, 1.5 s each, 2 s zero-velocity recovery;
30 s zero-velocity hover; 30 s position hold; land. About 2 min 55 s from start to landed.
A velocity-only segment that lets the height fall below 2 m ends early and a "recover" segment
(position hold at 5 m) is inserted.

Run (instances 6 and 7 only on the shared machine; one run at a time):

    SIH_FIRST=6 /work/shared/px4-sitl/start-sih.sh 1 .venv/bin/python benchmarks/px4_sitl/identify.py \
        --instance 6 --out /tmp/px4-ident/run1 --export tests/data/px4_sih/run1

--out gets the raw full-rate records (setpoints.csv, lpn.csv, truth.csv, attitude.csv,
attitude_target.csv, heartbeat.csv, segments.csv, events.txt, meta.json); --export writes the
committed 25 Hz files (``sih_trace.export``). ``--export-only --out DIR --export PREFIX`` redoes
the export from a raw folder. ``--no-truth --pure-velocity`` is a dry run against ``offboard sim``
(no SIH display link; sim_bridge takes no per-axis masks).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import pathlib
import select
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import sih_trace  # noqa: E402

ALLOWED_INSTANCES = (6, 7)  # the shared machine: others fly 0-5 and 8-9
RATE_HZ = 50.0
ALT_M = 5.0
STEP_S, GAP_S = 4.0, 2.0
ACC_S, ACC_GAP_S = 1.5, 2.0
HOVER_S = 30.0
NAN = float("nan")
SP_COLS = ["px", "py", "pz", "vx", "vy", "vz", "ax", "ay", "az"]
IGNORE_BITS = (1, 2, 4, 8, 16, 32, 64, 128, 256)  # x y z vx vy vz ax ay az
YAW_IGNORE = 1024 | 2048


def type_mask(sp) -> int:
    """type_mask of a 9-vector (px py pz vx vy vz ax ay az, NaN = ignored), no yaw, no yaw rate:
    position 3576, velocity 3527, acceleration 3135, horizontal velocity + height 3555."""
    return YAW_IGNORE | sum(b for b, v in zip(IGNORE_BITS, sp) if math.isnan(v))


def sp9(pos=(NAN,) * 3, vel=(NAN,) * 3, acc=(NAN,) * 3) -> tuple:
    return tuple(float(v) for v in (*pos, *vel, *acc))


def script(hold_ned, pure: bool = False) -> list[tuple[str, tuple | None, float]]:
    """(name, 9-vector setpoint or None = hold the current estimate, duration s). Horizontal steps
    and their gaps hold the height with a z position setpoint (mask 3555); vertical steps, the
    acceleration steps (mask 3135) and hover_vel are pure velocity / acceleration setpoints."""
    z0 = hold_ned[2]
    hz, vz = ((NAN, NAN, NAN), 0.0) if pure else ((NAN, NAN, z0), NAN)  # pure: sim_bridge takes no mixed masks
    segs = [("hold", sp9(pos=hold_ned), 5.0)]
    h_gap = sp9(pos=hz, vel=(0.0, 0.0, vz))
    for axis, amps in ((0, (1, 2, -1, -2)), (1, (1, 2, -1, -2))):
        for a in amps:
            v = [0.0, 0.0, vz]
            v[axis] = float(a)
            segs += [(f"v{'ne'[axis]}{a:+g}", sp9(pos=hz, vel=v), STEP_S), ("gap", h_gap, GAP_S)]
    for a in (-0.5, 0.5, -1, 1):  # up first: the vehicle stays above 5 m
        segs += [(f"vd{a:+g}", sp9(vel=(0.0, 0.0, a)), STEP_S), ("gap", sp9(vel=(0.0, 0.0, 0.0)), GAP_S)]
    for axis in (0, 1):
        for a in (1.0, -1.0):
            acc = [0.0, 0.0, 0.0]
            acc[axis] = a
            segs += [(f"a{'ne'[axis]}{a:+g}", sp9(acc=acc), ACC_S), ("gap", h_gap, ACC_GAP_S)]
    segs += [("hover_vel", sp9(vel=(0.0, 0.0, 0.0)), HOVER_S), ("hover_pos", None, HOVER_S)]
    return segs


class Flight:
    def __init__(self, args):
        i = args.instance
        self.args = args
        self.t0 = time.monotonic()
        self.m = mavutil.mavlink_connection(f"udpin:0.0.0.0:{14540 + i}", source_system=250, source_component=191)
        self.truth = None if args.no_truth else mavutil.mavlink_connection(f"udpin:0.0.0.0:{19410 + i}",
                                                                            source_system=250, source_component=192)
        self.sysid = None
        self.sp_rows, self.lpn_rows, self.truth_rows, self.hb_rows, self.events = [], [], [], [], []
        self.att_rows, self.att_sp_rows = [], []
        self.custom_mode = None
        self.base_mode = 0
        self.landed_state = None
        self.lpn = None
        self.seg = -1
        self.next_hb = 0.0
        self.next_req = 0.0

    def now(self) -> float:
        return time.monotonic() - self.t0

    def log(self, text: str) -> None:
        line = f"{self.now():8.3f} {text}"
        self.events.append(line)
        print(f"[identify] {line}", flush=True)

    # -------------------------------------------------------------- receive
    def poll(self, timeout: float) -> None:
        socks = [self.m.port] + ([self.truth.port] if self.truth else [])
        r, _, _ = select.select(socks, [], [], max(0.0, timeout))
        if self.m.port in r:
            self._drain(self.m, self._on_msg)
        if self.truth and self.truth.port in r:
            self._drain(self.truth, self._on_truth)

    def _drain(self, conn, handler) -> None:
        while True:
            msg = conn.recv_match(blocking=False)
            if msg is None:
                return
            handler(msg)

    def _on_msg(self, msg) -> None:
        t = msg.get_type()
        src = msg.get_srcSystem()
        if t == "HEARTBEAT" and msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4 and msg.get_srcComponent() == 1:
            if self.sysid is None:
                self.sysid = src
                self.log(f"PX4 sysid {src}")
            self.custom_mode, self.base_mode = msg.custom_mode, msg.base_mode
            self.hb_rows.append((self.now(), msg.custom_mode, msg.base_mode, msg.system_status))
        elif src != self.sysid:
            return
        elif t == "LOCAL_POSITION_NED":
            self.lpn = msg
            self.lpn_rows.append((self.now(), msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        elif t == "ATTITUDE_QUATERNION":
            self.att_rows.append((self.now(), msg.time_boot_ms, msg.q1, msg.q2, msg.q3, msg.q4))
        elif t == "ATTITUDE_TARGET":
            q = msg.q
            self.att_sp_rows.append((self.now(), msg.time_boot_ms, q[0], q[1], q[2], q[3], msg.thrust))
        elif t == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif t == "COMMAND_ACK":
            self.log(f"ACK command {msg.command} result {msg.result}")
        elif t == "STATUSTEXT":
            self.log(f"STATUSTEXT {msg.text}")
        elif t == "GPS_GLOBAL_ORIGIN":
            self.origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif t == "HOME_POSITION":
            self.home_msg = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3, msg.x, msg.y, msg.z)

    def _on_truth(self, msg) -> None:
        if msg.get_type() == "HIL_STATE_QUATERNION":
            q = msg.attitude_quaternion
            self.truth_rows.append((self.now(), msg.time_usec, msg.lat, msg.lon, msg.alt,
                                    msg.vx, msg.vy, msg.vz, q[0], q[1], q[2], q[3]))

    # -------------------------------------------------------------- send
    def main_mode(self) -> int | None:
        return None if self.custom_mode is None else (self.custom_mode >> 16) & 0xFF

    def armed(self) -> bool:
        return bool(self.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def command(self, cmd: int, *p) -> None:
        p = list(p) + [0.0] * (7 - len(p))
        self.m.mav.command_long_send(self.sysid, 1, cmd, 0, *p)

    def send_setpoint(self, sp) -> None:
        now = self.now()
        self.m.mav.set_position_target_local_ned_send(
            int(now * 1e3) & 0xFFFFFFFF, self.sysid, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, type_mask(sp),
            *sp, NAN, NAN)
        self.sp_rows.append((now, self.seg, *sp))
        if now >= self.next_hb:
            self.m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                      mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self.next_hb = now + 1.0

    def stream(self, sp, until) -> bool:
        """Send the 9-vector ``sp`` at 50 Hz until ``until()`` is true (True) or it times out (False)."""
        period = 1.0 / RATE_HZ
        nxt = self.now()
        while True:
            res = until()
            if res is not None:
                return res
            t = self.now()
            if t >= nxt:
                self.send_setpoint(sp)
                nxt += period
                if nxt < t - period:  # fell behind: do not burst
                    nxt = t + period
            self.poll(nxt - self.now())

    # -------------------------------------------------------------- flight
    def run(self) -> int:
        a = self.args
        self.log(f"waiting for PX4 on udp {14540 + a.instance}")
        deadline = self.now() + 30
        while self.sysid is None or self.lpn is None:
            if self.now() > deadline:
                self.log("no PX4 heartbeat/LOCAL_POSITION_NED")
                return 2
            if self.sysid is not None and self.now() >= self.next_req:
                self.command(511, 32, 1e6 / 50)   # SET_MESSAGE_INTERVAL LOCAL_POSITION_NED 50 Hz
                self.next_req = self.now() + 1.0
            self.poll(0.5)
        if self.sysid != a.instance + 1:
            self.log(f"warning: sysid {self.sysid} != instance + 1")
        self.command(511, 32, 1e6 / 50)
        self.command(511, 31, 1e6 / 50)   # ATTITUDE_QUATERNION (PX4's estimate) 50 Hz
        self.command(511, 83, 1e6 / 50)   # ATTITUDE_TARGET 50 Hz
        self.command(511, 245, 2e5)   # EXTENDED_SYS_STATE 5 Hz
        self.command(512, 49)         # REQUEST_MESSAGE GPS_GLOBAL_ORIGIN
        self.command(512, 242)        # HOME_POSITION
        t_end = self.now() + 2.0
        while self.now() < t_end:
            self.poll(0.1)
        if self.truth and not self.truth_rows:
            self.log("no HIL_STATE_QUATERNION on the SIH display link")
            return 2
        x0, y0 = self.lpn.x, self.lpn.y
        climb = (x0, y0, -ALT_M)
        # proof of life > 1 s, then OFFBOARD (confirmed from HEARTBEAT), then arm
        t_mode = self.now() + 1.5
        state = {"next": t_mode}

        def offboard_taken():
            if self.main_mode() == 6:
                return True
            if self.now() > t_mode + 15:
                return False
            if self.now() >= state["next"]:
                self.command(176, 1, 6, 0)
                state["next"] = self.now() + 1.0
            return None
        if not self.stream(sp9(pos=climb), offboard_taken):
            self.log("OFFBOARD not taken")
            return 3
        self.log("OFFBOARD confirmed from HEARTBEAT")
        t_arm = self.now()
        state["next"] = t_arm

        def armed():
            if self.armed():
                return True
            if self.now() > t_arm + 10:
                return False
            if self.now() >= state["next"]:
                self.command(400, 1)
                state["next"] = self.now() + 1.0
            return None
        if not self.stream(sp9(pos=climb), armed):
            self.log("arming refused")
            return 3
        self.log("armed")
        t_climb = self.now()

        def at_altitude():
            if self.main_mode() != 6:
                return False
            lp = self.lpn
            if lp.z < -ALT_M + 0.15 and abs(lp.vz) < 0.15 and math.hypot(lp.vx, lp.vy) < 0.15:
                return True
            return False if self.now() > t_climb + 25 else None
        if not self.stream(sp9(pos=climb), at_altitude):
            self.log("climb failed")
            return self.land(4)
        self.log(f"at {ALT_M} m after {self.now() - t_climb:.1f} s")
        segs = script(climb, pure=a.pure_velocity)
        self.segments = []
        k = 0
        while segs:
            name, sp, dur = segs.pop(0)
            self.seg = k
            if sp is None:  # hold where the estimate is (height kept within 3-8 m)
                lp = self.lpn
                sp = sp9(pos=(lp.x, lp.y, min(max(lp.z, -8.0), -3.0)))
            t_s = self.now()
            self.segments.append((k, name, *sp, dur))
            self.log(f"segment {k} {name} {tuple(round(v, 3) for v in sp)} {dur} s")
            guard = math.isnan(sp[2]) and name != "recover"
            st = {"low": False}

            def done():
                if self.main_mode() != 6:
                    return False
                if guard and not -15.0 < self.lpn.z < -2.0:  # no height hold on this setpoint
                    self.log(f"height guard: z {self.lpn.z:.2f}; recover to {ALT_M} m")
                    st["low"] = True
                    return True
                return True if self.now() >= t_s + dur else None
            if not self.stream(sp, done):
                self.log(f"left OFFBOARD during segment {k} (mode {self.main_mode()})")
                return self.land(5)
            if st["low"]:
                segs.insert(0, ("recover", sp9(pos=(self.lpn.x, self.lpn.y, -ALT_M)), 6.0))
            k += 1
        return self.land(0)

    def land(self, rc: int) -> int:
        self.seg = -1
        self.log("landing")
        t_l = self.now()
        nxt = t_l
        while self.now() < t_l + 25:
            if self.custom_mode is not None and self.main_mode() == 4 and (self.custom_mode >> 24) & 0xFF == 6:
                if not self.armed() or self.landed_state == 1:
                    self.log(f"landed (landed_state {self.landed_state}, armed {self.armed()})")
                    break
            elif self.now() >= nxt:
                self.command(21)  # NAV_LAND
                nxt = self.now() + 1.0
            self.poll(0.1)
        else:
            self.log("landing not confirmed within 25 s")
        return rc

    def save(self, out: pathlib.Path, rc: int) -> None:
        out.mkdir(parents=True, exist_ok=True)

        def write(name, header, rows):
            with open(out / name, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(header)
                w.writerows(rows)
        write("setpoints.csv", ["t_wall", "seg", *SP_COLS], self.sp_rows)
        write("lpn.csv", ["t_wall", "time_boot_ms", "x", "y", "z", "vx", "vy", "vz"], self.lpn_rows)
        write("truth.csv", ["t_wall", "time_usec", "lat_e7", "lon_e7", "alt_mm", "vx_cms", "vy_cms", "vz_cms",
                            "q0", "q1", "q2", "q3"], self.truth_rows)
        write("attitude.csv", ["t_wall", "time_boot_ms", "q0", "q1", "q2", "q3"], self.att_rows)
        write("attitude_target.csv", ["t_wall", "time_boot_ms", "q0", "q1", "q2", "q3", "thrust"], self.att_sp_rows)
        write("heartbeat.csv", ["t_wall", "custom_mode", "base_mode", "system_status"], self.hb_rows)
        write("segments.csv", ["seg", "name", *SP_COLS, "duration"], getattr(self, "segments", []))
        (out / "events.txt").write_text("\n".join(self.events) + "\n")
        meta = {"instance": self.args.instance, "sysid": self.sysid, "rc": rc,
                "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "px4_version": px4_version(), "command": " ".join(sys.argv),
                "gps_global_origin": getattr(self, "origin", None), "home_position": getattr(self, "home_msg", None),
                "rate_hz": RATE_HZ}
        (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")


def px4_version() -> str | None:
    """The VERSION line of the PX4 package start-sih.sh unpacked (its run folder), if found."""
    for base in filter(None, [os.environ.get("PX4_BUILD"), os.environ.get("SIH_RUNDIR")]):
        for p in (pathlib.Path(base) / "VERSION", pathlib.Path(base) / "px4" / "VERSION"):
            if p.is_file():
                return p.read_text().strip()
    import tarfile
    pkg = pathlib.Path("/work/shared/px4-sitl/px4-sitl-sih-02e73e3b6f.tar.gz")
    if pkg.is_file():
        with tarfile.open(pkg) as tf:
            for m in tf.getmembers():
                if m.name.endswith("VERSION"):
                    return tf.extractfile(m).read().decode().strip()
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--instance", type=int, required=True, help="PX4 instance index (6 or 7 here)")
    ap.add_argument("--out", required=True, help="folder for the raw full-rate records")
    ap.add_argument("--export", help="prefix of the 25 Hz files to write, e.g. tests/data/px4_sih/run1")
    ap.add_argument("--export-only", action="store_true", help="only export from an existing --out folder")
    ap.add_argument("--no-truth", action="store_true", help="no SIH display link (dry run against sim_bridge)")
    ap.add_argument("--pure-velocity", action="store_true",
                    help="horizontal steps without the height setpoint (sim_bridge rejects per-axis masks)")
    ap.add_argument("--any-instance", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out)
    if a.export_only:
        sih_trace.export(out, a.export)
        return 0
    if a.instance not in ALLOWED_INSTANCES and not a.any_instance:
        ap.error(f"--instance must be one of {ALLOWED_INSTANCES} on this machine")
    fl = Flight(a)
    try:
        rc = fl.run()
    except KeyboardInterrupt:
        rc = 130
    fl.save(out, rc)
    print(f"[identify] raw records in {out} (rc {rc})", flush=True)
    if a.export and rc == 0 and not a.no_truth:
        sih_trace.export(out, a.export)
    return rc


if __name__ == "__main__":
    sys.exit(main())
