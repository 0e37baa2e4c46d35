"""Directed edges seen by a set of controlled agents, and the per-edge -> per-agent sums.

An ``EdgeSet`` lists the directed edges ``i -> j`` whose observer ``i`` is one of the controlled
agents ``agent_idx``. The control laws only ever see arrays over these edges:

- measured bearings ``g`` (..., M, d), unit, g_ij = (p_j - p_i) / |p_j - p_i|;
- a validity mask ``valid`` (..., M) bool: False where a bearing is missing (not seen, stale,
  NaN); an invalid edge contributes nothing to any sum.

Geometry is never re-implemented here: bearings come from ``offboard.formation.bearings``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..formation import Formation, bearings


@dataclass(frozen=True, eq=False)
class EdgeSet:
    """Directed edges observed by the controlled agents.

    agent_idx (na,) int: formation indices of the controlled agents, in output order;
    observer (M,) int: position *in agent_idx* of the observing agent i of edge i -> j;
    neighbour (M,) int: formation index j;
    g_star (M, d): desired bearing g*_ij.
    """

    agent_idx: np.ndarray
    observer: np.ndarray
    neighbour: np.ndarray
    g_star: np.ndarray
    range_star: np.ndarray | None = None  # (M,) desired distance of each edge (None: unknown)
    to_leader: np.ndarray | None = None  # (M,) bool: the neighbour is a leader (None: unknown)

    def __post_init__(self) -> None:
        for name in ("agent_idx", "observer", "neighbour"):
            a = np.asarray(getattr(self, name), dtype=int)
            if a.ndim != 1:
                raise ValueError(f"EdgeSet.{name}: must be 1-D, got shape {a.shape}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        g = np.array(self.g_star, dtype=float)
        if g.ndim != 2 or g.shape[0] != self.observer.size or self.neighbour.size != self.observer.size:
            raise ValueError(f"EdgeSet.g_star: need shape ({self.observer.size}, d) matching observer/neighbour, "
                             f"got {g.shape}")
        if not np.all(np.isfinite(g)) or np.any(np.abs(np.linalg.norm(g, axis=1) - 1.0) > 1e-6):
            raise ValueError("EdgeSet.g_star: every desired bearing must be a finite unit vector")
        if self.observer.size and (self.observer.min() < 0 or self.observer.max() >= self.agent_idx.size):
            raise ValueError(f"EdgeSet.observer: entries must index agent_idx (0..{self.agent_idx.size - 1})")
        g.setflags(write=False)
        object.__setattr__(self, "g_star", g)
        if self.range_star is not None:
            r = np.array(self.range_star, dtype=float)
            if r.shape != (self.observer.size,) or not np.all(np.isfinite(r)) or np.any(r <= 0):
                raise ValueError(f"EdgeSet.range_star: need ({self.observer.size},) positive finite distances")
            r.setflags(write=False)
            object.__setattr__(self, "range_star", r)
        if self.to_leader is not None:
            tl = np.array(self.to_leader, dtype=bool)
            if tl.shape != (self.observer.size,):
                raise ValueError(f"EdgeSet.to_leader: need ({self.observer.size},) booleans")
            tl.setflags(write=False)
            object.__setattr__(self, "to_leader", tl)
        # One-hot scatter matrix (na, M): S @ x sums edge rows into their observer's row.
        S = np.zeros((self.agent_idx.size, self.observer.size))
        S[self.observer, np.arange(self.observer.size)] = 1.0
        S.setflags(write=False)
        object.__setattr__(self, "_scatter", S)

    # ------------------------------------------------------------------ construction

    @classmethod
    def for_agents(cls, formation: Formation, agent_ids=None) -> "EdgeSet":
        """All directed edges i -> j with i among ``agent_ids`` (default: every follower).

        Edges are ordered by agent (in ``agent_ids`` order), then as ``formation.directed()``.
        """
        if agent_ids is None:
            agent_idx = np.asarray(formation.follower_idx, dtype=int)
        else:
            agent_idx = np.array([formation.index(a) for a in agent_ids], dtype=int)
            if len(set(agent_idx.tolist())) != agent_idx.size:
                raise ValueError(f"EdgeSet.for_agents: duplicate agent ids in {list(agent_ids)}")
        pairs, g_star = formation.directed()
        obs, nb, gs = [], [], []
        for pos, k in enumerate(agent_idx):
            hit = np.flatnonzero(pairs[:, 0] == k)
            obs.append(np.full(hit.size, pos))
            nb.append(pairs[hit, 1])
            gs.append(g_star[hit])
        d = formation.dim
        obs_a = np.concatenate(obs) if obs else np.zeros(0, int)
        nb_a = np.concatenate(nb) if nb else np.zeros(0, int)
        try:  # the target shape at the stored leader positions fixes the desired ranges
            target = formation.target()
            ranges = np.linalg.norm(target[nb_a] - target[agent_idx[obs_a]], axis=-1)
            ranges = ranges if np.all(np.isfinite(ranges)) and np.all(ranges > 0) else None
        except Exception:
            ranges = None
        leaders = np.zeros(formation.n, bool)
        leaders[np.asarray(formation.leader_idx, dtype=int)] = True
        return cls(agent_idx, obs_a, nb_a, np.concatenate(gs) if gs else np.zeros((0, d)), ranges, leaders[nb_a])

    # ------------------------------------------------------------------ shapes

    @property
    def na(self) -> int:
        return int(self.agent_idx.size)

    @property
    def m(self) -> int:
        return int(self.observer.size)

    @property
    def dim(self) -> int:
        return int(self.g_star.shape[1])

    @property
    def pairs(self) -> np.ndarray:
        """(M, 2) formation indices (i, j) of every directed edge."""
        return np.column_stack([self.agent_idx[self.observer], self.neighbour])

    def degree(self, valid: np.ndarray | None = None) -> np.ndarray:
        """Number of (valid) edges per agent: (..., na) int."""
        if valid is None:
            return np.bincount(self.observer, minlength=self.na)
        return (np.asarray(valid, float) @ self._scatter.T).astype(int)

    # ------------------------------------------------------------------ data

    def measured_from_positions(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free bearings of a configuration: p (..., n, d) -> g (..., M, d), valid (..., M).

        Coincident or non-finite endpoints give ``valid = False`` and a zero bearing.
        """
        g, dist = bearings(p, self.pairs)
        valid = (dist > 1e-9) & np.all(np.isfinite(g), axis=-1)
        return np.where(valid[..., None], g, 0.0), valid

    def relative_from_states(self, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Relative positions and velocities p_j - p_i, v_j - v_i: (..., n, d) -> (..., M, d) each."""
        i, j = self.agent_idx[self.observer], self.neighbour
        return p[..., j, :] - p[..., i, :], v[..., j, :] - v[..., i, :]

    def sum_per_agent(self, x: np.ndarray) -> np.ndarray:
        """Sum edge rows into their observing agent: (..., M, d) -> (..., na, d)."""
        return self._scatter @ x

    def sanitize(self, g: np.ndarray, valid: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Measured bearings made safe: invalid, non-finite or near-zero rows become 0 and invalid;
        the rest are renormalised to unit length. Returns (g (..., M, d), valid (..., M))."""
        g = np.asarray(g, dtype=float)
        if g.shape[-2:] != (self.m, self.dim):
            raise ValueError(f"bearings: need shape (..., {self.m}, {self.dim}), got {g.shape}")
        with np.errstate(invalid="ignore", over="ignore"):
            norm = np.linalg.norm(g, axis=-1)
            ok = np.isfinite(norm) & (norm > 0.5) & (norm < 1.5)
        if valid is not None:
            valid = np.asarray(valid, dtype=bool)
            if valid.shape[-1:] != (self.m,):
                raise ValueError(f"valid: need shape (..., {self.m}), got {valid.shape}")
            ok = ok & valid
        with np.errstate(invalid="ignore", divide="ignore"):
            g = np.where(ok[..., None], g / np.where(ok, norm, 1.0)[..., None], 0.0)
        return g, ok
