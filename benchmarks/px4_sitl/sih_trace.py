"""Recorded PX4 SIH traces (tests/data/px4_sih/): export from identify.py's raw records, load,
replay through sim_bridge's physics, step metrics, estimate-error statistics, the plot.

Committed files per run, times in PX4 seconds from the start of the script's first segment:
- ``<run>.csv.gz`` (gzip-compressed CSV, 5x smaller), 25 Hz at the truth samples: t, truth
  n e d vn ve vd (HIL_STATE_QUATERNION about the home = the first truth sample on the ground; its
  time_usec is 0, so samples are stamped at reception), PX4's estimate en ee ed evn eve evd
  (LOCAL_POSITION_NED interpolated to t), roll pitch yaw (rad, truth), eroll epitch (PX4's
  attitude estimate, ATTITUDE_QUATERNION), sroll spitch (its setpoint, ATTITUDE_TARGET).
- ``<run>_setpoints.csv``: seg, name, t_start (first send), px py pz vx vy vz ax ay az (nan = not
  controlled): one row per segment; every setpoint of a segment (sent at 50 Hz) is the same.

    python benchmarks/px4_sitl/sih_trace.py --fit      # the identified figures, replay vs PX4
    python benchmarks/px4_sitl/sih_trace.py --plot docs/results/px4-sitl/identification.png
"""

from __future__ import annotations

import csv
import dataclasses
import gzip
import io
import json
import math
import pathlib

import numpy as np

DATA = pathlib.Path(__file__).resolve().parents[2] / "tests" / "data" / "px4_sih"
RUNS = ("run1", "run2")
SP_COLS = ["px", "py", "pz", "vx", "vy", "vz", "ax", "ay", "az"]
COLS = ["t", "n", "e", "d", "vn", "ve", "vd", "en", "ee", "ed", "evn", "eve", "evd", "roll", "pitch", "yaw",
        "eroll", "epitch", "sroll", "spitch"]


# ------------------------------------------------------------------ export (raw -> committed)

def _read(path: pathlib.Path) -> tuple[list[str], list[list[str]]]:
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def _num(path: pathlib.Path) -> dict[str, np.ndarray]:
    head, rows = _read(path)
    return {h: np.array([float(r[i]) for r in rows]) for i, h in enumerate(head)}


