"""Beyond the paper: many random formations and starts, both laws, one vectorised run per law.

Random formations: ``n`` agents uniform in a box (at least ``min_separation`` apart), two random
leaders, a random spanning tree plus random extra edges until B_ff is nonsingular and reasonably
conditioned (lambda_min(B_ff) >= ``min_lambda``); bearings come from the nominal positions. The
paper's cube (3D) and pentagon (2D) are added too. Each formation gets random starts: followers at
their targets plus a uniform offset in [-spread, spread]^d (resampled until every two agents are
``min_separation`` apart).

All formations of one dimension are simulated at once as the disjoint union of their graphs (the
laws are local to edges, so the components do not interact) with the starts along the batch axis:
a few simulate() calls replace hundreds of runs. Metrics are computed per component.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..control import EdgeSet, make_controller
from ..formation import Formation, FormationError, bearing_error, bearings, make_formation
from .metrics import run_metrics
from offboard.core.motion import LeaderVelocity
from offboard.core.plants import DoubleIntegrator, step_disturbance
from .simulator import SimResult, simulate


@dataclass(frozen=True)
class SweepConfig:
    seed: int = 2023
    formations_per_dim: int = 24        # random shapes per dimension (2D and 3D)
    starts_per_formation: int = 2       # batch size
    paper_copies: int = 6               # extra components: the cube (3D) / pentagon (2D), own random starts
    agents: tuple[int, int] = (5, 8)    # inclusive range of agents per random formation
    spacing: float = 2.5                # box side = spacing * n^(1/d)
    min_separation: float = 0.8
    min_lambda: float = 0.05
    spread: float = 2.0
    dt: float = 1e-3
    duration: float = 16.0
    disturbance_time: float = 8.0
    speed: float = 1.0                  # v0 = speed * (1, ..., 1)
    laws: tuple = (("ndo_backstepping", {"k1": 90, "k2": 10, "r": 100, "m1": 5, "m2": 2, "m3": 2, "m4": 2}),
                   ("bearing_pd", {"kp": 98.7, "kd": 87.4}))

    @property
    def runs(self) -> int:
        return 2 * (self.formations_per_dim + self.paper_copies) * self.starts_per_formation


def random_formation(rng: np.random.Generator, n: int, d: int, cfg: SweepConfig, name: str) -> Formation:
    side = cfg.spacing * n ** (1.0 / d)
    for _ in range(200):
        pts = []
        while len(pts) < n:
            x = rng.uniform(0.0, side, d)
            if all(np.linalg.norm(x - q) >= cfg.min_separation * 1.5 for q in pts):
                pts.append(x)
        pos = np.array(pts)
        order = rng.permutation(n)
        edges = {tuple(sorted((int(order[k]), int(order[rng.integers(k)])))) for k in range(1, n)}
        leaders = rng.choice(n, 2, replace=False)
        candidates = [(i, j) for i in range(n) for j in range(i + 1, n) if (i, j) not in edges]
        rng.shuffle(candidates)
        for extra in [None] + candidates:
            if extra is not None:
                edges.add(extra)
            try:
                f = make_formation(name, range(1, n + 1), (leaders + 1).tolist(),
                                   [(i + 1, j + 1) for i, j in sorted(edges)], None, "ned",
                                   nominal_positions=pos, leader_positions=pos[leaders])
            except FormationError:
                continue
            if f.uniqueness().lambda_min >= cfg.min_lambda:
                return f
    raise RuntimeError("could not draw a random formation")  # pragma: no cover - 200 tries


def _random_starts(rng, f: Formation, count: int, cfg: SweepConfig) -> np.ndarray:
    target = f.target()
    out = []
    while len(out) < count:
        p = target.copy()
        p[f.follower_idx] += rng.uniform(-cfg.spread, cfg.spread, (f.follower_idx.size, f.dim))
        dist = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(f.n) * 1e9
        if dist.min() >= cfg.min_separation:
            out.append(p)
    return np.array(out)


def union(formations: list[Formation], name: str) -> tuple[Formation, np.ndarray]:
    """The disjoint union (agents and edges of component k offset), and each agent's component."""
    ids, leaders, edges, g, groups = [], [], [], [], []
    off = 0
    for k, f in enumerate(formations):
        ids += [off + a for a in range(f.n)]
        leaders += [off + int(i) for i in f.leader_idx]
        edges.append(f.edges + off)
        g.append(f.bearings)
        groups += [k] * f.n
        off += f.n
    ids_t = tuple(i + 1 for i in ids)
    lead = tuple(i + 1 for i in leaders)
    u = Formation(name, ids_t, lead, np.concatenate(edges), np.concatenate(g), "ned")
    return u, np.array(groups)


