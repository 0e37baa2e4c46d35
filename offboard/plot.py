"""``offboard plot LOG... [--out DIR]``: flight logs -> PNG figures (matplotlib, Agg).

One log gives that daemon's trajectory, the bearing error of its own edges and its velocity
error. Several logs of one swarm give one figure each for the swarm: all trajectories, the total
bearing error sum over the formation's edges |g_ij - g*_ij| (each edge from its observer's logged
bearing, or the reverse observer's negated bearing, sampled on a common time grid) and every
vehicle's velocity error |v - v0|.

Positions are each vehicle's local NED; the trajectory plot draws north/east/up.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from .flightlog import LogData, read_log


def add_arguments(p) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG", help="flight log CSV file(s) written by `offboard run`, "
                                                          "or directories of them")
    p.add_argument("--out", default=".", metavar="DIR", help="output directory for the PNG files (default .)")
    p.add_argument("--prefix", default=None, help="file name prefix (default: the vehicle or 'swarm')")


def _sample(log: LogData, t_grid: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Sample-and-hold ``values`` (N, ...) of ``log`` at ``t_grid`` (NaN before the first row)."""
    t = log.data["t"]
    idx = np.searchsorted(t, t_grid, side="right") - 1
    out = values[np.clip(idx, 0, len(t) - 1)].astype(float)
    out[idx < 0] = np.nan
    return out


def swarm_bearing_error(logs: list[LogData], dt: float = 0.1) -> tuple[np.ndarray, np.ndarray, int]:
    """Total bearing error over the formation's undirected edges from the logged bearings.

    Returns (t_grid UNIX seconds, error (T,), number of edges). An edge with no valid bearing
    from either end at a time gives NaN total there.
    """
    head = logs[0].header["formation"]
    ids = head["ids"]
    edges = np.asarray(head["edges"], int)
    g_star = np.asarray(head["bearings"], float)
    by_id = {lg.vehicle: lg for lg in logs}
    t0 = max(lg.data["t"][0] for lg in logs)
    t1 = min(lg.data["t"][-1] for lg in logs)
    grid = np.append(np.arange(t0, t1, dt), t1) if t1 > t0 else np.array([t0])
    per_edge = np.full((len(grid), len(edges)), np.nan)
    for k, (i, j) in enumerate(edges):
        a, b = ids[i], ids[j]
        for obs, nb, sign in ((a, b, 1.0), (b, a, -1.0)):
            lg = by_id.get(obs)
            if lg is None or nb not in lg.neighbours:
                continue
            g, ok = lg.bearings()
            col = lg.neighbours.index(nb)
            gs = _sample(lg, grid, g[:, col, :]) * sign
            oks = _sample(lg, grid, ok[:, col].astype(float)) > 0.5
            err = np.linalg.norm(gs - g_star[k], axis=1)
            fill = np.isnan(per_edge[:, k]) & oks
            per_edge[fill, k] = err[fill]
    return grid, per_edge.sum(axis=1), len(edges)


def own_bearing_error(log: LogData) -> np.ndarray:
    return log.data["bearing_error"]


def _mission_t(log: LogData, t: np.ndarray) -> np.ndarray:
    start = log.header.get("start_time")
    return t - (start if start is not None else log.data["t"][0])


def plot_logs(paths, out_dir=".", prefix=None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for p in map(Path, paths):  # a directory stands for the flight logs in it
        files += sorted(p.glob("*.csv")) if p.is_dir() else [p]
    if not files:
        raise ValueError(f"no flight logs in {', '.join(map(str, paths))}")
    logs = [read_log(p) for p in files]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = prefix or (f"vehicle{logs[0].vehicle}" if len(logs) == 1 else "swarm")
    written = []

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for lg in logs:
        p = lg.vec("")
        ok = np.all(np.isfinite(p), axis=1)
        ax.plot(p[ok, 1], p[ok, 0], -p[ok, 2], label=f"{lg.vehicle}" + (" (L)" if lg.header.get("role") == "leader" else ""))
        if ok.any():
            ax.scatter(p[ok][-1, 1], p[ok][-1, 0], -p[ok][-1, 2], s=20)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("up [m]")
    ax.set_title("trajectories (local NED shown as E/N/up)")
    ax.legend(fontsize=7, loc="upper left")
    written.append(out / f"{name}-trajectory.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    if len(logs) > 1:
        grid, err, m = swarm_bearing_error(logs)
        ax.plot(_mission_t(logs[0], grid), err, "k", label=f"swarm total ({m} edges)")
    for lg in logs:
        if lg.header.get("role") == "follower":
            ax.plot(_mission_t(lg, lg.data["t"]), own_bearing_error(lg), lw=0.8, label=f"{lg.vehicle} own edges")
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel("sum |g_ij - g*_ij|")
    ax.set_yscale("symlog", linthresh=0.01)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("bearing error")
    written.append(out / f"{name}-bearing-error.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    for lg in logs:
        ax.plot(_mission_t(lg, lg.data["t"]), lg.data["velocity_error"], lw=0.8, label=f"{lg.vehicle}")
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel("|v - v0| [m/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("velocity error")
    written.append(out / f"{name}-velocity-error.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    return written


def run(args) -> int:
    try:
        for p in plot_logs(args.logs, args.out, args.prefix):
            print(p)
    except (OSError, ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
