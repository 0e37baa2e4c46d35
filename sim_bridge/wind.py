"""Wind for N vehicles: a constant mean plus first-order Gauss-Markov gusts. Pure numpy, no I/O."""

from __future__ import annotations

import math

import numpy as np


class Wind:
    """Per-vehicle wind velocity (n, 3) NED: a constant mean plus first-order Gauss-Markov gusts."""

    def __init__(self, n: int, mean_ned=(0.0, 0.0, 0.0), gust_sigma: float = 0.0, gust_tau_s: float = 2.0,
                 rng: np.random.Generator | None = None):
        self.mean = np.asarray(mean_ned, dtype=float).reshape(3)
        self.sigma = float(gust_sigma)
        self.tau = float(gust_tau_s)
        if not (np.all(np.isfinite(self.mean)) and self.sigma >= 0 and self.tau > 0):
            raise ValueError(f"Wind: mean must be finite, gust_sigma >= 0 and gust_tau_s > 0 "
                             f"(got {self.mean.tolist()}, {gust_sigma}, {gust_tau_s})")
        self.rng = rng or np.random.default_rng()
        self._pending_dt = 0.0
        self.gust = self.sigma * self.rng.standard_normal((n, 3)) if self.sigma > 0 else np.zeros((n, 3))
        self._vel = self.mean + self.gust

    UPDATE_PERIOD_S = 0.02  # gusts are Gauss-Markov with tau of seconds: 50 Hz updates suffice

    def update(self, dt: float) -> np.ndarray:
        self._pending_dt += dt
        if self.sigma > 0 and self._pending_dt >= self.UPDATE_PERIOD_S:
            dt, self._pending_dt = self._pending_dt, 0.0
            phi = math.exp(-dt / self.tau)
            self.gust *= phi
            self.gust += self.sigma * math.sqrt(1 - phi * phi) * self.rng.standard_normal(self.gust.shape)
            self._vel = self.mean + self.gust
        return self._vel

    def velocity(self) -> np.ndarray:
        return self.mean + self.gust
