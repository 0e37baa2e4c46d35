"""``offboard demo`` report: per-follower metrics on the truth trace, the convergence verdict,
tables (Markdown, CSV), the trace CSV, figures and summary.json. Pure numpy apart from the writers."""

from __future__ import annotations

import csv
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..formation import Formation, bearings
from ..core import metrics
from ..core.rotation import ned_to_enu
from .setup import FLOOR_ALTITUDE_M

MAX_SIM_LAG_S = 0.5  # warn beyond this: half the bearing age the demo lets daemons accept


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
    (T,), (T, k) -> (k,). NaN counts as above. The paper's CT of offboard.offline.metrics."""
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


@dataclass(frozen=True)
class HeightRow:
    id: int
    height_error: float   # mean over the final window of (actual - target) altitude, m (- = too low)
    lowest_altitude: float  # lowest altitude during the formation flight (t >= 0), m


def height_table(formation: Formation, trace: Trace, final_window: float) -> list[HeightRow]:
    """Per follower: its altitude against the target shape set by the leaders' TRUE positions
    (mean over the final window; bearing errors cannot show a layer that sags along a weakly stiff
    bearing mode), and its lowest altitude in formation flight."""
    fi = formation.follower_idx
    flying = trace.t >= 0
    final = flying & (trace.t >= trace.t[-1] - final_window)
    if not final.any():
        return []
    targets = np.stack([formation.target(p[formation.leader_idx]) for p in trace.pos[final]])  # (T', n, 3) NED
    err = -(trace.pos[final][:, fi, 2] - targets[:, fi, 2]).mean(axis=0)  # altitude = -z
    low = -trace.pos[flying][:, fi, 2].max(axis=0)
    return [HeightRow(int(formation.ids[k]), float(err[c]), float(low[c])) for c, k in enumerate(fi)]


def height_text(rows: list[HeightRow], final_window: float) -> str:
    return (f"altitude error vs the leaders' shape, mean of last {final_window:g} s (- = low), lowest altitude: "
            + ", ".join(f"{r.id}: {r.height_error:+.2f} m ({r.lowest_altitude:.1f} m)" for r in rows))


def floor_warning(rows: list[HeightRow], floor_m: float) -> str | None:
    """One line naming the followers whose true altitude went below the geofence floor, or None.
    The fence acts on the autopilot's position estimate, so the truth can go lower."""
    low = [r for r in rows if r.lowest_altitude < floor_m]
    if not low:
        return None
    return (f"offboard demo: WARNING: followers {', '.join(str(r.id) for r in low)} flew below the geofence floor "
            f"({floor_m:g} m above home), lowest {min(r.lowest_altitude for r in low):.1f} m (true altitude): the "
            f"fence acts on PX4's position estimate, and this formation's lower layer wanders with PX4's "
            f"velocity-estimate error (docs/results/demo_altitude.md)")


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
    enu = ned_to_enu(trace.pos)  # for an upright plot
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


def _print_table(rows: list[FollowerRow], bound: float, final_window: float) -> None:
    print(table_text(rows, bound, final_window), end="")


def report(args, f_ned: Formation, res, out: Path, edge_bound: float) -> int:
    """Write table, figures, trace and summary; print the verdict; return the exit status.
    ``res``: the run's ``offboard.demo.run.RunResult``."""
    tr = res.trace
    flown = tr.t.size > 1 and tr.t[-1] >= args.duration - 1.0
    rows = follower_table(f_ned, tr, edge_bound, args.final_window) if tr.t.size else []
    files = []
    if tr.t.size > 1:
        write_trace_csv(out / "truth.csv", f_ned, tr)
        files.append(out / "truth.csv")
        title = f"{f_ned.name}, {args.profile}, {args.law}"
        files += write_figures(out, f_ned, tr, edge_bound, title)
    if rows:
        write_table_csv(out / "followers.csv", rows)
        (out / "followers.md").write_text(table_text(rows, edge_bound, args.final_window))
        files += [out / "followers.csv", out / "followers.md"]
    heights = height_table(f_ned, tr, args.final_window) if tr.t.size else []
    converged = bool(rows) and flown and all(r.converged for r in rows) and not res.crashed
    summary = {
        "formation": f_ned.name, "profile": args.profile,
        "scenario": args.profile,  # the old name of "profile" (kept for readers of older summaries)
        "law": args.law, "setpoint": args.setpoint,
        "noise_deg": args.noise_deg, "duration_s": args.duration, "edge_bound": edge_bound,
        "final_window_s": args.final_window, "converged": converged, "flown_to_end": flown,
        "interrupted": res.interrupted, "crashed": res.crashed,
        "followers": [r.__dict__ | {"convergence_time": r.convergence_time if math.isfinite(r.convergence_time) else None}
                      for r in rows],
        "heights": [h.__dict__ for h in heights],
        "below_floor": [h.id for h in heights if h.lowest_altitude < FLOOR_ALTITUDE_M],
        "cpu": res.cpu, "daemons": res.daemons,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    print()
    if rows:
        _print_table(rows, edge_bound, args.final_window)
    if heights:
        print(height_text(heights, args.final_window))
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
    if (low := floor_warning(heights, FLOOR_ALTITUDE_M)) is not None:
        print(low, file=sys.stderr)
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
