"""Offline closed-loop simulator: discrete-time controller (zero-order hold) + continuous plant.

Per control period ``Tc`` the controller sees the bearings of the sampled configuration, the
followers' velocities and v0, v0'; its output is held while the plant integrates over the period,
either with fixed-step RK4 (``dt``, ``Tc / dt`` sub-steps) or with scipy's adaptive
``solve_ivp`` (a cross-check). Leaders fly v0 exactly (Assumption A3). Everything is vectorised
over a batch of runs ``B`` and over agents: positions are ``(B, n, d)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..formation import Formation, bearing_error, bearings, project
from offboard.core.motion import LeaderVelocity
from offboard.core.plants import Plant


@dataclass
class SimResult:
    t: np.ndarray               # (T,) logged times
    p: np.ndarray               # (T, B, n, d) all agents, formation order
    v: np.ndarray               # (T, B, n, d)
    u: np.ndarray               # (T, B, nf, d) control input applied from t on (last row repeats)
    v0: np.ndarray              # (T, d)
    bearing_error: np.ndarray   # (T, B) sum_k |g_k - g*_k|
    follower_idx: np.ndarray    # (nf,) formation indices of the controlled agents (u's order)
    leader_idx: np.ndarray
    peak_u: np.ndarray          # (B,) max over every control step and follower of |u_i|; (B, G) with groups
    min_distance: np.ndarray    # (B,) min over every control step and agent pair of |p_i - p_j|; (B, G)
    dt: float
    control_period: float
    wall_time: float
    integrator: str

    @property
    def velocity_error(self) -> np.ndarray:
        """v_i - v0 of the followers, (T, B, nf, d)."""
        return self.v[:, :, self.follower_idx] - self.v0[:, None, None, :]

    @property
    def batch(self) -> int:
        return self.p.shape[1]


def whole_steps(total: float, step: float) -> int | None:
    """How many ``step``s make ``total`` (>= 1), or None if it is not a whole multiple (to 1e-9).
    The one rule for dt, control period and duration (simulator, scenario and sweep files)."""
    k = int(round(total / step))
    if k < 1 or abs(k * step - total) > 1e-9 * max(1.0, total):
        return None
    return k


def _steps(total: float, step: float, what: str) -> int:
    k = whole_steps(total, step)
    if k is None:
        raise ValueError(f"{what}: {total} is not a whole multiple of {step}")
    return k


def run_layout(positions0, edges, duration: float, dt: float, control_period: float | None,
               log_interval: float):
    """The step counts and agent layout of a run (shared with offboard.batch): control period Tc,
    control steps, RK4 substeps per control step, log stride, positions (B, n, d) and the follower
    and leader indices (int64)."""
    Tc = dt if control_period is None else control_period
    n_ctrl = _steps(duration, Tc, "duration")
    n_sub = _steps(Tc, dt, "control_period")
    log_every = max(1, int(round(log_interval / Tc)))
    p_all0 = np.array(positions0, float)
    if p_all0.ndim == 2:
        p_all0 = p_all0[None]
    fidx = np.asarray(edges.agent_idx, np.int64)
    lidx = np.setdiff1d(np.arange(p_all0.shape[1]), fidx).astype(np.int64)
    return Tc, n_ctrl, n_sub, log_every, p_all0, fidx, lidx


def _rk4(plant: Plant, t: float, h: float, p, v, u):
    a1 = plant.acceleration(t, p, v, u)
    p2, v2 = p + 0.5 * h * v, v + 0.5 * h * a1
    a2 = plant.acceleration(t + 0.5 * h, p2, v2, u)
    p3, v3 = p + 0.5 * h * v2, v + 0.5 * h * a2
    a3 = plant.acceleration(t + 0.5 * h, p3, v3, u)
    p4, v4 = p + h * v3, v + h * a3
    a4 = plant.acceleration(t + h, p4, v4, u)
    return (p + h / 6.0 * (v + 2 * v2 + 2 * v3 + v4),
            v + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4))


def _ivp(plant: Plant, t: float, h: float, p, v, u, method: str, rtol: float, atol: float):
    from scipy.integrate import solve_ivp

    shape = p.shape

    def rhs(tt, y):
        pp, vv = y.reshape(2, *shape)
        return np.concatenate([vv.ravel(), plant.acceleration(tt, pp, vv, u).ravel()])

    sol = solve_ivp(rhs, (t, t + h), np.concatenate([p.ravel(), v.ravel()]), method=method,
                    rtol=rtol, atol=atol)
    if not sol.success:  # a diverged run: poison it rather than crash the batch
        return np.full(shape, np.nan), np.full(shape, np.nan)
    pp, vv = sol.y[:, -1].reshape(2, *shape)
    return pp, vv


def exact_alphadot(edges, k1: float, p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Analytic d/dt of alpha_i = -k1 sum_j P_gij g*_ij from true states (not bearing-only: it
    needs distances and relative velocities): (B, n, d) -> (B, na, d).

    d/dt(-P_g g*) = gdot (g . g*) + g (gdot . g*), gdot = P_g (v_j - v_i) / |p_j - p_i|.
    """
    e, ev = edges.relative_from_states(p, v)
    dist = np.linalg.norm(e, axis=-1, keepdims=True)
    g = e / dist
    gdot = project(g, ev) / dist
    gs = edges.g_star
    term = gdot * np.sum(g * gs, axis=-1, keepdims=True) + g * np.sum(gdot * gs, axis=-1, keepdims=True)
    return k1 * edges.sum_per_agent(term)


