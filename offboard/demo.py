"""``offboard demo``: fly a formation in the built-in simulator with one daemon process per drone.

The simulator (``sim_bridge``) runs inside this process; each vehicle's daemon is a separate
``python -m offboard.cli run CONFIG`` process talking MAVLink 2 over UDP to it, exactly as it would
to PX4 SITL. The demo samples the simulator's TRUTH positions and velocities at 10 Hz, prints a
status line per second, and at the end writes a per-follower table and PNG figures to ``--out``.

Convergence criterion (exit status 0 only if it holds, see docs/demo.md): for every follower, its
bearing error e_i(t) = sum over its edges (i, j) of |g_ij - g*_ij| (truth positions) stays below
``--bound`` during the final ``--final-window`` seconds of the formation flight.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import argparse
import asyncio
import csv
import json
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .formation import Formation, FormationError, bearings
from .sim import metrics
from .ports import PortPlan, busy_ports, find_free_offset
from .reference import Reference

ROOT = Path(__file__).resolve().parents[1]
FORMATIONS_DIR = ROOT / "configs" / "formations"
FORMATIONS = ("cube", "pentagon", "lattice27")
SCENARIOS = ("static", "constant", "time-varying", "disturbance")
LAWS = ("ndo_px4", "ndo_backstepping", "bearing_plain", "bearing_pd")
SAMPLE_HZ = 10.0
DEFAULT_EDGE_BOUND = 0.3  # |g_ij - g*_ij| per edge: about 17 degrees (see docs/demo.md: the estimate floor)

# Leader reference per scenario, local NED, m/s (the paper's Cases 1a-1c and 2, scaled to what a
# quadrotor in a 4 m formation can follow: |v0| <= 1 m/s).
SCENARIO_REFERENCE = {
    "static": Reference("static"),
    "constant": Reference("constant", (0.5, 0.0, 0.0)),
    "time-varying": Reference("sinusoid", (0.3, 0.0, 0.0), (0.0, 0.6, 0.0), 20.0),
    "disturbance": Reference("constant", (0.5, 0.0, 0.0)),
}
DISTURBANCE_WIND_NED = (0.0, 2.0, 0.0)  # m/s steady wind for the disturbance scenario
START_ALTITUDE_M = 5.0     # every daemon climbs here first (drone config start.altitude)
LOWEST_ALTITUDE_M = 3.0    # a 3D formation flies with its lowest vehicle this high
FOLLOWER_OFFSET_M = (2.0, 4.0)  # followers start this far (horizontally) from their target
SPAWN_SPACING_M = 2.0
MAX_SIM_LAG_S = 0.5  # warn beyond this: half the bearing age the demo lets daemons accept
# Daemons run at the simulator's priority: niced daemons lose bearings (read late -> stale) as
# soon as anything else loads the machine. Their start-up is staggered instead.
DAEMON_NICE = 0
LAUNCH_STAGGER_S = 0.4
DAEMON_COMMAND = [sys.executable, "-m", "offboard.cli", "run"]  # + CONFIG --start-at T --duration S
BEARING_MAX_AGE_S = 1.0  # drone-config default 0.5 s; see config_extra
LINK_LOSS_S = 5.0        # drone-config default 3 s; see config_extra
LOG_RATE_HZ = 10.0       # flight-log rows/s (default: every 50 Hz tick); the demo records truth itself
CPU_PER_DAEMON = 0.12   # cores, measured (docs/demo.md)
CPU_SIMULATOR = 0.3


# ------------------------------------------------------------------------------------ analysis

@dataclass(frozen=True)
class Trace:
    """Truth samples of a run. t (T,) mission seconds (0 = formation start); pos, vel (T, n, 3) NED;
    v0 (T, 3) the leaders' reference velocity at each sample."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    v0: np.ndarray


def incidence(formation: Formation) -> np.ndarray:
    """(m, n) 0/1: edge k touches agent a."""
    A = np.zeros((formation.m, formation.n))
    k = np.arange(formation.m)
    A[k, formation.edges[:, 0]] = 1.0
    A[k, formation.edges[:, 1]] = 1.0
    return A


def edge_errors(formation: Formation, pos: np.ndarray) -> np.ndarray:
    """|g_k - g*_k| per edge: (T, n, 3) -> (T, m)."""
    g, _ = bearings(pos, formation.edges)
    return np.linalg.norm(g - formation.bearings, axis=-1)