@dataclass
class Component:
    formation: Formation
    agents: np.ndarray      # indices into the union
    kind: str               # "random" | "cube" | "pentagon"


def build(cfg: SweepConfig, cube: Formation, pentagon: Formation):
    """Per dimension: (union formation, groups, components, starts (B, N, d))."""
    rng = np.random.default_rng(cfg.seed)
    out = {}
    for d, paper in ((2, pentagon), (3, cube)):
        forms = [random_formation(rng, int(rng.integers(cfg.agents[0], cfg.agents[1] + 1)), d, cfg, f"random{d}d_{k}")
                 for k in range(cfg.formations_per_dim)]
        kinds = ["random"] * len(forms) + [paper.name] * cfg.paper_copies
        forms += [paper] * cfg.paper_copies
        uni, groups = union(forms, f"sweep{d}d")
        starts = np.concatenate([_random_starts(rng, f, cfg.starts_per_formation, cfg) for f in forms], axis=1)
        comps, off = [], 0
        for f, kind in zip(forms, kinds):
            comps.append(Component(f, np.arange(off, off + f.n), kind))
            off += f.n
        out[d] = (uni, groups, comps, starts)
    return out


def component_result(res: SimResult, comp: Component, k: int) -> SimResult:
    """The union run restricted to one component (its own formation indices)."""
    f, a = comp.formation, comp.agents
    P, V = res.p[:, :, a], res.v[:, :, a]
    fpos = np.flatnonzero(np.isin(res.follower_idx, a))
    g, _ = bearings(P, f.edges)
    return SimResult(res.t, P, V, res.u[:, :, fpos], res.v0, bearing_error(g, f.bearings),
                     np.asarray(f.follower_idx), np.asarray(f.leader_idx), res.peak_u[:, k],
                     res.min_distance[:, k], res.dt, res.control_period, res.wall_time, res.integrator)


def run_sweep(cfg: SweepConfig, cube: Formation, pentagon: Formation, progress_factory=None) -> dict:
    """Simulate every (formation, start) under each law; per-run metrics and a summary per law."""
    setup = build(cfg, cube, pentagon)
    windows = [(0.0, cfg.disturbance_time), (cfg.disturbance_time, cfg.duration)]
    runs: dict[str, list] = {law: [] for law, _ in cfg.laws}
    for d, (uni, groups, comps, starts) in setup.items():
        edges = EdgeSet.for_agents(uni)
        v0 = LeaderVelocity(tuple([cfg.speed] * d))
        plant = DoubleIntegrator(step_disturbance(cfg.disturbance_time, np.ones(d)))
        for law, gains in cfg.laws:
            ctrl = make_controller(law, edges, gains, batch_shape=(starts.shape[0],))
            bar = progress_factory(f"sweep {d}D [{law}] {len(comps) * starts.shape[0]} runs") if progress_factory else None
            res = simulate(uni, plant, ctrl, edges, v0, starts, None, dt=cfg.dt, duration=cfg.duration,
                           log_interval=0.01, groups=groups,
                           progress=None if bar is None else (lambda k, n, b=bar: (setattr(b, "total", n), b.update(k))))
            if bar is not None:
                bar.close()
            for k, comp in enumerate(comps):
                m = run_metrics(component_result(res, comp, k), windows)
                for b in range(starts.shape[0]):
                    w0, w1 = m["windows"]
                    finite = bool(np.isfinite(m["final_bearing_error"][b]))
                    runs[law].append({
                        "dim": d, "formation": comp.formation.name, "kind": comp.kind, "agents": comp.formation.n,
                        "edges": comp.formation.m, "start": b, "diverged": not finite,
                        "converged_undisturbed": bool(np.isfinite(w0["ct_bearing_error"][b])),
                        "converged_disturbed": bool(np.isfinite(w1["ct_bearing_error"][b])),
                        "ct_bearing_error": [float(w0["ct_bearing_error"][b]), float(w1["ct_bearing_error"][b])],
                        "rms_bearing_error": [float(w0["rms_bearing_error"][b]), float(w1["rms_bearing_error"][b])],
                        "final_bearing_error": float(m["final_bearing_error"][b]),
                        "min_distance": float(m["min_distance"][b]),
                        "peak_u": float(m["peak_u"][b]),
                        "table2": {key: [np.asarray(w[key][b], float).tolist() for w in (w0, w1)]
                                   for key in TABLE2_KEYS},
                    })
    out = {"config": {k: v for k, v in cfg.__dict__.items()}, "windows": windows,
           "summary": {law: summarise(r) for law, r in runs.items()}, "runs": runs}
    if "ndo_backstepping" in runs and "bearing_pd" in runs:
        out["table2_ordering"] = {
            kind: ordering(runs["ndo_backstepping"], runs["bearing_pd"], kind) for kind in ("all", "random", "cube", "pentagon")}
    return out


