"""Formation metrics of a PX4 SITL trial from `offboard camera --record` (estimate and SIH truth).

Bearing error of an edge (i, j): |g_ij - g*_ij|, g_ij = (p_j - p_i) / |p_j - p_i|, computed from
positions resampled at 10 Hz. ``follower_edges``: sum over the edges with a follower at either
end (what the followers can correct); ``all_edges``: sum over every edge (the leaders' own edge
included). Steady values are medians over the second half of the mission. Settle time: first
mission time at which the 2 s rolling median of the truth follower-edge error is below
``SETTLE_THRESHOLD``; ``above_threshold_fraction``: share of the second half spent above it.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from offboard.formation_file import load_formation

RATE_HZ = 10.0
SETTLE_THRESHOLD = 0.3  # rad summed over the follower edges (~3.4 deg per edge for 5 edges)


def read_record(path: Path) -> dict:
    """{(source, agent): (t (k,), pos (k, 3))} sorted by time."""
    rows: dict = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            key = (r["source"], int(r["agent"]))
            rows.setdefault(key, []).append((float(r["t"]), float(r["n"]), float(r["e"]), float(r["d"])))
    out = {}
    for key, vals in rows.items():
        a = np.array(sorted(vals))
        out[key] = (a[:, 0], a[:, 1:4])
    return out


def resample(track, t_grid: np.ndarray) -> np.ndarray:
    t, p = track
    res = np.stack([np.interp(t_grid, t, p[:, k], left=np.nan, right=np.nan) for k in range(3)], axis=-1)
    # a gap of more than 1 s in the samples is a hole, not something to interpolate across
    idx = np.searchsorted(t, t_grid)
    gap = np.ones(t_grid.size, bool)
    ok = (idx > 0) & (idx < t.size)
    gap[ok] = (t[idx[ok]] - t[idx[ok] - 1]) > 1.0
    res[gap] = np.nan
    return res


def edge_errors(P: np.ndarray, edges: np.ndarray, g_star: np.ndarray) -> np.ndarray:
    """P (k, n, 3) -> |g - g*| (k, m)."""
    d = P[:, edges[:, 1]] - P[:, edges[:, 0]]
    g = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.linalg.norm(g - g_star[None], axis=-1)


def leader_floor(P: np.ndarray, edges: np.ndarray, g_star: np.ndarray, follower_idx: np.ndarray,
                 mask: np.ndarray, every: int = 5, formation=None) -> np.ndarray:
    """The smallest follower-edge error any follower positions could reach with the leaders where
    they truly are: min over followers of sum_mask |g - g*|, from the true followers' positions
    (scipy), every ``every``-th sample (NaN between). The floor that PX4's estimate of the leaders
    sets; no follower law can go below it."""
    from scipy.optimize import minimize

    out = np.full(P.shape[0], np.nan)
    em = edges[mask]
    gs = g_star[mask]
    for k in range(0, P.shape[0], every):
        if not np.all(np.isfinite(P[k])):
            continue
        base = P[k].copy()

        def cost(x):
            Q = base.copy()
            Q[follower_idx] = x.reshape(-1, 3)
            d = Q[em[:, 1]] - Q[em[:, 0]]
            n = np.linalg.norm(d, axis=-1, keepdims=True)
            return float(np.sum(np.sqrt(np.sum((d / np.maximum(n, 1e-9) - gs) ** 2, axis=-1) + 1e-12)))

        starts = [base[follower_idx].ravel()]
        if formation is not None:  # the followers' target for these leaders (least squares)
            starts.append(formation.target(base[np.asarray(formation.leader_idx)])[follower_idx].ravel())
        best = min(cost(x0) for x0 in starts)
        for x0 in starts:
            res = minimize(cost, x0, method="Powell", options={"xtol": 1e-4, "ftol": 1e-6})
            best = min(best, float(res.fun))
        out[k] = best
    return out


def settle_time(t: np.ndarray, err: np.ndarray, threshold: float, window_s: float = 2.0) -> float | None:
    """First time the rolling median (``window_s``) of ``err`` is below ``threshold`` (None: never).
    A floor that the noise crosses now and then would make "stays below" meaningless."""
    if t.size < 2:
        return None
    w = max(1, int(round(window_s / (t[1] - t[0]))))
    e = np.where(np.isfinite(err), err, np.inf)
    if e.size < w:
        return None
    med = np.median(np.lib.stride_tricks.sliding_window_view(e, w), axis=-1)
    hit = np.nonzero(med < threshold)[0]
    return float(t[hit[0] + w - 1]) if hit.size else None


def _med(x) -> float | None:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else None


def trial_metrics(record: Path, formation_path: Path, ids: list, start_at: float, duration: float,
                  daemon_logs: list | None = None) -> dict:
    f = load_formation(formation_path).embed_3d().to_frame("ned")
    edges = np.asarray(f.edges)
    target = f.target()
    d = target[edges[:, 1]] - target[edges[:, 0]]
    g_star = d / np.linalg.norm(d, axis=-1, keepdims=True)
    leaders = np.array([f.is_leader(a) for a in f.ids])
    follower_edge = ~(leaders[edges[:, 0]] & leaders[edges[:, 1]])
    tracks = read_record(Path(record))
    tm = np.arange(0.0, duration, 1.0 / RATE_HZ)
    grid = start_at + tm
    out: dict = {"rate_hz": RATE_HZ, "settle_threshold": SETTLE_THRESHOLD, "steady": {}, "series": {}}
    nominal = float(np.min([np.linalg.norm(target[i] - target[j]) for i in range(f.n) for j in range(i + 1, f.n)]))
    for source in ("truth", "estimate"):
        if not all((source, a) in tracks for a in f.ids):
            out["steady"][source] = {"follower_edges": None, "all_edges": None, "missing": True}
            continue
        P = np.stack([resample(tracks[(source, a)], grid) for a in f.ids], axis=1)
        e = edge_errors(P, edges, g_star)
        fe, ae = e[:, follower_edge].sum(axis=1), e.sum(axis=1)
        half = tm >= duration / 2
        out["steady"][source] = {"follower_edges": _med(fe[half]), "all_edges": _med(ae[half]),
                                 "follower_edges_p90": (float(np.nanpercentile(fe[half], 90))
                                                        if np.isfinite(fe[half]).any() else None),
                                 "final_follower_edges": _med(fe[-20:])}
        out["series"][source] = {"follower_edges": np.round(fe, 4).tolist(), "all_edges": np.round(ae, 4).tolist()}
        if source == "truth":
            out["settle_time_s"] = settle_time(tm, fe, SETTLE_THRESHOLD)
            out["above_threshold_fraction"] = float(np.mean(~(fe[half] < SETTLE_THRESHOLD)))
            sep = np.linalg.norm(P[:, :, None] - P[:, None, :], axis=-1)
            iu = np.triu_indices(f.n, 1)
            sep = sep[:, iu[0], iu[1]]
            out["min_separation_m"] = float(np.nanmin(sep)) if np.isfinite(sep).any() else None
            out["nominal_min_separation_m"] = nominal
            out["positions_truth"] = np.round(P, 3).tolist()
            fidx = np.flatnonzero(~leaders)
            floor = leader_floor(P, edges, g_star, fidx, follower_edge, formation=f)
            out["steady"]["truth"]["leader_floor_follower_edges"] = _med(floor[half])
            out["series"]["truth"]["leader_floor"] = np.where(np.isfinite(floor), np.round(floor, 4), None).tolist()
    out["t_mission"] = np.round(tm, 2).tolist()
    out["daemon_events"] = _events(daemon_logs or [])
    return out


def _events(paths: list) -> dict:
    """Counts of link losses, bearing holds and handshakes per vehicle from the daemons' logs."""
    from offboard.flightlog import read_log

    out = {}
    for p in paths:
        try:
            log = read_log(p)
        except Exception as exc:  # a missing or cut log is reported, not fatal
            out[Path(p).stem] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        events = [e for e in log.data.get("event", []) if e]
        text = " | ".join(str(e) for e in events)
        out[Path(p).stem] = {"link_lost": text.count("->link_lost"), "hold_bearings": text.count("->hold_bearings"),
                             "handshake": text.count("->handshake")}
    return out