def agent_bearing_errors(formation: Formation, pos: np.ndarray) -> np.ndarray:
    """e_a(t) = sum of |g_k - g*_k| over the edges of agent a: (T, n, 3) -> (T, n)."""
    return edge_errors(formation, pos) @ incidence(formation)


def convergence_time(t: np.ndarray, err: np.ndarray, bound: float) -> np.ndarray:
    """Earliest t after which err stays below ``bound`` to the end; inf if it ends above.
    (T,), (T, k) -> (k,). NaN counts as above. The paper's CT of offboard.sim.metrics."""
    return metrics.convergence_time(t, err, np.ones(t.shape[0], bool), bound)


@dataclass(frozen=True)
class FollowerRow:
    id: int
    edges: int                      # edges of this follower
    final_bearing_error: float      # mean over the final window of e_i (sum over its edges)
    worst_per_edge: float           # max over the final window of e_i / edges (the criterion)
    final_velocity_error: float     # mean |v_i - v0| over the final window, m/s
    convergence_time: float         # s after the formation start when e_i / edges stays < bound; inf = never
    converged: bool


def follower_table(formation: Formation, trace: Trace, edge_bound: float, final_window: float) -> list[FollowerRow]:
    """One row per follower. Criterion: e_i(t) / edges_i < ``edge_bound`` all through the final window."""
    fi = formation.follower_idx
    deg = incidence(formation).sum(axis=0)[fi]                              # (nf,)
    e = agent_bearing_errors(formation, trace.pos)[:, fi]                   # (T, nf)
    ve = np.linalg.norm(trace.vel[:, fi] - trace.v0[:, None, :], axis=-1)   # (T, nf)
    flying = trace.t >= 0
    final = flying & (trace.t >= trace.t[-1] - final_window)
    per_edge = e / deg
    ct = convergence_time(trace.t[flying], per_edge[flying], edge_bound) if flying.sum() else np.full(fi.size, np.inf)
    rows = []
    for c, k in enumerate(fi):
        worst = float(np.max(per_edge[final, c])) if final.any() else math.inf
        rows.append(FollowerRow(int(formation.ids[k]), int(deg[c]),
                                float(np.mean(e[final, c])) if final.any() else math.inf, worst,
                                float(np.mean(ve[final, c])) if final.any() else math.inf, float(ct[c]),
                                bool(np.isfinite(worst) and worst < edge_bound)))
    return rows


# -------------------------------------------------------------------------------------- report

def _fmt(x: float, spec: str = ".3f") -> str:
    return "never" if not math.isfinite(x) else format(x, spec)


def table_text(rows: list[FollowerRow], bound: float, final_window: float) -> str:
    head = (f"| follower | edges | final bearing error (sum over its edges, mean of last {final_window:g} s) "
            f"| worst per edge, last {final_window:g} s (criterion < {bound:g}) "
            f"| final velocity error m/s | convergence time s | converged |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.id} | {r.edges} | {r.final_bearing_error:.3f} | {r.worst_per_edge:.3f} "
                     f"| {r.final_velocity_error:.3f} | {_fmt(r.convergence_time, '.1f')} | "
                     f"{'yes' if r.converged else 'NO'} |")
    return "\n".join(lines) + "\n"


def write_table_csv(path: Path, rows: list[FollowerRow]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["follower", "edges", "final_bearing_error", "worst_per_edge_final_window",
                    "final_velocity_error_mps", "convergence_time_s", "converged"])
        for r in rows:
            w.writerow([r.id, r.edges, f"{r.final_bearing_error:.4f}", f"{r.worst_per_edge:.4f}",
                        f"{r.final_velocity_error:.4f}",
                        f"{r.convergence_time:.2f}" if math.isfinite(r.convergence_time) else "inf",
                        int(r.converged)])


def write_trace_csv(path: Path, formation: Formation, trace: Trace) -> None:
    cols = ["t"] + [f"{q}{a}_{ax}" for a in formation.ids for q in ("p", "v") for ax in "ned"]
    data = np.concatenate([trace.t[:, None],
                           np.concatenate([trace.pos, trace.vel], axis=-1).reshape(trace.t.size, -1)], axis=1)
    # column order above is per agent: p n,e,d then v n,e,d
    np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.4f")


