"""Monte-Carlo inputs that both simulators read the same way: bearing noise and a random
disturbance. Pure numpy; the compiled kernel (kernels.py) has a twin of each formula.

- ``BearingNoise``: additive noise on the measured unit bearings, g + sigma z (then renormalised by
  the law's ``EdgeSet.sanitize``), either a pre-drawn table ``(K, B, M, d)`` (control step, run,
  edge, axis) or a counter-based Gaussian: z = f(seed, run, step, edge, axis) through splitmix64
  and Box-Muller, so 1,000 runs x 20,000 steps need no table and any run can be recomputed alone.
- ``RandomDisturbance``: d(t) = bias + sum_k amplitude_k sin(omega_k t + phase_k) for t > t0,
  arrays (B, nf, d[, K]) per run, follower (``edges.agent_idx`` order) and axis. A plant's
  ``disturbance`` (``DoubleIntegrator(RandomDisturbance(...))``) in the numpy path.
- ``NoisyBearings(controller, noise)``: the numpy path's controller with the noise added to its
  bearings; ``offboard.batch.simulate`` reads the same object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GAMMA = np.uint64(0x9E3779B97F4A7C15)
MIX1 = np.uint64(0xBF58476D1CE4E5B9)
MIX2 = np.uint64(0x94D049BB133111EB)
TWO_PI = 2.0 * np.pi


def splitmix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's output function of state ``x`` (uint64 arrays, wrapping arithmetic)."""
    z = np.asarray(x, np.uint64)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * MIX1
        z = (z ^ (z >> np.uint64(27))) * MIX2
    return z ^ (z >> np.uint64(31))


def _uniform(key: np.uint64, counter: np.ndarray) -> np.ndarray:
    """Uniform in (0, 1) from the splitmix64 stream ``key`` at position ``counter``."""
    with np.errstate(over="ignore"):
        h = splitmix64(key + (counter + np.uint64(1)) * GAMMA)
    return ((h >> np.uint64(11)).astype(np.float64) + 0.5) * (1.0 / 9007199254740992.0)


def seed_key(seed: int) -> np.uint64:
    return splitmix64(np.uint64(seed & 0xFFFFFFFFFFFFFFFF))[()]


def hashed_normals(key: np.uint64, step: int, runs: np.ndarray, m: int, d: int) -> np.ndarray:
    """Standard normals (len(runs), m, d) for control step ``step``: axes 0, 1 are one Box-Muller
    pair, axis 2 the cosine half of a second pair. Counter = ((run * 2^32 + step) * m + edge) * 4 + c."""
    r = np.asarray(runs, np.uint64)[:, None]
    e = np.arange(m, dtype=np.uint64)[None, :]
    with np.errstate(over="ignore"):
        base = ((r * np.uint64(1 << 32) + np.uint64(step)) * np.uint64(m) + e) * np.uint64(4)
    out = np.empty((r.shape[0], m, d))
    for pair in range((d + 1) // 2):
        u1 = _uniform(key, base + np.uint64(2 * pair))
        u2 = _uniform(key, base + np.uint64(2 * pair + 1))
        rad = np.sqrt(-2.0 * np.log(u1))
        out[..., 2 * pair] = rad * np.cos(TWO_PI * u2)
        if 2 * pair + 1 < d:
            out[..., 2 * pair + 1] = rad * np.sin(TWO_PI * u2)
    return out


@dataclass(frozen=True, eq=False)
class BearingNoise:
    """Bearing noise: ``table`` (K, B, M, d) added as is, or ``sigma`` times hashed normals of
    ``seed`` (``table`` None). ``K`` must cover every control step of the run."""

    sigma: float = 0.0
    seed: int = 0
    table: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"BearingNoise.sigma: must be >= 0, got {self.sigma!r}")
        if self.table is not None:
            t = np.ascontiguousarray(self.table, float)
            if t.ndim != 4:
                raise ValueError(f"BearingNoise.table: need shape (steps, runs, edges, d), got {t.shape}")
            object.__setattr__(self, "table", t)

    @property
    def key(self) -> np.uint64:
        return seed_key(self.seed)

    def at(self, step: int, batch: int, m: int, d: int) -> np.ndarray:
        """The noise (B, M, d) added at control step ``step``."""
        if self.table is not None:
            if step >= self.table.shape[0] or self.table.shape[1:] != (batch, m, d):
                raise ValueError(f"BearingNoise.table: shape {self.table.shape} does not cover step {step} of "
                                 f"(runs, edges, d) = {(batch, m, d)}")
            return self.table[step]
        return self.sigma * hashed_normals(self.key, step, np.arange(batch), m, d)


@dataclass(frozen=True, eq=False)
class RandomDisturbance:
    """d(t) = bias + sum_k amplitude[..., k] sin(omega[..., k] t + phase[..., k]) for t > t0, else 0.

    bias (B, nf, d); amplitude, omega, phase (B, nf, d, K) (K may be 0). Returns (B, nf, d)."""

    t0: float
    bias: np.ndarray
    amplitude: np.ndarray
    omega: np.ndarray
    phase: np.ndarray

    def __post_init__(self) -> None:
        bias = np.ascontiguousarray(self.bias, float)
        if bias.ndim != 3:
            raise ValueError(f"RandomDisturbance.bias: need shape (runs, followers, d), got {bias.shape}")
        object.__setattr__(self, "bias", bias)
        for name in ("amplitude", "omega", "phase"):
            a = np.ascontiguousarray(getattr(self, name), float)
            if a.ndim != 4 or a.shape[:3] != bias.shape:
                raise ValueError(f"RandomDisturbance.{name}: need shape {bias.shape + ('K',)}, got {a.shape}")
            object.__setattr__(self, name, a)
        if not (self.amplitude.shape == self.omega.shape == self.phase.shape):
            raise ValueError("RandomDisturbance: amplitude, omega and phase need the same K")

    def __call__(self, t: float):
        if not t > self.t0:
            return 0.0
        out = self.bias.copy()
        for k in range(self.amplitude.shape[-1]):  # explicit order: the kernel sums the same way
            out = out + self.amplitude[..., k] * np.sin(self.omega[..., k] * t + self.phase[..., k])
        return out


class NoisyBearings:
    """A control law whose bearings get ``noise`` added before its ``step`` (the numpy path).

    Counts control steps from ``reset``; everything else is forwarded to the wrapped law."""

    def __init__(self, controller, noise: BearingNoise):
        self.controller, self.noise, self._step = controller, noise, 0

    def __getattr__(self, name):
        return getattr(self.controller, name)

    def reset(self, v=None):
        self._step = 0
        return self.controller.reset(v)

    def step(self, dt, g, valid, *args, **kw):
        g = np.asarray(g, float)
        noisy = g + self.noise.at(self._step, g.shape[0], g.shape[-2], g.shape[-1])
        self._step += 1
        return self.controller.step(dt, noisy, valid, *args, **kw)
