"""Bearing-only PD law (paper eq. 30, after Zhao & Zelazo), the paper's comparison baseline:

    u_i = kp sum_j (g_ij - g*_ij) + kd sum_j gdot_ij  (+ v0dot feed-forward)

gdot_ij is a Tustin dirty derivative (time constant ``gdot_tau``) of the *measured* bearing across
control steps, so the law needs nothing but bearings. Invalid edges contribute nothing; an edge
whose validity changes restarts its differentiator (no derivative spike).
"""

from __future__ import annotations

import numpy as np

from .backstepping import _Base
from .edges import EdgeSet
from .filters import DirtyDerivative, saturate_norm
from .gains import PDGains


class BearingOnlyPD(_Base):
    """After ``step``: ``g_dot`` (..., M, d), ``u_law``, ``u`` (..., na, d), ``saturated`` (..., na)."""

    def __init__(self, edges: EdgeSet, gains: PDGains = PDGains(), batch_shape: tuple = ()):
        super().__init__(edges, gains, batch_shape)
        self.differentiator = DirtyDerivative(gains.gdot_tau, self.batch_shape + (edges.m, edges.dim))
        self.reset()

    def reset(self, v: np.ndarray | None = None) -> None:
        """Forget the bearing history (``v`` is accepted for a uniform interface and unused)."""
        self.differentiator.reset()
        self._last_valid: np.ndarray | None = None
        self.g_dot = np.zeros(self.batch_shape + (self.edges.m, self.edges.dim))
        self.u = self.u_law = np.zeros(self.shape)
        self.saturated = np.zeros(self.shape[:-1], bool)
        self.n_valid = np.zeros(self.shape[:-1], int)

    def rate_problems(self, dt: float) -> list[str]:
        """Why these gains should not run at control interval dt (empty: fine)."""
        if self.gains.gdot_tau < dt:
            return [f"gdot_tau = {self.gains.gdot_tau:g} s is shorter than dt = {dt:g} s: the derivative rings"]
        return []

    def step(self, dt: float, g, valid, v=None, v0=None, v0_dot=None, age=None) -> np.ndarray:
        """Bearings at time t -> acceleration command u (..., na, d). ``v``, ``v0``, ``age`` are unused."""
        gn = self.gains
        g, ok, restart = self._begin(dt, g, valid)
        g_dot = self.differentiator.step(dt, g, restart)
        mask = ok[..., None]
        err = np.where(mask, g - self.edges.g_star, 0.0)
        u_law = gn.kp * self.edges.sum_per_agent(err) + gn.kd * self.edges.sum_per_agent(np.where(mask, g_dot, 0.0))
        if v0_dot is not None:
            u_law = u_law + self._agent_array(v0_dot, "v0_dot")
        self.u, self.saturated = saturate_norm(u_law, gn.max_accel)
        self.g_dot, self.u_law = g_dot, u_law
        self.n_valid = self.edges.degree(ok)
        return self.u