def wall_to_px4(t_wall: np.ndarray, t_px4: np.ndarray, window_s: float = 2.5):
    """Map wall receive time -> PX4 time from messages PX4 stamped (LOCAL_POSITION_NED): PX4's
    lockstep clock runs a few % slower than the wall and unevenly, so a linear fit plus the lower
    envelope (transport delay ~0) of the residual per window, interpolated. Returns (map, residual
    envelope)."""
    c1, c0 = np.polyfit(t_px4, t_wall, 1)
    r = t_wall - (c0 + c1 * t_px4)
    cs, rs = [], []
    for a in np.arange(t_wall[0], t_wall[-1], window_s):
        m = (t_wall >= a) & (t_wall < a + window_s)
        if m.sum() >= 10:
            cs.append(float(np.mean(t_wall[m])))
            rs.append(float(np.min(r[m])))
    cs, rs = np.array(cs), np.array(rs)
    return (lambda tw: (np.asarray(tw) - np.interp(tw, cs, rs) - c0) / c1), rs


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def export(raw: pathlib.Path, prefix: str) -> None:
    from offboard.core.geodesy import GeoReference
    raw = pathlib.Path(raw)
    meta = json.loads((raw / "meta.json").read_text())
    lpn = _num(raw / "lpn.csv")
    tru = _num(raw / "truth.csv")
    _, sp_rows = _read(raw / "setpoints.csv")
    _, seg_rows = _read(raw / "segments.csv")
    # HIL_STATE_QUATERNION's time_usec is 0 on this link: truth is stamped by its receive time
    to_px4, env = wall_to_px4(lpn["t_wall"], lpn["time_boot_ms"] * 1e-3)
    # first send of every segment, in PX4 time
    first: dict[int, float] = {}
    for r in sp_rows:
        k = int(r[1])
        if k >= 0 and k not in first:
            first[k] = float(r[0])
    t_seg = {k: float(to_px4(t)) for k, t in first.items()}
    t0 = t_seg[0]
    t_end = float(to_px4(float(sp_rows[-1][0]))) + 0.02
    tt = to_px4(tru["t_wall"])
    home = GeoReference(tru["lat_e7"][0] * 1e-7, tru["lon_e7"][0] * 1e-7, tru["alt_mm"][0] * 1e-3)
    ned = home.to_ned(tru["lat_e7"] * 1e-7, tru["lon_e7"] * 1e-7, tru["alt_mm"] * 1e-3)
    vel = np.column_stack([tru["vx_cms"], tru["vy_cms"], tru["vz_cms"]]) * 1e-2
    att = quat_to_euler(np.column_stack([tru["q0"], tru["q1"], tru["q2"], tru["q3"]]))
    keep = (tt >= t0 - 1.0) & (tt <= min(t_end, max(t_seg.values()) + 31.0))
    tl = lpn["time_boot_ms"] * 1e-3
    tl, iu = np.unique(tl, return_index=True)
    est = np.column_stack([np.interp(tt[keep], tl, lpn[c][iu]) for c in ("x", "y", "z", "vx", "vy", "vz")])
    for name in ("attitude", "attitude_target"):  # PX4's estimate and setpoint: roll, pitch at tt
        q = _num(raw / f"{name}.csv")
        ta, ia = np.unique(q["time_boot_ms"] * 1e-3, return_index=True)
        e = quat_to_euler(np.column_stack([q[c][ia] for c in ("q0", "q1", "q2", "q3")]))
        est = np.column_stack([est] + [np.interp(tt[keep], ta, e[:, j]) for j in (0, 1)])
    out = pathlib.Path(prefix + ".csv.gz")
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = meta.get("command", "")
    with open(out, "wb") as raw_f, gzip.GzipFile(fileobj=raw_f, mode="wb", mtime=0, filename="") as gz, \
            io.TextIOWrapper(gz, encoding="utf-8", newline="\n") as f:
        f.write(f"# PX4 SIH trace (benchmarks/px4_sitl/identify.py), {meta.get('date')}, "
                f"{meta.get('px4_version')}\n")
        f.write(f"# command: {cmd}\n")
        f.write(f"# home (first truth sample) {home.lat_deg:.7f} {home.lon_deg:.7f} {home.alt_m:.3f}; "
                f"gps_global_origin {meta.get('gps_global_origin')}; PX4 time / wall time "
                f"{np.ptp(to_px4(lpn['t_wall'][[0, -1]])) / np.ptp(lpn['t_wall'][[0, -1]]):.4f}\n")
        f.write(",".join(COLS) + "\n")
        for t, p, v, e, a in zip(tt[keep] - t0, ned[keep], vel[keep], est, att[keep]):
            f.write(f"{t:.3f},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f},{v[0]:.2f},{v[1]:.2f},{v[2]:.2f},"
                    f"{e[0]:.3f},{e[1]:.3f},{e[2]:.3f},{e[3]:.3f},{e[4]:.3f},{e[5]:.3f},"
                    f"{a[0]:.4f},{a[1]:.4f},{a[2]:.4f},{e[6]:.4f},{e[7]:.4f},{e[8]:.4f},{e[9]:.4f}\n")
    with open(prefix + "_setpoints.csv", "w") as f:
        f.write("seg,name,t_start," + ",".join(SP_COLS) + "\n")
        for r in seg_rows:
            k = int(r[0])
            if k in t_seg:
                f.write(f"{k},{r[1]},{t_seg[k] - t0:.3f}," + ",".join(f"{float(v):.3f}" for v in r[2:11]) + "\n")
    print(f"[sih_trace] wrote {out} ({keep.sum()} rows) and {prefix}_setpoints.csv")


# ------------------------------------------------------------------ load

@dataclasses.dataclass
class Segment:
    seg: int
    name: str          # hold, vn+1 .. vd-1 (velocity steps), an+1 .. ae-1 (acceleration), gap, hover_vel, hover_pos
    t0: float
    t1: float          # start of the next segment (or the end of the trace)
    sp: np.ndarray     # px py pz vx vy vz ax ay az, NaN = not controlled

    @property
    def step(self) -> tuple[str, int, float] | None:
        """("v" | "a", axis, amplitude) of a step segment, else None."""
        if self.name[0] in "va" and self.name[1] in "ned" and self.name[2] in "+-":
            return self.name[0], "ned".index(self.name[1]), float(self.name[2:])
        return None