def write_figures(out: Path, formation: Formation, trace: Trace, bound: float, title: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = formation.ids
    leaders = set(formation.leaders)
    enu = trace.pos[..., [1, 0, 2]] * np.array([1.0, 1.0, -1.0])  # NED -> ENU for an upright plot
    colors = plt.cm.tab10(np.linspace(0, 1, 10))
    paths = []

    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    for k, a in enumerate(ids):
        c = colors[k % 10]
        ax.plot(*enu[:, k].T, color=c, lw=1.8 if a in leaders else 1.0,
                label=f"{'leader' if a in leaders else 'follower'} {a}")
        ax.scatter(*enu[0, k], color=c, marker="o", s=14)
        ax.scatter(*enu[-1, k], color=c, marker="^", s=30)
    last = enu[-1]
    for i, j in formation.edges:
        ax.plot(*np.stack([last[i], last[j]]).T, color="0.4", lw=0.7, ls="--")
    span = np.maximum(np.ptp(enu.reshape(-1, 3), axis=0), 1.0)
    ax.set_box_aspect(span / span.max())  # metres look like metres on every axis
    ax.set_xlabel("east, m")
    ax.set_ylabel("north, m")
    ax.set_zlabel("up, m")
    ax.set_title(f"{title}: truth trajectories (o start, ^ end, dashed: final edges)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    paths.append(out / "trajectories_3d.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fi = formation.follower_idx
    e = agent_bearing_errors(formation, trace.pos) / incidence(formation).sum(axis=0)
    total = edge_errors(formation, trace.pos).sum(axis=1)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for k in fi:
        a1.plot(trace.t, e[:, k], lw=1, color=colors[k % 10], label=f"follower {ids[k]}")
    a1.axhline(bound, color="k", ls=":", lw=1, label=f"bound {bound:g}")
    a1.set_ylabel("follower bearing error\nper edge (mean over its edges)")
    a1.set_yscale("log")
    a1.legend(fontsize=7, ncol=4)
    a2.plot(trace.t, total, color="k", lw=1.2)
    a2.set_ylabel("total bearing error\n(all edges)")
    a2.set_yscale("log")
    a2.set_xlabel("time since formation start, s")
    for a in (a1, a2):
        a.axvline(0.0, color="0.6", lw=0.8)
        a.grid(alpha=0.3)
    fig.suptitle(f"{title}: bearing error (truth)", fontsize=10)
    fig.tight_layout()
    paths.append(out / "bearing_error.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    ve = np.linalg.norm(trace.vel - trace.v0[:, None, :], axis=-1)
    fig, ax = plt.subplots(figsize=(8, 4))
    for k in fi:
        ax.plot(trace.t, ve[:, k], lw=1, color=colors[k % 10], label=f"follower {ids[k]}")
    for k in formation.leader_idx:
        ax.plot(trace.t, ve[:, k], lw=1, ls="--", color=colors[k % 10], label=f"leader {ids[k]}")
    ax.axvline(0.0, color="0.6", lw=0.8)
    ax.set_xlabel("time since formation start, s")
    ax.set_ylabel("$|v_i - v_0|$, m/s")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=4)
    ax.set_title(f"{title}: velocity error (truth)", fontsize=10)
    fig.tight_layout()
    paths.append(out / "velocity_error.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


# -------------------------------------------------------------------------------------- status

MODE_SHORT = {"OFFBOARD": "OFFB", "POSCTL": "POSC", "HOLD": "HOLD", "TAKEOFF": "TKOF", "RTL": "RTL",
              "LAND": "LAND"}


class StatusPrinter:
    """~1 Hz progress. On a terminal: one line per vehicle, redrawn in place. Otherwise: one
    compact line per second (logs and CI stay readable)."""

    def __init__(self, formation: Formation, stream=None, enabled: bool = True):
        self.f = formation
        self.stream = stream if stream is not None else sys.stdout
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._drawn = 0

    def line_per_vehicle(self, t: float, modes, armed, pos, errs) -> list[str]:
        out = [f"t = {t:+6.1f} s  (t < 0: take-off, leaders to their start; t >= 0: formation flight)"]
        for k, a in enumerate(self.f.ids):
            role = "leader  " if self.f.is_leader(a) else "follower"
            e = "" if self.f.is_leader(a) else f"  bearing err {errs[k]:6.3f}"
            out.append(f"  {role} {a:>2}  {modes[k]:<8} {'armed   ' if armed[k] else 'disarmed'} "
                       f"alt {-pos[k, 2]:5.1f} m{e}")
        return out

    def compact(self, t: float, modes, armed, pos, errs) -> str:
        parts = []
        for k, a in enumerate(self.f.ids):
            m = MODE_SHORT.get(modes[k], modes[k][:4])
            e = "" if self.f.is_leader(a) else f" e{errs[k]:.2f}"
            parts.append(f"{a}:{m}{'+' if armed[k] else '-'}{-pos[k, 2]:.0f}m{e}")
        return f"t={t:+5.1f}s " + " ".join(parts)

    def show(self, t: float, modes, armed, pos, errs, rt: float = 1.0) -> None:
        """``rt``: simulator seconds per wall second over the last second (1.0 = real time)."""
        if not self.enabled:
            return
        if self.tty:
            lines = self.line_per_vehicle(t, modes, armed, pos, errs)
            lines[0] += f"  simulator at {rt:.2f} x real time"
            if self._drawn:
                self.stream.write(f"\x1b[{self._drawn}F")
            self.stream.write("".join(f"\x1b[2K{ln}\n" for ln in lines))
            self._drawn = len(lines)
        else:
            self.stream.write(self.compact(t, modes, armed, pos, errs) + f" rt{rt:.2f}\n")
        self.stream.flush()

    def message(self, text: str) -> None:
        self._drawn = 0
        print(text, file=self.stream, flush=True)


# --------------------------------------------------------------------------------------- setup

class DemoError(Exception):
    """A problem the user can fix; the message is printed as one line."""


def resolve_formation(name: str) -> Path:
    p = Path(name)
    if name in FORMATIONS:
        p = FORMATIONS_DIR / f"{name}.yaml"
    if not p.is_file():
        raise DemoError(f"--formation: {name!r} is neither one of {', '.join(FORMATIONS)} nor a formation file")
    return p


def choose_port_offset(forced: int | None, n: int) -> int:
    if forced is None:
        return find_free_offset(n)
    if forced < 0 or max(PortPlan(forced).all_ports(n)) > 65535:
        raise DemoError(f"--port-offset {forced}: ports out of range for {n} vehicles")
    busy = busy_ports(PortPlan(forced), n)
    if busy:
        more = f" (and {len(busy) - 1} more: {', '.join(map(str, busy[1:6]))})" if len(busy) > 1 else ""
        raise DemoError(f"--port-offset {forced}: UDP port {busy[0]} on 127.0.0.1 is busy{more}; "
                        f"another program (PX4 SITL, QGroundControl, another demo?) uses it. "
                        f"Stop it, pick another offset, or leave --port-offset out to choose free ports")
    return forced


def default_out_dir() -> Path:
    return Path("demo-out") / time.strftime("%Y%m%d-%H%M%S", time.gmtime())


# ------------------------------------------------------------------------------------ the run

class _Stopping:
    """``async with``: stop an already started simulator on the way out."""

    def __init__(self, sim):
        self.sim = sim

    async def __aenter__(self):
        return self.sim

    async def __aexit__(self, *exc) -> None:
        await self.sim.stop()


@dataclass
class RunResult:
    trace: Trace
    wall_s: float
    cpu: dict
    daemons: list[dict]
    crashed: list[str]
    interrupted: bool


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--formation", default="cube", help=f"{' | '.join(FORMATIONS)} | PATH (default cube)")
    p.add_argument("--scenario", choices=SCENARIOS, default="constant",
                   help="leader motion: static, constant v0, time-varying v0, or constant v0 in wind (default constant)")
    p.add_argument("--law", choices=LAWS, default="ndo_px4",
                   help="follower control law (default ndo_px4, the one that flies PX4 best: docs/px4-sitl.md)")
    p.add_argument("--setpoint", choices=("velocity", "acceleration"), default="velocity",
                   help="setpoint type the daemons stream (default velocity)")
    p.add_argument("--noise-deg", type=float, default=0.5, help="bearing noise, deg per axis (default 0.5)")
    p.add_argument("--duration", type=float, default=40.0,
                   help="formation flight after the take-off phase, s (default 40; the whole run is ~30 s longer)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default ./demo-out/<UTC time>/)")
    p.add_argument("--port-offset", type=int, default=None,
                   help="UDP port offset (default: a free one; forced offsets must be free)")
    p.add_argument("--bound", type=float, default=None,
                   help="convergence bound on each follower's bearing error over the final window "
                        "(default 0.3 per edge of the follower, about 17 deg)")
    p.add_argument("--final-window", type=float, default=5.0, help="final window for the criterion, s (default 5)")
    p.add_argument("--lead", type=float, default=None,
                   help="seconds from the daemons' launch to the formation start (default: 16 + 1.4 per vehicle)")
    p.add_argument("--seed", type=int, default=1, help="simulator seed (start positions, noise)")
    p.add_argument("--quiet", action="store_true", help="no live status")


def run(args: argparse.Namespace) -> int:
    try:
        return asyncio.run(_main(args))
    except DemoError as exc:
        print(f"offboard demo: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("offboard demo: interrupted", file=sys.stderr)
        return 130


def _load(path: Path) -> Formation:
    from .formation_file import load_formation

    try:
        return load_formation(path)
    except FormationError as exc:
        raise DemoError(str(exc)) from None


def reference_document(ref: Reference) -> dict:
    """The drone-config ``reference`` section for a NED Reference."""
    return {"profile": ref.profile, "velocity": list(ref.velocity), "amplitude": list(ref.amplitude),
            "period_s": ref.period_s, "frame": "ned"}


def formation_targets(f_ned: Formation) -> np.ndarray:
    """World NED target shape (n, 3) for the leaders' stored positions: a 3D shape lifted so its
    lowest vehicle is LOWEST_ALTITUDE_M up; a planar one flown at START_ALTITUDE_M."""
    shape = f_ned.target()
    planar = np.ptp(shape[:, 2]) < 1e-9
    lift = START_ALTITUDE_M if planar else LOWEST_ALTITUDE_M
    shape = shape.copy()
    shape[:, 2] += -lift - shape[:, 2].max()
    return shape


def spawn_positions(f_ned: Formation, targets: np.ndarray, seed: int) -> np.ndarray:
    """Ground spawn (n, 3) world NED: leaders under their targets; each follower under its
    target displaced by a seeded random horizontal offset of FOLLOWER_OFFSET_M (min .. max) m,
    at least SPAWN_SPACING_M from every other vehicle. After the climb to START_ALTITUDE_M the
    followers are off their place in every axis (3D shapes: in height too)."""
    rng = np.random.default_rng(seed)
    spawn = targets.copy()
    spawn[:, 2] = 0.0
    placed = [spawn[k, :2] for k in f_ned.leader_idx]
    lo, hi = FOLLOWER_OFFSET_M
    for k in f_ned.follower_idx:
        for _ in range(10000):
            r, phi = rng.uniform(lo, hi), rng.uniform(0.0, 2.0 * math.pi)
            xy = targets[k, :2] + r * np.array([math.cos(phi), math.sin(phi)])
            if all(np.linalg.norm(xy - q) >= SPAWN_SPACING_M for q in placed):
                break
        placed.append(xy)
        spawn[k, :2] = xy
    return spawn


def build_world(formation: Formation, f_ned: Formation, args):
    """The simulator world of the demo (sim_bridge.world.WorldConfig)."""
    from dataclasses import replace as dc_replace

    from sim_bridge.camera import CameraParams
    from sim_bridge.world import WindParams, WorldConfig

    targets = formation_targets(f_ned)
    spawn = spawn_positions(f_ned, targets, args.seed)
    wind = WindParams(DISTURBANCE_WIND_NED, gust_sigma=0.5) if args.scenario == "disturbance" else WindParams()
    base = WorldConfig(ids=tuple(f_ned.ids), spawn=tuple(map(tuple, spawn.tolist())), airborne=(False,) * f_ned.n,
                       seed=args.seed, source=f"demo {f_ned.name}")
    return dc_replace(base, camera=CameraParams(noise_deg=args.noise_deg), wind=wind), targets


def leader_start_positions(f_ned: Formation, world, targets: np.ndarray) -> dict[int, list[float]]:
    """Each leader's reference start point in ITS OWN local NED frame (origin: its home)."""
    out = {}
    for k in f_ned.leader_idx:
        out[int(f_ned.ids[k])] = world.to_local(targets)[k].tolist()
    return out


def default_lead(n: int) -> float:
    """Seconds from launching the daemons to the formation start: Python start-up (about 1.5 CPU-s
    per daemon, shared by the cores), handshake and proof of life (~2 s), spool-up (3 s), climb
    to START_ALTITUDE_M at 1 m/s, leaders' transfer to their start point, and a margin."""
    return 16.0 + (1.0 + LAUNCH_STAGGER_S) * n


def config_extra(args) -> dict:
    """Config sections the demo sets on top of the generator's defaults. The built-in simulator
    runs its telemetry and camera on its own clock, which slows down when the machine is
    overloaded (it re-bases rather than bursts); so bearings may be up to 1 s old (daemon default
    0.5 s) and HEARTBEAT may pause up to 5 s (default 3 s) before a daemon calls the link lost."""
    return {"start": {"altitude": START_ALTITUDE_M}, "bearings": {"max_age_s": BEARING_MAX_AGE_S},
            "timeouts": {"link_loss_s": LINK_LOSS_S}, "log": {"rate_hz": LOG_RATE_HZ}}


async def _fly(args, formation: Formation, fpath: Path, out: Path, offset: int, status: StatusPrinter) -> RunResult:
    from .config import write_swarm_configs
    from .swarm import Swarm, children_cpu_seconds, proc_cpu_seconds, self_cpu_seconds
    from sim_bridge.server import SimBridge

    f_ned = formation.embed_3d().to_frame("ned")
    ids = f_ned.ids
    n = f_ned.n
    ref = SCENARIO_REFERENCE[args.scenario]
    try:
        world, targets = build_world(formation, f_ned, args)
    except FormationError as exc:
        raise DemoError(f"--formation: {exc} (the demo needs leader_positions)") from None
    start_pos = leader_start_positions(f_ned, world, targets)
    cfg_paths = write_swarm_configs(out / "configs", fpath, port_offset=offset, law=args.law,
                                    setpoint=args.setpoint, reference=reference_document(ref),
                                    start_positions=start_pos, log_dir=str((out / "logs").resolve()),
                                    extra=config_extra(args))
    by_id = {int(p.stem.removeprefix("drone")): p for p in cfg_paths}
    lead = args.lead if args.lead is not None else default_lead(n)
    swarm = Swarm(grace=5.0)
    samples_t, samples_p, samples_v, lags = [], [], [], []
    sim_clock: list[tuple[float, float]] = []  # (wall monotonic, simulator seconds)
    crashed: list[str] = []
    interrupted = False
    cpu_last: dict[str, float] = {}
    wall0, cpu0, child0 = time.monotonic(), self_cpu_seconds(), children_cpu_seconds()
    # built right before it starts: its camera clock (UNIX stamps on bearings) starts at construction
    sim = SimBridge(formation, world, PortPlan(offset), speed=1.0, seed=args.seed)
    try:
        await sim.start()
    except OSError as exc:
        raise DemoError(f"{exc} (another program took a port after the check; run again)") from None
    async with _Stopping(sim):
        start_at = time.time() + lead
        try:
            for a in ids:
                argv = [*DAEMON_COMMAND, str(by_id[a]), "--start-at", f"{start_at:.3f}", "--duration", f"{args.duration:g}"]
                await swarm.start(f"daemon{a}", argv, out / "daemons", nice=DAEMON_NICE)
                await asyncio.sleep(LAUNCH_STAGGER_S)  # spread the imports' CPU burst (~1.5 CPU-s each)
            status.message(f"offboard demo: {n} daemons started (ports offset {offset}); formation start in "
                           f"{lead:.0f} s, then {args.duration:g} s of formation flight")
            end_by = start_at + args.duration
            next_status = 0.0
            period = 1.0 / SAMPLE_HZ
            tick = time.monotonic()
            while True:
                now = time.time()
                # the simulator's own clock on the UNIX time line (lags `now` if it fell behind)
                samples_t.append(sim.wall_time(sim.t) - start_at)
                samples_p.append(sim.fleet.pos.copy())
                samples_v.append(sim.fleet.vel.copy())
                lags.append(now - sim.wall_time(sim.t))  # simulator clock behind the wall clock, s
                sim_clock.append((time.monotonic(), sim.t))
                if time.monotonic() >= next_status:
                    next_status = time.monotonic() + 1.0
                    for c in swarm.running():
                        v = proc_cpu_seconds(c.pid)
                        if v is not None:
                            cpu_last[c.name] = v
                    errs = agent_bearing_errors(f_ned, samples_p[-1][None])[0]
                    w = sim_clock[-min(len(sim_clock), 11)]  # the last second
                    rt = (sim_clock[-1][1] - w[1]) / (sim_clock[-1][0] - w[0]) if sim_clock[-1][0] > w[0] else 1.0
                    status.show(now - start_at, [sim.mode(k) for k in range(n)], [sim.armed(k) for k in range(n)],
                                samples_p[-1], errs, rt)
                bad = swarm.failed()
                if bad:
                    crashed = [c.name for c in bad]
                    break
                if not swarm.running():
                    break
                if now > end_by + 20.0:
                    crashed = [f"{c.name} (still running {now - end_by:.0f} s after the end)" for c in swarm.running()]
                    break
                tick += period
                await asyncio.sleep(max(0.0, tick - time.monotonic()))
        except asyncio.CancelledError:
            interrupted = True
        finally:
            await swarm.stop()
        max_lag = sim.max_lag_s
        stalls = int(getattr(sim, "stalls", 0))
    wall = time.monotonic() - wall0
    sim_cpu = self_cpu_seconds() - cpu0
    reaped_cpu = children_cpu_seconds() - child0  # exact, once every daemon has been waited for
    daemons = []
    for c in swarm.children:
        summary = c.last_json()
        daemons.append({"name": c.name, "pid": c.pid, "exit": c.describe_exit(),
                        "cpu_s": cpu_last.get(c.name), "summary": summary,
                        "stderr_tail": c.stderr_tail(12) if c.returncode not in (0, None) and not c.terminated_by_us else None})
    t = np.asarray(samples_t)
    keep = t <= args.duration + 1e-9
    v0 = np.array([ref.v0(x) for x in t[keep]]) if keep.any() else np.zeros((0, 3))
    trace = Trace(t[keep], np.asarray(samples_p)[keep], np.asarray(samples_v)[keep], v0)
    daemon_cpu = reaped_cpu if not swarm.running() else sum(d["cpu_s"] or 0.0 for d in daemons)
    rt_factor = ((sim_clock[-1][1] - sim_clock[0][1]) / (sim_clock[-1][0] - sim_clock[0][0])
                 if len(sim_clock) > 1 and sim_clock[-1][0] > sim_clock[0][0] else None)
    cpu = {"wall_s": wall, "simulator_and_demo_cpu_s": sim_cpu, "daemons_cpu_s": daemon_cpu,
           "cores_used": (sim_cpu + daemon_cpu) / wall if wall > 0 else None,
           "per_daemon_percent": 100.0 * daemon_cpu / max(len(daemons), 1) / wall if wall > 0 else None,
           "simulator_percent": 100.0 * sim_cpu / wall if wall > 0 else None,
           "simulator_realtime_factor": rt_factor, "simulator_max_lag_s": max_lag, "simulator_stalls": stalls, "simulator_lag_p95_s": float(np.percentile(lags, 95)) if lags else None,
           "cpu_count": os.cpu_count(), "load_average_1min_at_end": os.getloadavg()[0]}
    return RunResult(trace, wall, cpu, daemons, crashed, interrupted)


def _print_table(rows: list[FollowerRow], bound: float, final_window: float) -> None:
    print(table_text(rows, bound, final_window), end="")


async def _main(args) -> int:
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise DemoError(f"--duration: must be > 0 s, got {args.duration}")
    if not (args.noise_deg >= 0 and math.isfinite(args.noise_deg)):
        raise DemoError(f"--noise-deg: must be >= 0, got {args.noise_deg}")
    if not args.final_window > 0 or args.final_window >= args.duration:
        raise DemoError(f"--final-window: must be > 0 and shorter than --duration, got {args.final_window}")
    fpath = resolve_formation(args.formation)
    formation = _load(fpath)
    offset = choose_port_offset(args.port_offset, formation.n)
    out = (args.out or default_out_dir()).resolve()
    out.mkdir(parents=True, exist_ok=True)
    bound = DEFAULT_EDGE_BOUND if args.bound is None else args.bound
    status = StatusPrinter(formation, enabled=not args.quiet)
    need = CPU_SIMULATOR + CPU_PER_DAEMON * formation.n
    if need > (os.cpu_count() or 1):
        status.message(f"offboard demo: note: {formation.n} daemons need about {need:.1f} cores, this machine "
                       f"has {os.cpu_count()}; the simulator may fall behind real time")
    status.message(f"offboard demo: {formation.name} ({len(formation.leaders)} leaders, "
                   f"{formation.n - len(formation.leaders)} followers), scenario {args.scenario}, law {args.law}, "
                   f"{args.setpoint} setpoints, bearing noise {args.noise_deg:g} deg -> {out}")
    loop = asyncio.get_running_loop()
    me = asyncio.current_task()
    # Ctrl-C and SIGTERM both cancel the flight; _fly then stops daemons and simulator in order.
    # (Installed explicitly: a shell starts background jobs with SIGINT ignored.)
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, me.cancel)
    try:
        res = await _fly(args, formation, fpath, out, offset, status)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    f_ned = formation.embed_3d().to_frame("ned")
    return report(args, f_ned, res, out, bound)


def report(args, f_ned: Formation, res: RunResult, out: Path, edge_bound: float) -> int:
    """Write table, figures, trace and summary; print the verdict; return the exit status."""
    tr = res.trace
    flown = tr.t.size > 1 and tr.t[-1] >= args.duration - 1.0
    rows = follower_table(f_ned, tr, edge_bound, args.final_window) if tr.t.size else []
    files = []
    if tr.t.size > 1:
        write_trace_csv(out / "truth.csv", f_ned, tr)
        files.append(out / "truth.csv")
        title = f"{f_ned.name}, {args.scenario}, {args.law}"
        files += write_figures(out, f_ned, tr, edge_bound, title)
    if rows:
        write_table_csv(out / "followers.csv", rows)
        (out / "followers.md").write_text(table_text(rows, edge_bound, args.final_window))
        files += [out / "followers.csv", out / "followers.md"]
    converged = bool(rows) and flown and all(r.converged for r in rows) and not res.crashed
    summary = {
        "formation": f_ned.name, "scenario": args.scenario, "law": args.law, "setpoint": args.setpoint,
        "noise_deg": args.noise_deg, "duration_s": args.duration, "edge_bound": edge_bound,
        "final_window_s": args.final_window, "converged": converged, "flown_to_end": flown,
        "interrupted": res.interrupted, "crashed": res.crashed,
        "followers": [r.__dict__ | {"convergence_time": r.convergence_time if math.isfinite(r.convergence_time) else None}
                      for r in rows],
        "cpu": res.cpu, "daemons": res.daemons,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    print()
    if rows:
        _print_table(rows, edge_bound, args.final_window)
    c = res.cpu
    print(f"run {c['wall_s']:.1f} s wall; CPU: simulator+demo {c['simulator_percent']:.0f} % of a core, "
          f"daemons {c['per_daemon_percent']:.0f} % each ({c['cores_used']:.2f} of {c['cpu_count']} cores in all); "
          f"simulator ran at {c['simulator_realtime_factor'] or 0:.3f} x real time (worst lag "
          f"{1000 * c['simulator_max_lag_s']:.0f} ms)")
    print(f"wrote {', '.join(p.name for p in files + [out / 'summary.json'])} to {out}")
    behind = (1.0 - (c["simulator_realtime_factor"] or 1.0)) * c["wall_s"]
    if c["simulator_max_lag_s"] > MAX_SIM_LAG_S or behind > MAX_SIM_LAG_S:
        print(f"offboard demo: WARNING: the simulator fell {max(c['simulator_max_lag_s'], behind):.1f} s behind real time "
              f"(load average {c['load_average_1min_at_end']:.1f} on {c['cpu_count']} cores): the machine is "
              f"overloaded: telemetry slows down (daemons may see link losses), bearings arrive late. "
              f"Close other programs and run again",
              file=sys.stderr)
    for d in res.daemons:
        if d["stderr_tail"]:
            print(f"--- {d['name']} {d['exit']}; last lines of {out / 'daemons' / (d['name'] + '.stderr')}:",
                  file=sys.stderr)
            print(d["stderr_tail"], file=sys.stderr)
    if res.interrupted:
        print("offboard demo: interrupted; daemons and simulator stopped", file=sys.stderr)
        return 130
    if res.crashed:
        hint = ""
        if any("Address already in use" in (d["stderr_tail"] or "") for d in res.daemons):
            hint = " (a UDP port was taken by another program after the free-port check: run again)"
        print(f"offboard demo: FAILED: {', '.join(res.crashed)} did not finish cleanly{hint}", file=sys.stderr)
        return 1
    if not flown:
        print("offboard demo: FAILED: the formation flight did not run to its end", file=sys.stderr)
        return 1
    if not converged:
        bad = [str(r.id) for r in rows if not r.converged]
        print(f"offboard demo: NOT CONVERGED: followers {', '.join(bad)} exceeded their bound "
              f"({edge_bound:g} per edge) in the final {args.final_window:g} s", file=sys.stderr)
        return 1
    print(f"offboard demo: CONVERGED: every follower's bearing error stayed below {edge_bound:g} per edge "
          f"in the final {args.final_window:g} s")
    return 0