def _group_layout(groups, n: int, fidx: np.ndarray):
    """Agent pairs ordered by group and reduceat offsets for pairs and for followers."""
    labels = np.zeros(n, int) if groups is None else np.asarray(groups, int)
    if labels.shape != (n,):
        raise ValueError(f"groups: need one label per agent ({n}), got shape {labels.shape}")
    ii, jj = np.triu_indices(n, k=1)
    same = labels[ii] == labels[jj]
    ii, jj = ii[same], jj[same]
    order = np.argsort(labels[ii], kind="stable")
    ii, jj = ii[order], jj[order]
    names = np.unique(labels)
    pair_starts = np.searchsorted(labels[ii], names)
    fl = labels[fidx]
    if np.any(np.diff(fl) < 0):
        raise ValueError("groups: the controlled agents must be listed group by group")
    f_starts = np.searchsorted(fl, names)
    if np.any(np.diff(np.append(pair_starts, ii.size)) == 0) or np.any(np.diff(np.append(f_starts, fl.size)) == 0):
        raise ValueError("groups: every group needs at least two agents and one follower")
    return ii, jj, pair_starts, f_starts


def simulate(formation: Formation, plant: Plant, controller, edges, leader_velocity: LeaderVelocity,
             positions0: np.ndarray, follower_velocities0: np.ndarray | None = None, *,
             dt: float, duration: float, control_period: float | None = None,
             log_interval: float = 0.01, integrator: str = "rk4", ivp_method: str = "RK45",
             rtol: float = 1e-9, atol: float = 1e-9, progress=None, groups=None,
             alphadot: str = "differentiated") -> SimResult:
    """Run a batch of closed-loop simulations.

    ``positions0`` (B, n, d) or (n, d): all agents at t = 0 (leaders' rows give p_l(0));
    ``follower_velocities0`` (B, nf, d) or None (zero), in ``edges.agent_idx`` order;
    ``controller`` has ``reset(v0_followers)`` and ``step(dt, g, valid, v_f, v0, v0_dot) -> u``
    with batch shape (B,). ``progress(done, total)`` is called now and then. ``groups`` (n,)
    labels independent sub-formations simulated side by side (the sweep): ``peak_u`` and
    ``min_distance`` are then per group, (B, G), with distances only within a group.
    ``alphadot="exact"`` hands the NDO law the analytic alpha-dot (``exact_alphadot``) instead of
    letting it differentiate alpha across steps (the bearing-only default).
    """
    if alphadot not in ("differentiated", "exact"):
        raise ValueError(f"alphadot must be 'differentiated' or 'exact', got {alphadot!r}")
    exact = alphadot == "exact" and hasattr(controller, "virtual_velocity")
    if integrator not in ("rk4", "solve_ivp"):
        raise ValueError(f"integrator must be 'rk4' or 'solve_ivp', got {integrator!r}")
    Tc, n_ctrl, n_sub, log_every, p_all0, fidx, lidx = run_layout(positions0, edges, duration, dt, control_period,
                                                                  log_interval)
    B, n, d = p_all0.shape
    pl0 = p_all0[:, lidx]
    pf = p_all0[:, fidx].copy()
    vf = np.zeros_like(pf) if follower_velocities0 is None else np.broadcast_to(
        np.asarray(follower_velocities0, float), pf.shape).copy()
    g_star = formation.bearings
    ii, jj, pair_starts, f_starts = _group_layout(groups, n, fidx)
    G = pair_starts.size

    def assemble(t, pf_, vf_):
        p = np.empty((B, n, d))
        v = np.empty((B, n, d))
        p[:, lidx] = pl0 + leader_velocity.displacement(t)
        p[:, fidx] = pf_
        v[:, lidx] = leader_velocity.v0(t)
        v[:, fidx] = vf_
        return p, v

    n_log = n_ctrl // log_every + 2
    T = np.zeros(n_log)
    P = np.zeros((n_log, B, n, d))
    V = np.zeros((n_log, B, n, d))
    U = np.zeros((n_log, B, fidx.size, d))
    V0 = np.zeros((n_log, d))
    peak_u = np.zeros((B, G))
    min_dist = np.full((B, G), np.inf)
    controller.reset(vf.copy())
    start = time.perf_counter()
    row = 0
    u = np.zeros_like(pf)
    with np.errstate(all="ignore"):
        for k in range(n_ctrl + 1):
            t = k * Tc
            p, v = assemble(t, pf, vf)
            dist = np.linalg.norm(p[:, ii] - p[:, jj], axis=-1)
            # fmin: a diverged (NaN) run keeps its last value
            min_dist = np.fmin(min_dist, np.minimum.reduceat(dist, pair_starts, axis=-1))
            if k < n_ctrl:
                g, valid = edges.measured_from_positions(p)
                extra = {"alphadot_exact": exact_alphadot(edges, controller.gains.k1, p, v)} if exact else {}
                u = np.asarray(controller.step(Tc, g, valid, vf, leader_velocity.v0(t), leader_velocity.v0_dot(t),
                                               **extra))
                un = np.maximum.reduceat(np.linalg.norm(u, axis=-1), f_starts, axis=-1)
                peak_u = np.where(np.isfinite(un), np.fmax(peak_u, un), np.inf)
            if k % log_every == 0 or k == n_ctrl:
                if row < n_log:
                    T[row], P[row], V[row], U[row], V0[row] = t, p, v, u, leader_velocity.v0(t)
                    row += 1
            if k == n_ctrl:
                break
            if integrator == "rk4":
                for s in range(n_sub):
                    pf, vf = _rk4(plant, t + s * dt, dt, pf, vf, u)
            else:  # adaptive steps over the whole hold interval
                pf, vf = _ivp(plant, t, Tc, pf, vf, u, ivp_method, rtol, atol)
            if progress is not None and k % 200 == 0:
                progress(k, n_ctrl)
        if progress is not None:
            progress(n_ctrl, n_ctrl)
        T, P, V, U, V0 = T[:row], P[:row], V[:row], U[:row], V0[:row]
        g, _ = bearings(P, formation.edges)
        err = bearing_error(g, g_star)
    if groups is None:
        peak_u, min_dist = peak_u[:, 0], min_dist[:, 0]
    return SimResult(T, P, V, U, V0, err, fidx, lidx, peak_u, min_dist, dt, Tc,
                     time.perf_counter() - start, integrator)