@dataclasses.dataclass
class Trace:
    name: str
    t: np.ndarray
    pos: np.ndarray    # truth (m, 3)
    vel: np.ndarray
    est_pos: np.ndarray
    est_vel: np.ndarray
    att: np.ndarray       # truth roll pitch yaw
    est_att: np.ndarray   # PX4's estimated roll pitch
    att_sp: np.ndarray    # PX4's attitude setpoint roll pitch
    segments: list[Segment]

    def segment(self, name: str) -> Segment:
        return next(s for s in self.segments if s.name == name)

    def window(self, s: Segment, a: float = 0.0, b: float | None = None) -> np.ndarray:
        """Mask of samples in [s.t0 + a, s.t0 + b) (b None: to the segment's end)."""
        hi = s.t1 if b is None else s.t0 + b
        return (self.t >= s.t0 + a) & (self.t < hi)


def load(name: str, folder: pathlib.Path = DATA) -> Trace:
    a = np.loadtxt(folder / f"{name}.csv.gz", delimiter=",", comments="#", skiprows=4, ndmin=2)
    _, rows = _read(folder / f"{name}_setpoints.csv")
    segs = []
    for i, r in enumerate(rows):
        t1 = float(rows[i + 1][2]) if i + 1 < len(rows) else float(a[-1, 0])
        segs.append(Segment(int(r[0]), r[1], float(r[2]), t1, np.array([float(x) for x in r[3:12]])))
    return Trace(name, a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7:10], a[:, 10:13], a[:, 13:16], a[:, 16:18],
                 a[:, 18:20], segs)


# ------------------------------------------------------------------ replay through the simulator

class RecordedBias:
    """Duck-typed EstimateModel for Fleet: the bias is the recorded estimate - truth of each trace
    (PX4's EKF error as an exogenous signal) on the replay's step grid, so the replay flies what PX4
    flew. ``update(dt)`` moves one grid step."""

    def __init__(self, traces: list[Trace], t_start: float, dt: float, steps: int):
        grid = t_start + dt * np.arange(steps + 2)
        self.bp = np.stack([np.column_stack([np.interp(grid, tr.t, tr.est_pos[:, j] - tr.pos[:, j]) for j in range(3)])
                            for tr in traces], axis=1)
        self.bv = np.stack([np.column_stack([np.interp(grid, tr.t, tr.est_vel[:, j] - tr.vel[:, j]) for j in range(3)])
                            for tr in traces], axis=1)
        self.i = 0

    def update(self, dt: float) -> None:
        self.i = min(self.i + 1, len(self.bp) - 1)

    def bias(self):
        return self.bp[self.i], self.bv[self.i]


def tilt_acceleration(att: np.ndarray) -> np.ndarray:
    """Horizontal thrust acceleration (m, 2) NED per unit vertical thrust g of roll, pitch, yaw (m, 3)."""
    from sim_bridge.dynamics import G
    r, p, y = att.T
    zb = np.column_stack([np.cos(y) * np.sin(p) * np.cos(r) + np.sin(y) * np.sin(r),
                          np.sin(y) * np.sin(p) * np.cos(r) - np.cos(y) * np.sin(r), np.cos(p) * np.cos(r)])
    return -zb[:, :2] / zb[:, 2:3] * G


def tilt_error_acceleration(tr: Trace) -> np.ndarray:
    """(m, 3) NED: the true thrust acceleration minus the one PX4 believes it makes, from the truth
    and the estimated attitude (same heading): PX4's attitude-estimate error as an acceleration."""
    est = np.column_stack([tr.est_att, tr.att[:, 2]])
    d = tilt_acceleration(tr.att) - tilt_acceleration(est)
    return np.column_stack([d, np.zeros(len(d))])


class RecordedDisturbance:
    """A plant (offboard.core.plants interface) adding each trace's tilt_error_acceleration to the
    thrust: the acceleration error PX4's attitude estimate causes, replayed."""

    def __init__(self, traces: list[Trace], t_start: float, dt: float, steps: int):
        grid = t_start + dt * np.arange(steps + 2)
        self.d = np.stack([np.column_stack([np.interp(grid, tr.t, e[:, j]) for j in range(3)])
                           for tr, e in ((tr, tilt_error_acceleration(tr)) for tr in traces)], axis=1)
        self.dt = dt

    def acceleration(self, t, p, v, u):
        i = min(int(round(t / self.dt)), len(self.d) - 1)  # the fleet's clock starts at 0 = t_start
        return u + self.d[i]  # every replayed vehicle flies throughout


