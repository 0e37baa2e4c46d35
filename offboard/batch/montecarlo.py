"""Monte-Carlo inputs for a formation (random starts, bearing noise, disturbance) and random
formations of any size with a fixed edge degree (k nearest neighbours), for the benchmarks.
Pure numpy, seeded; every array is drawn here once, then both simulators read it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..formation import Formation, bearings_from_positions
from .inputs import BearingNoise, RandomDisturbance


@dataclass(frozen=True)
class MonteCarloSpec:
    """runs: batch size; spread: followers start at target + U(-spread, spread) per axis,
    resampled until every two agents are min_separation apart; noise_sigma: bearing noise (unit
    vector, per axis; 0.005 = 0.3 deg); disturbance after t0: a constant of norm <= bias_max
    plus a sinusoid of amplitude <= amplitude_max at omega in omega_range (rad/s), random phase,
    per follower and axis."""

    runs: int = 1000
    seed: int = 2026
    spread: float = 1.0
    min_separation: float = 0.5
    noise_sigma: float = 0.005
    t0: float = 10.0
    bias_max: float = 1.0
    amplitude_max: float = 0.5
    omega_range: tuple[float, float] = (0.5, 3.0)


def random_starts(rng: np.random.Generator, f: Formation, runs: int, spread: float,
                  min_separation: float) -> np.ndarray:
    """(runs, n, d) starts around f.target(): followers offset uniformly, rejection-sampled."""
    target = f.target()
    out = np.empty((0, f.n, f.dim))
    while out.shape[0] < runs:
        p = np.repeat(target[None], 2 * (runs - out.shape[0]) + 4, axis=0)
        p[:, f.follower_idx] += rng.uniform(-spread, spread, (p.shape[0], f.follower_idx.size, f.dim))
        dist = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) + np.eye(f.n) * 1e9
        out = np.concatenate([out, p[dist.min(axis=(1, 2)) >= min_separation]])
    return out[:runs]


def monte_carlo_inputs(f: Formation, m_edges: int, spec: MonteCarloSpec):
    """(positions0 (B, n, d), BearingNoise, RandomDisturbance) for ``f`` with ``m_edges`` directed
    edges seen by the followers (``EdgeSet.m``)."""
    del m_edges  # the hashed noise needs no table
    rng = np.random.default_rng(spec.seed)
    B, nf, d = spec.runs, f.follower_idx.size, f.dim
    p0 = random_starts(rng, f, B, spec.spread, spec.min_separation)
    direction = rng.normal(size=(B, nf, d))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    bias = direction * spec.bias_max * rng.uniform(0, 1, (B, nf, 1))
    amp = rng.uniform(0, spec.amplitude_max, (B, nf, d, 1))
    omega = rng.uniform(*spec.omega_range, (B, nf, d, 1))
    phase = rng.uniform(0, 2 * np.pi, (B, nf, d, 1))
    noise = BearingNoise(spec.noise_sigma, spec.seed)
    return p0, noise, RandomDisturbance(spec.t0, bias, amp, omega, phase)


def knn_formation(rng: np.random.Generator, n: int, d: int = 3, k: int = 4, spacing: float = 2.5,
                  leaders: int = 2) -> Formation:
    """``n`` agents uniform in a box of side spacing * n^(1/d) (at least 0.6 spacing apart), each
    joined to its ``k`` nearest neighbours (undirected, so degrees are about k..2k), the first
    ``leaders`` agents lead. Rigid-ish: enough edges for the law to act on every agent; bearing
    rigidity is not checked (the benchmarks measure cost, and start near the target)."""
    side = spacing * n ** (1.0 / d)
    pts = np.empty((0, d))
    while pts.shape[0] < n:
        x = rng.uniform(0.0, side, (n, d))
        pts = np.concatenate([pts, x])
        keep = [0]
        for i in range(1, pts.shape[0]):  # set-up only, O(n^2) once
            if len(keep) == n:
                break
            if np.min(np.linalg.norm(pts[keep] - pts[i], axis=1)) >= 0.6 * spacing:
                keep.append(i)
        pts = pts[keep]
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(n) * 1e18
    nearest = np.argsort(dist, axis=1)[:, :k]
    pairs = {tuple(sorted((i, int(j)))) for i in range(n) for j in nearest[i]}
    edges = np.array(sorted(pairs), int)
    ids = tuple(range(1, n + 1))
    return Formation(f"knn{n}", ids, tuple(range(1, leaders + 1)), edges, bearings_from_positions(pts, edges),
                     "ned", nominal_positions=pts, leader_positions=pts[:leaders])
