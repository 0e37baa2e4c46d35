"""The sweep's camera: noisy, limited, intermittent bearings for the offline simulator, per run.

``simulate()`` asks its ``edges`` argument for the bearings once per control step
(``measured_from_positions``); ``SweepCamera`` answers like the daemon would see them:

- every ``frame_every`` control steps a frame is taken (``camera_rate_hz``; default every step);
- noise, range and dropout are the shared camera model's (``offboard/core/camera_model.py``:
  tangent-plane noise of ``noise_deg`` per axis via its ``perturb``);
- field of view: a point mass has no attitude, so each agent's camera axis is fixed in the world,
  pointing at the mean of its desired bearings (where its neighbours are in the target shape);
  an edge is in view if its bearing is within ``fov_half_angle_deg`` of that axis;
- a bearing missing from a frame is held, as the daemon's BearingBook does, until it is
  ``max_age_s`` old; older, it is invalid (it contributes nothing to the laws' sums).

Every parameter is per run, shape (B,). Each run draws its noise from its own generator, in
blocks of steps, so a run's bearings do not depend on which runs share its batch. No I/O.
"""

from __future__ import annotations

import numpy as np

from ..control import EdgeSet
from ..core.camera_model import perturb
from ..formation import bearings

BLOCK = 256  # control steps of noise drawn at once per run


class _Scaled:
    """Hands ``perturb`` pre-drawn standard normals scaled per run (its ``rng.normal`` call)."""

    def __init__(self, w: np.ndarray):
        self.w = w

    def normal(self, loc, scale, size):
        return loc + scale * self.w


class SweepCamera:
    """Drop-in for the ``edges`` argument of ``offboard.offline.simulator.simulate``.

    edges: the laws' EdgeSet; control_period: s; per-run arrays (B,): noise_deg, dropout,
    fov_half_angle_deg (180 = none), range_m (inf = none), frame_every (int >= 1), max_age_s;
    seeds (B,) int. After the run, ``valid_fraction`` (B,) is the mean share of valid bearings.
    """

    def __init__(self, edges: EdgeSet, control_period: float, *, noise_deg, dropout, fov_half_angle_deg,
                 range_m, frame_every, max_age_s, seeds):
        self.edges = edges
        self.tc = float(control_period)
        B = len(seeds)
        col = (lambda x: np.broadcast_to(np.asarray(x, float), (B,))[:, None])
        self.sigma = np.radians(col(noise_deg))[..., None]          # (B, 1, 1)
        self.dropout = col(dropout)                                  # (B, 1)
        self.cos_fov = np.cos(np.radians(col(fov_half_angle_deg)))
        self.limit_fov = np.asarray(fov_half_angle_deg, float) < 180.0
        self.range_m = col(range_m)
        self.every = np.broadcast_to(np.asarray(frame_every, int), (B,))
        self.max_age = col(max_age_s)
        self.rngs = [np.random.default_rng([int(s), 1]) for s in seeds]
        axis = edges.sum_per_agent(edges.g_star)                     # (na, d): mean desired bearing
        norm = np.linalg.norm(axis, axis=-1, keepdims=True)
        first = edges.g_star[np.searchsorted(edges.observer, np.arange(edges.na)).clip(0, max(edges.m - 1, 0))]
        axis = np.where(norm > 1e-6, axis / np.where(norm > 1e-6, norm, 1.0), first)
        self.edge_axis = axis[edges.observer]                        # (M, d)
        M, d = edges.m, edges.dim
        self.last_g = np.zeros((B, M, d))
        self.last_t = np.full((B, M), -np.inf)
        self._valid_sum = np.zeros(B)
        self._k = 0
        self._block: tuple[np.ndarray, np.ndarray] | None = None

    def __getattr__(self, name):  # everything else (agent_idx, relative_from_states...) is the EdgeSet's
        return getattr(self.edges, name)

    def _draws(self) -> tuple[np.ndarray, np.ndarray]:
        """This step's standard normals (B, M, d) and uniforms (B, M), from each run's own stream."""
        j = self._k % BLOCK
        if j == 0:
            M, d = self.edges.m, self.edges.dim
            z = np.stack([r.standard_normal((BLOCK, M, d)) for r in self.rngs], axis=1)
            u = np.stack([r.random((BLOCK, M)) for r in self.rngs], axis=1)
            self._block = (z, u)
        z, u = self._block
        return z[j], u[j]

    def measured_from_positions(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p (B, n, d) at this control step -> held bearings g (B, M, d), valid (B, M)."""
        t = self._k * self.tc
        z, u = self._draws()
        g, dist = bearings(p, self.edges.pairs)
        seen = (dist > 1e-9) & np.all(np.isfinite(g), axis=-1) & (dist <= self.range_m)
        g = np.where(seen[..., None], g, self.edge_axis)             # keep NaN out of the arithmetic
        if np.any(self.limit_fov):
            seen &= np.sum(g * self.edge_axis, axis=-1) >= self.cos_fov - 1e-12
        g = perturb(g, 1.0, _Scaled(z * self.sigma))
        fresh = seen & (u >= self.dropout) & ((self._k % self.every) == 0)[:, None]
        self.last_g = np.where(fresh[..., None], g, self.last_g)
        self.last_t = np.where(fresh, t, self.last_t)
        valid = (t - self.last_t) <= self.max_age + 1e-9
        self._valid_sum += valid.mean(axis=-1)
        self._k += 1
        return np.where(valid[..., None], self.last_g, 0.0), valid

    @property
    def valid_fraction(self) -> np.ndarray:
        return self._valid_sum / max(self._k, 1)