def setpoint_of(s: Segment):
    from offboard.core.setpoint import Setpoint
    from sim_bridge.estimator import kinds_of
    from sim_bridge.dynamics import kind_name
    kind = kind_name(int(kinds_of(np.r_[s.sp, np.nan, np.nan][None])[0]))
    part = lambda v: v.copy() if np.isfinite(v).any() else None  # noqa: E731
    return Setpoint(kind, part(s.sp[0:3]), part(s.sp[3:6]), part(s.sp[6:9]))


def replay(traces: list[Trace], limits=None, delay=None, dt: float = 0.004, recorded_bias: bool = True,
           recorded_tilt: bool = True, t_start: float = 0.0, t_stop: float | None = None
           ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Fly every trace's setpoint sequence in one Fleet (vehicle k = traces[k]) from its recorded
    truth state at ``t_start`` (integrators 0), through a DelayLine; with ``recorded_bias`` the loop
    flies the recorded estimate (RecordedBias), with ``recorded_tilt`` the thrust carries the
    recorded attitude-estimate error (RecordedDisturbance). Returns per trace (pos, vel) at the
    trace's t (NaN outside [t_start, t_stop])."""
    from sim_bridge.estimator import DelayLine, DelayParams
    from sim_bridge.dynamics import Fleet, VehicleLimits
    limits = limits or VehicleLimits()
    delay = delay or DelayParams()
    n = len(traces)
    i0 = [int(np.searchsorted(tr.t, t_start)) for tr in traces]
    t_end = max(tr.t[-1] for tr in traces) if t_stop is None else t_stop
    steps = int(math.ceil((t_end - t_start) / dt)) + 1
    est = RecordedBias(traces, t_start, dt, steps) if recorded_bias else None
    plant = RecordedDisturbance(traces, t_start, dt, steps) if recorded_tilt else None
    fleet = Fleet(n, limits, np.array([tr.pos[i] for tr, i in zip(traces, i0)]), np.ones(n, bool),
                  plants=[plant] * n if plant else None, estimator=est)
    fleet.vel = np.array([tr.vel[i] for tr, i in zip(traces, i0)])
    line = DelayLine.from_params(n, delay)
    pushes = []
    for k, tr in enumerate(traces):
        segs = [s for s in tr.segments if s.t1 > t_start]
        pushes.append((t_start - 10.0, k, segs[0]))  # in effect at t_start, long enough ago
        pushes += [(s.t0, k, s) for s in segs[1:]]
    pushes.sort(key=lambda x: x[0])
    out = [(np.full((len(tr.t), 3), np.nan), np.full((len(tr.t), 3), np.nan)) for tr in traces]
    nxt = list(i0)
    j = 0
    t = t_start
    for _ in range(steps):
        while j < len(pushes) and pushes[j][0] <= t + 1e-9:
            line.push(pushes[j][0], pushes[j][1], setpoint_of(pushes[j][2]))
            j += 1
        for k, sp in line.due(t):
            fleet.command_setpoint(k, sp)
        fleet.step(dt)
        t += dt
        for k, tr in enumerate(traces):
            while nxt[k] < len(tr.t) and tr.t[nxt[k]] <= t + 1e-9:
                out[k][0][nxt[k]] = fleet.pos[k]
                out[k][1][nxt[k]] = fleet.vel[k]
                nxt[k] += 1
    return out


# ------------------------------------------------------------------ metrics

def step_segments(tr: Trace, kind: str = "v") -> list[Segment]:
    return [s for s in tr.segments if s.step is not None and s.step[0] == kind]


def step_metrics(t: np.ndarray, v: np.ndarray, s: Segment) -> dict:
    """Velocity step: steady gain (mean over the segment's last 1 s / setpoint), 63 % rise time
    (from the first send, of the step from the value at the start), v at 0.5 s and 1 s / setpoint."""
    _, ax, amp = s.step
    m = (t >= s.t0) & (t < s.t1)
    tt, vv = t[m] - s.t0, v[m, ax]
    v0 = vv[0]
    frac = (vv - v0) / (amp - v0)
    k = np.flatnonzero(frac >= 0.63)
    t63 = math.nan
    if k.size and k[0] > 0:
        i = k[0]
        t63 = float(tt[i - 1] + (0.63 - frac[i - 1]) / (frac[i] - frac[i - 1]) * (tt[i] - tt[i - 1]))
    return {"name": s.name, "axis": ax, "amp": amp, "t63": t63,
            "gain": float(np.mean(vv[tt >= tt[-1] - 1.0]) / amp),
            "v05": float(np.interp(0.5, tt, vv) / amp), "v1": float(np.interp(1.0, tt, vv) / amp)}


def accel_metrics(t: np.ndarray, v: np.ndarray, s: Segment) -> dict:
    """Acceleration step: mean acceleration over 0.3-1.2 s (line fit of v) and the velocity gained
    over the whole segment, both per unit setpoint."""
    _, ax, amp = s.step
    m = (t >= s.t0) & (t < s.t1)
    tt, vv = t[m] - s.t0, v[m, ax]
    w = (tt >= 0.3) & (tt <= 1.2)
    return {"name": s.name, "axis": ax, "amp": amp, "acc": float(np.polyfit(tt[w], vv[w], 1)[0] / amp),
            "dv": float((vv[-1] - vv[0]) / amp)}


def fidelity(traces: list[Trace], limits=None, delay=None, dt: float = 0.01, t_stop: float | None = None) -> dict:
    """Replay ``traces`` (recorded bias and tilt error on) and compare with PX4's truth.

    Per step segment: RMS velocity error (truth, the step's axes); for velocity steps the gain (mean
    over the last 1 s / setpoint) and the 63 % rise time, taken in the loop's own frame (truth +
    recorded velocity-estimate error: what PX4's and the replay's controllers see); for acceleration
    steps the mean acceleration over 0.3-1.2 s. Pooled per group (h: horizontal velocity steps, v:
    vertical, a: acceleration). Hover (when replayed): hover_vel_rms, the worst per-axis velocity
    RMS error on the zero-velocity hover (the drift PX4's velocity-estimate error causes), and
    hold_pos_err, the mean position error over the last 10 s of the position hold."""
    sims = replay(traces, limits, delay, dt=dt, t_stop=t_stop)
    rows = []
    out: dict = {"steps": rows, "sims": sims}
    for tr, (sp, sv) in zip(traces, sims):
        bias = tr.est_vel - tr.vel
        for s in step_segments(tr, "v") + step_segments(tr, "a"):
            kind, ax, _ = s.step
            w = tr.window(s)
            axes = [2] if (kind == "v" and ax == 2) else [0, 1]
            r = {"run": tr.name, "name": s.name, "group": "a" if kind == "a" else ("v" if ax == 2 else "h"),
                 "rms": float(np.sqrt(np.mean((sv[w][:, axes] - tr.vel[w][:, axes]) ** 2))), "n": int(w.sum())}
            if kind == "v":
                px, sm = step_metrics(tr.t, tr.est_vel, s), step_metrics(tr.t, sv + bias, s)
                r.update(gain_px4=px["gain"], gain_sim=sm["gain"], t63_px4=px["t63"], t63_sim=sm["t63"])
            else:
                px, sm = accel_metrics(tr.t, tr.vel, s), accel_metrics(tr.t, sv, s)
                r.update(acc_px4=px["acc"], acc_sim=sm["acc"])
            rows.append(r)
        if t_stop is None:
            w = tr.window(tr.segment("hover_vel"))
            e = float(np.sqrt(np.mean((sv[w] - tr.vel[w]) ** 2, axis=0)).max())
            out["hover_vel_rms"] = max(out.get("hover_vel_rms", 0.0), e)
            w = tr.window(tr.segment("hover_pos"), 20.0)
            e = float(np.linalg.norm(sp[w] - tr.pos[w], axis=1).mean())
            out["hold_pos_err"] = max(out.get("hold_pos_err", 0.0), e)
    for g in ("h", "v", "a"):
        rs = [r for r in rows if r["group"] == g]
        out[f"rms_{g}"] = float(np.sqrt(sum(r["rms"] ** 2 * r["n"] for r in rs) / sum(r["n"] for r in rs)))
        out[f"rms_{g}_max"] = max(r["rms"] for r in rs)
        if g == "a":
            d = [r["acc_sim"] - r["acc_px4"] for r in rs]
            out["acc_diff_max"] = float(np.max(np.abs(d)))
            out["acc_diff_mean"] = float(np.mean(d))
            continue
        dg = [r["gain_sim"] - r["gain_px4"] for r in rs]
        dt63 = [r["t63_sim"] - r["t63_px4"] for r in rs]
        out[f"gain_diff_{g}_max"] = float(np.max(np.abs(dg)))
        out[f"gain_diff_{g}_mean"] = float(np.mean(dg))
        out[f"t63_diff_{g}_mean"] = float(np.mean(dt63))
        out[f"t63_diff_{g}_max"] = float(np.max(np.abs(dt63)))
    return out


def step_section_end(traces: list[Trace]) -> float:
    """t where the step segments are over (the zero-velocity hover starts) in every trace."""
    return max(tr.segment("hover_vel").t0 for tr in traces)


def previous_model():
    """sim_bridge's defaults before the hover fit (VehicleLimits, DelayParams, EstimateParams; the
    estimate model's later parts, per-axis east figures, coupling, common share, off)."""
    import dataclasses

    from sim_bridge.estimator import DelayParams, EstimateParams
    from sim_bridge.dynamics import VehicleLimits
    return (VehicleLimits(tilt_delay_s=0.0, tilt_time_constant=0.05),
            DelayParams(delay_s_xy=0.15, delay_s_z=0.03),
            dataclasses.replace(EstimateParams.sih_hover(), pos_bias_sigma_m=0.15, height_extra=3.0, pos_bias_tau_s=30.0, pos_offset_sigma_m=0.0,
                           pos_offset_sigma_z_m=0.0, vel_bias_sigma=0.14, vel_bias_sigma_z=0.14,
                           vel_bias_tau_s=20.0, vel_bias_tau_z_s=20.0, bias_order=1, pos_noise_m=0.03,
                           vel_noise=0.05))


def attitude_steps(traces: list[Trace]) -> dict:
    """The thrust-direction response to the acceleration steps: for each step the truth attitude's
    horizontal acceleration (tilt_acceleration) normalised from its level before the step to its
    mean 0.8-1.2 s after, fitted with a delay + first-order lag (and the time of 50 % of PX4's own
    attitude setpoint, i.e. the transport delay)."""
    from scipy.optimize import least_squares
    ts, ys, t50 = [], [], []
    for tr in traces:
        yaw = tr.att[:, 2]
        a_tru = tilt_acceleration(tr.att)
        a_sp = tilt_acceleration(np.column_stack([tr.att_sp, yaw]))
        for s in step_segments(tr, "a"):
            _, ax, _ = s.step
            m = (tr.t >= s.t0 - 0.3) & (tr.t < s.t0 + 1.2)
            tt = tr.t[m] - s.t0
            for y, dst in ((a_tru[m, ax], ys), (a_sp[m, ax], None)):
                y = (y - y[tt < 0].mean()) / (y[(tt > 0.8) & (tt < 1.2)].mean() - y[tt < 0].mean())
                if dst is not None:
                    ts.append(tt)
                    ys.append(y)
                else:
                    k = np.flatnonzero((y >= 0.5) & (tt > -0.1))[0]
                    t50.append(tt[k - 1] + (0.5 - y[k - 1]) / (y[k] - y[k - 1]) * (tt[k] - tt[k - 1]))
    t, y = np.concatenate(ts), np.concatenate(ys)
    f = lambda p: np.where(t < p[0], 0.0, 1.0 - np.exp(-np.maximum(t - p[0], 0.0) / p[1])) - y  # noqa: E731
    r = least_squares(f, [0.1, 0.1], bounds=([0.0, 0.005], [0.5, 1.0]))
    return {"delay_s": float(r.x[0]), "tau_s": float(r.x[1]), "rms": float(np.sqrt(np.mean(r.fun ** 2))),
            "setpoint_t50_s": float(np.mean(t50)), "steps": len(ts)}


def estimate_error(tr: Trace, names=("hover_vel", "hover_pos")) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, position error (m, 3), velocity error (m, 3)) = estimate - truth over the named segments."""
    m = np.zeros(len(tr.t), bool)
    for nm in names:
        m |= tr.window(tr.segment(nm))
    return tr.t[m], tr.est_pos[m] - tr.pos[m], tr.est_vel[m] - tr.vel[m]


def acf_time(windows: list[np.ndarray], dt: float, nlag: int = 400) -> float:
    """1/e time of the autocorrelation pooled over windows (each (m,) with its mean removed)."""
    num = np.zeros(nlag)
    den = np.zeros(nlag)
    for x in windows:
        x = x - x.mean()
        k = min(nlag, len(x))
        num[:k] += np.correlate(x, x, "full")[len(x) - 1:len(x) - 1 + k]
        den[:k] += np.arange(len(x), len(x) - k, -1)
    c = num / np.maximum(den, 1)
    c /= c[0]
    below = np.flatnonzero(c < math.exp(-1))
    if not below.size:
        return math.nan
    i = below[0]
    return float((i - 1 + (c[i - 1] - math.exp(-1)) / (c[i - 1] - c[i])) * dt)


def error_stats(pos_windows: list[np.ndarray], vel_windows: list[np.ndarray], offsets: np.ndarray,
                dt: float) -> dict[str, float]:
    """Statistics of estimate errors in windows of ~30 s (each (m, 3), sampled every dt): std about
    each window's mean (sd, pooled RMS), 1/e time of the autocorrelation (tau), std of successive
    differences / sqrt 2 (hf: white noise plus the fast part), horizontal (h) and vertical (v);
    ``offsets`` (k, 3): per-vehicle (per-run) mean position errors -> their RMS."""
    out = {}
    for q, ws in (("pos", pos_windows), ("vel", vel_windows)):
        for g, axes in (("h", (0, 1)), ("v", (2,))):
            xs = [w[:, j] for w in ws for j in axes]
            out[f"{q}_sd_{g}"] = float(np.sqrt(np.mean([np.var(x) for x in xs])))
            out[f"{q}_tau_{g}"] = acf_time(xs, dt)
            out[f"{q}_hf_{g}"] = float(np.sqrt(np.mean([np.var(np.diff(x)) for x in xs]) / 2))
    out["pos_offset_h"] = float(np.sqrt(np.mean(offsets[:, :2] ** 2)))
    out["pos_offset_v"] = float(np.sqrt(np.mean(offsets[:, 2] ** 2)))
    return out


HOVER = ("hover_vel", "hover_pos")


def recorded_stats(traces: list[Trace]) -> dict[str, float]:
    """error_stats of PX4's LOCAL_POSITION_NED - truth in the two 30 s hover segments of each run;
    offsets: each run's mean position error over both."""
    pw, vw, off = [], [], []
    for tr in traces:
        for nm in HOVER:
            _, ep, ev = estimate_error(tr, (nm,))
            pw.append(ep)
            vw.append(ev)
        off.append(estimate_error(tr, HOVER)[1].mean(0))
    return error_stats(pw, vw, np.array(off), float(np.median(np.diff(traces[0].t))))


