"""Leader reference trajectories: v0(t), its derivative and its integral. Pure numpy.

``t`` is mission time in seconds (UNIX time minus the shared mission start time), so every daemon
of a swarm evaluates the same v0(t). Before the start (t < 0) the reference is at rest.

Profiles (local NED, m/s):
- ``static``:   v0 = 0;
- ``constant``: v0 = c;
- ``sinusoid``: v0 = c + a sin(2 pi t / T) per axis (the paper's Case 1c is
  c = [0, 0, 1], a = [3, 0, 0], T = 20 s in its ENU frame).

The leader flies p_ref(t) = p_start + displacement(t) with displacement = integral_0^t v0
(closed form, no integration drift).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .core.motion import LeaderVelocity  # the one implementation of v0(t) and its integral

PROFILES = ("static", "constant", "sinusoid")


@dataclass(frozen=True)
class Reference:
    profile: str = "static"
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)  # c
    amplitude: tuple[float, float, float] = (0.0, 0.0, 0.0)  # a (sinusoid only)
    period_s: float = 20.0  # T (sinusoid only)

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"reference.profile: must be one of {PROFILES}, got {self.profile!r}")
        if not self.period_s > 0:
            raise ValueError(f"reference.period_s: must be > 0, got {self.period_s}")

    def _c(self) -> np.ndarray:
        return np.zeros(3) if self.profile == "static" else np.asarray(self.velocity, float)

    def _a(self) -> np.ndarray:
        return np.asarray(self.amplitude, float) if self.profile == "sinusoid" else np.zeros(3)

    @property
    def omega(self) -> float:
        return 2.0 * np.pi / self.period_s

    @cached_property
    def motion(self) -> LeaderVelocity:
        return LeaderVelocity(tuple(self._c()), tuple(self._a()), self.period_s)

    def v0(self, t: float) -> np.ndarray:
        """Reference velocity (3,) at mission time t (zero before the start)."""
        return np.zeros(3) if t < 0 else self.motion.v0(t)

    def v0_dot(self, t: float) -> np.ndarray:
        return np.zeros(3) if t < 0 else self.motion.v0_dot(t)

    def displacement(self, t: float) -> np.ndarray:
        """integral_0^t v0 (3,), zero for t <= 0."""
        return np.zeros(3) if t <= 0 else self.motion.displacement(t)

    def max_speed(self) -> float:
        """An upper bound on |v0(t)| (for checking against the speed limit)."""
        return float(np.linalg.norm(np.abs(self._c()) + np.abs(self._a())))

    def transformed(self, R: np.ndarray) -> "Reference":
        """The same profile with every vector multiplied by the 3x3 matrix R (frame change)."""
        R = np.asarray(R, float)
        tup = lambda x: tuple(float(y) for y in R @ np.asarray(x, float))  # noqa: E731
        return Reference(self.profile, tup(self.velocity), tup(self.amplitude), self.period_s)


@dataclass(frozen=True)
class LeaderTracker:
    """Leader velocity setpoint with feedback on its own reference position:
    v_sp = v0(t) + kp (p_ref(t) - p), p_ref(t) = p_start + displacement(t)."""

    reference: Reference
    p_start: np.ndarray
    kp: float

    def p_ref(self, t: float) -> np.ndarray:
        return np.asarray(self.p_start, float) + self.reference.displacement(t)

    def velocity_setpoint(self, t: float, p: np.ndarray) -> np.ndarray:
        return self.reference.v0(t) + self.kp * (self.p_ref(t) - np.asarray(p, float))
