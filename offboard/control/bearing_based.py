"""Zhao & Zelazo's bearing-BASED double-integrator law (reference only: it needs relative
POSITIONS and VELOCITIES, not just bearings; "Translational and scaling formation maneuver control
via a bearing-based approach", IEEE TCNS 2017, the double-integrator leader-follower law):

    u_i = -kp sum_j P_g*ij (p_i - p_j) - kv sum_j P_g*ij (v_i - v_j) + v0dot
        =  kp sum_j P_g*ij e_ij        + kv sum_j P_g*ij (v_j - v_i)  + v0dot,   e_ij = p_j - p_i.

It is linear in the relative states and converges to the unique target whenever B_ff is
nonsingular; the offline simulator uses it as a ground-truth baseline.
"""

from __future__ import annotations

import numpy as np

from ..formation import project
from .backstepping import _Base
from .edges import EdgeSet
from .filters import saturate_norm
from .gains import BearingBasedGains


class BearingBasedReference(_Base):
    """NOT bearing-only. After ``step``: ``u_law``, ``u`` (..., na, d), ``saturated`` (..., na)."""

    def __init__(self, edges: EdgeSet, gains: BearingBasedGains = BearingBasedGains(), batch_shape: tuple = ()):
        super().__init__(edges, gains, batch_shape)
        self.reset()

    def reset(self, v: np.ndarray | None = None) -> None:
        self.u = self.u_law = np.zeros(self.shape)
        self.saturated = np.zeros(self.shape[:-1], bool)

    def rate_problems(self, dt: float) -> list[str]:
        return []

    def step(self, dt: float, rel_pos, rel_vel, v0_dot=None, valid=None) -> np.ndarray:
        """rel_pos, rel_vel (..., M, d): p_j - p_i, v_j - v_i per edge -> u (..., na, d)."""
        shape = self.batch_shape + (self.edges.m, self.edges.dim)
        e = np.broadcast_to(np.asarray(rel_pos, float), shape)
        w = np.broadcast_to(np.asarray(rel_vel, float), shape)
        gs = np.broadcast_to(self.edges.g_star, shape)
        per_edge = self.gains.kp * project(gs, e) + self.gains.kv * project(gs, w)
        ok = np.all(np.isfinite(per_edge), axis=-1)
        if valid is not None:
            ok = ok & np.broadcast_to(np.asarray(valid, bool), shape[:-1])
        u_law = self.edges.sum_per_agent(np.where(ok[..., None], per_edge, 0.0))
        if v0_dot is not None:
            u_law = u_law + self._agent_array(v0_dot, "v0_dot")
        self.u, self.saturated = saturate_norm(u_law, self.gains.max_accel)
        self.u_law = u_law
        return self.u