def model_stats(params=None, n: int = 300, window_s: float = 29.5, dt: float = 0.04, seed: int = 0) -> dict:
    """error_stats of sim_bridge's EstimateModel sampled like the recording: n vehicles, two
    windows each (telemetry every dt, white noise included)."""
    from sim_bridge.estimator import EstimateModel, EstimateParams
    est = EstimateModel(n, params or EstimateParams(), np.random.default_rng(seed))
    m = int(round(window_s / dt))
    z = np.zeros((n, 3))
    pe = np.empty((2 * m, n, 3))
    ve = np.empty((2 * m, n, 3))
    for i in range(2 * m):
        est.update(dt)
        pe[i], ve[i] = est.estimate(z, z)
    pw = [pe[w * m:(w + 1) * m, k] for k in range(n) for w in (0, 1)]
    vw = [ve[w * m:(w + 1) * m, k] for k in range(n) for w in (0, 1)]
    return error_stats(pw, vw, pe.mean(0), dt)


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("--fit", action="store_true")
    ap.add_argument("--plot")
    a = ap.parse_args(argv)
    traces = [load(r) for r in RUNS if (DATA / f"{r}.csv.gz").exists()]
    if a.fit:
        report(traces)
    if a.plot:
        plot(traces, a.plot)
    return 0


