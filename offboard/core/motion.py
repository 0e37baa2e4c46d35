"""Leader motion (Assumption A3): leaders fly the reference velocity v0(t) exactly.

v0(t) = constant + amplitude * sin(2 pi t / period), per axis, so that the leaders' positions
p_l(t) = p_l(0) + integral_0^t v0 are available in closed form (no integration error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LeaderVelocity:
    constant: tuple[float, ...]
    amplitude: tuple[float, ...] | None = None
    period: float = 1.0

    @property
    def dim(self) -> int:
        return len(self.constant)

    def _amp(self) -> np.ndarray:
        return np.zeros(self.dim) if self.amplitude is None else np.asarray(self.amplitude, float)

    @property
    def omega(self) -> float:
        return 2.0 * np.pi / self.period

    def v0(self, t: float) -> np.ndarray:
        return np.asarray(self.constant, float) + self._amp() * np.sin(self.omega * t)

    def v0_dot(self, t: float) -> np.ndarray:
        return self._amp() * self.omega * np.cos(self.omega * t)

    def displacement(self, t: float) -> np.ndarray:
        """integral_0^t v0(s) ds, shape (d,)."""
        return np.asarray(self.constant, float) * t + self._amp() / self.omega * (1.0 - np.cos(self.omega * t))

    @property
    def is_static(self) -> bool:
        return not np.any(self.constant) and not np.any(self._amp())


def static(d: int) -> LeaderVelocity:
    return LeaderVelocity(tuple([0.0] * d))


def constant(value) -> LeaderVelocity:
    return LeaderVelocity(tuple(float(x) for x in value))
