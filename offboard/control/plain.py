"""Plain bearing-only velocity law (Zhao & Zelazo, "Bearing rigidity and almost global bearing-only
formation stabilization", IEEE TAC 2016, the single-integrator law), the fair baseline on PX4:

    v_des_i = v0 + k sum_j -P_gij g*_ij          (= v0 + k b_i, b_i as in backstepping.bearing_term)

In velocity mode ``velocity_command`` (= v_des, saturated to max_speed) is streamed as it is. In
acceleration mode ``step`` returns u = kv (v_des - v) + v0dot (saturated to max_accel).
"""

from __future__ import annotations

import numpy as np

from .backstepping import _Base, bearing_term
from .edges import EdgeSet
from .filters import saturate_norm
from .gains import PlainGains


class BearingPlain(_Base):
    """After ``step``: ``velocity_command`` (..., na, d), ``u`` (..., na, d), ``n_valid`` (..., na)."""

    def __init__(self, edges: EdgeSet, gains: PlainGains = PlainGains(), batch_shape: tuple = ()):
        super().__init__(edges, gains, batch_shape)
        self.reset()

    def reset(self, v: np.ndarray | None = None) -> None:
        """Stateless law: nothing to forget (``v`` accepted for a uniform interface)."""
        self.velocity_command = self.u = np.zeros(self.shape)
        self.saturated = np.zeros(self.shape[:-1], bool)
        self.n_valid = np.zeros(self.shape[:-1], int)

    def rate_problems(self, dt: float) -> list[str]:
        return []

    def step(self, dt: float, g, valid, v=None, v0=None, v0_dot=None, age=None) -> np.ndarray:
        """Bearings at time t -> u (..., na, d) and ``velocity_command``; ``age`` is unused."""
        gn = self.gains
        g, ok, _ = self._begin(dt, g, valid)
        v0 = np.zeros(self.shape) if v0 is None else self._agent_array(v0, "v0")
        v_des, _ = saturate_norm(v0 + gn.k * bearing_term(self.edges, g, ok), gn.max_speed)
        u = np.zeros(self.shape) if v is None else gn.kv * (v_des - self._agent_array(v, "v"))
        if v0_dot is not None:
            u = u + self._agent_array(v0_dot, "v0_dot")
        self.u, self.saturated = saturate_norm(u, gn.max_accel)
        self.velocity_command = v_des
        self.n_valid = self.edges.degree(ok)
        return self.u