def report(traces: list[Trace]) -> None:
    limits0, delay0, est0 = previous_model()
    print("attitude response to acceleration steps:", {k: round(v, 3) for k, v in attitude_steps(traces).items()})
    for name, (lim, dl) in (("fitted defaults", (None, None)), ("previous defaults", (limits0, delay0))):
        f = fidelity(traces, lim, dl)
        print(f"== replay, {name}:", {k: round(v, 3) for k, v in f.items() if isinstance(v, float)})
        if lim is None:
            for r in f["steps"]:
                print("   ", {k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})
    rec = recorded_stats(traces)
    for tr in traces:
        print(f"estimate error in hover, {tr.name}:", {k: round(v, 3) for k, v in recorded_stats([tr]).items()})
    print("estimate error in hover, both runs:", {k: round(v, 3) for k, v in rec.items()})
    for name, p in (("fitted defaults", None), ("previous defaults", est0)):
        m = model_stats(p)
        print(f"EstimateModel, {name} (ratio to the recording):", {k: round(m[k] / rec[k], 2) for k in rec})


def plot(traces: list[Trace], path: str) -> None:
    """Step responses PX4 (truth) vs the simulator's fitted and previous defaults, replayed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    limits0, delay0, est0 = previous_model()
    t_stop = step_section_end(traces)
    new = replay(traces, dt=0.01, t_stop=t_stop)
    old = replay(traces, limits0, delay0, dt=0.01, t_stop=t_stop)
    panels = [("run1", "vn+1"), ("run1", "vn+2"), ("run2", "ve-2"), ("run1", "vd-1"), ("run2", "vd+0.5"),
              ("run2", "an+1"), ("run1", "ae-1")]
    fig, axs = plt.subplots(2, 4, figsize=(17, 7.5))
    by_name = {tr.name: k for k, tr in enumerate(traces)}
    for ax, (run, seg) in zip(axs.flat, panels):
        k = by_name[run]
        tr = traces[k]
        s = tr.segment(seg)
        _, j, amp = s.step
        m = (tr.t >= s.t0 - 0.5) & (tr.t < s.t1 + (1.0 if s.step[0] == "v" else 1.5))
        tt = tr.t[m] - s.t0
        ax.plot(tt, tr.vel[m, j], "k", lw=2, label="PX4 SIH (truth)")
        ax.plot(tt, new[k][1][m, j], "C0", label="simulator, fitted")
        ax.plot(tt, old[k][1][m, j], "C3--", lw=1, label="simulator, previous")
        if s.step[0] == "v":
            ax.plot([0, s.t1 - s.t0], [amp, amp], "C2:", label="setpoint")
        ax.axvline(0, color="0.6", lw=0.5)
        ax.axvline(s.t1 - s.t0, color="0.6", lw=0.5)
        kind = "velocity" if s.step[0] == "v" else "acceleration"
        ax.set_title(f"{run} {seg}: {kind} {amp:+g} {'m/s' if kind == 'velocity' else 'm/s²'} ({'NED'[j]})", fontsize=10)
        ax.set_xlabel("s after the first setpoint")
        ax.set_ylabel(f"v{'ned'[j]} (m/s)")
        ax.grid(alpha=0.3)
    axs.flat[0].legend(fontsize=8)
    ax = axs.flat[7]  # estimate error autocorrelation: recorded vs model
    for q, c in (("vel", "C0"), ("pos", "C1")):
        rec = [w[:, j] for tr in traces for nm in HOVER for w in [_err(tr, nm, q)] for j in range(3)]
        ax.plot(*_acf(rec, 0.04), c, lw=2, label=f"{q} error, PX4 hover")
        mod = _model_windows(None, q)
        ax.plot(*_acf(mod, 0.04), c + "--", label=f"{q} error, EstimateModel")
        ax.plot(*_acf(_model_windows(est0, q), 0.04), c + ":", lw=1, label=f"{q}, previous model")
    ax.set_title("estimate - truth: autocorrelation (hover, 30 s windows)", fontsize=10)
    ax.set_xlabel("lag (s)")
    ax.set_xlim(0, 10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle("PX4 SIH (tests/data/px4_sih) vs sim_bridge physics replaying the same setpoints "
                 "(recorded estimate and attitude errors replayed)", fontsize=11)
    fig.tight_layout()
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    print(f"[sih_trace] wrote {path}")


def _err(tr: Trace, name: str, q: str) -> np.ndarray:
    _, ep, ev = estimate_error(tr, (name,))
    return ep if q == "pos" else ev


def _acf(xs: list[np.ndarray], dt: float, nlag: int = 250):
    num, den = np.zeros(nlag), np.zeros(nlag)
    for x in xs:
        x = x - x.mean()
        num += np.correlate(x, x, "full")[len(x) - 1:len(x) - 1 + nlag]
        den += np.arange(len(x), len(x) - nlag, -1)
    c = num / den
    return np.arange(nlag) * dt, c / c[0]


def _model_windows(params, q: str, n: int = 100, window_s: float = 29.5, dt: float = 0.04) -> list[np.ndarray]:
    from sim_bridge.estimator import EstimateModel
    est = EstimateModel(n, params, np.random.default_rng(0))
    z = np.zeros((n, 3))
    xs = []
    for i in range(int(window_s / dt)):
        est.update(dt)
        xs.append(est.estimate(z, z)[0 if q == "pos" else 1])
    a = np.array(xs)
    return [a[:, k, j] for k in range(n) for j in range(3)]


if __name__ == "__main__":
    raise SystemExit(main())