TABLE2_KEYS = ("rms_velocity_error", "rms_bearing_error", "ct_velocity_error", "ct_bearing_error")


def _cells(run: dict):
    """Table 2's 12 cells of one run: (name, value, lower_is_better_strictly)."""
    out = []
    for k, wname in enumerate(("undisturbed", "disturbed")):
        t = run["table2"]
        for key in TABLE2_KEYS:
            vals = t[key][k] if isinstance(t[key][k], list) else [t[key][k]]
            for a, v in enumerate(vals[:2]):
                name = f"{key}{'' if len(vals) == 1 else f'[axis {a + 1}]'} {wname}"
                out.append((name, np.inf if v is None or not np.isfinite(v) else v, not key.startswith("ct")))
    return out


def ordering(proposed: list[dict], pd: list[dict], kind: str = "all") -> dict:
    """How often the proposed law beats PD in each Table 2 cell (paired runs, same starts).
    RMS cells: strictly lower; convergence times: no later."""
    pairs = [(a, b) for a, b in zip(proposed, pd) if kind == "all" or a["kind"] == kind]
    if not pairs:
        return {}
    wins: dict[str, int] = {}
    every = 0
    for a, b in pairs:
        ok_all = True
        for (name, x, strict), (_, y, _) in zip(_cells(a), _cells(b)):
            ok = x < y if strict else x <= y
            wins[name] = wins.get(name, 0) + int(ok)
            ok_all &= ok
        every += int(ok_all)
    n = len(pairs)
    return {"runs": n, "proposed_wins_every_cell": every / n, "proposed_wins_cell": {k: v / n for k, v in wins.items()}}


def _median(xs) -> float | None:
    xs = np.asarray([x for x in xs if x is not None and np.isfinite(x)], float)
    return float(np.median(xs)) if xs.size else None


def summarise(runs: list[dict]) -> dict:
    n = len(runs)
    ok = [r for r in runs if not r["diverged"]]
    return {
        "runs": n,
        "diverged": n - len(ok),
        "converged_undisturbed": sum(r["converged_undisturbed"] for r in runs),
        "converged_disturbed": sum(r["converged_disturbed"] for r in runs),
        "median_ct_bearing_error_undisturbed": _median(r["ct_bearing_error"][0] for r in runs),
        "median_rms_bearing_error": [_median(r["rms_bearing_error"][0] for r in ok),
                                     _median(r["rms_bearing_error"][1] for r in ok)],
        "median_final_bearing_error": _median(r["final_bearing_error"] for r in ok),
        "median_min_distance": _median(r["min_distance"] for r in ok),
        "median_peak_u": _median(r["peak_u"] for r in ok),
        "collisions_below_0.1m": sum(r["min_distance"] < 0.1 for r in ok),
    }
