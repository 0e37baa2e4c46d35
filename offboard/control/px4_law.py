"""The paper's NDO backstepping law redesigned for the vehicle PX4 is (law ``ndo_px4``; docs/algorithm.md,
"The PX4 law"). Two disturbances act on a follower flown by PX4:

1. PX4's velocity loop does not deliver the commanded acceleration: modelled as
   v' = (v_sp - v) / tau_loop + E (velocity mode) or v' = u + E (acceleration mode; E holds SIH's
   drag), with E estimated from the *reported* velocity by the paper's sinh observer (eq. 6).
2. The vehicle flies its estimate: its true velocity differs from the reported one by a slowly
   varying bias that only the bearings reveal. A bearing-integral estimate d_hat (the observer's
   integral action on the bearing error) is added to the virtual velocity:

    b       = sum_j P_gij (g_ij - g*_ij)                   (bearing term, as eq. 16)
    d_hat' = ki b            |d_hat| <= d_max, frozen while an agent has fewer than 2 valid edges
    v_des   = v0 + k1 b + d_hat                           (virtual velocity with integral action)
    u       = k2 (v_des - v) + v_des' - E_hat             (eq. 21 without the cross term)
    velocity mode:      v_sp = v + tau_loop u             (inverse of the loop model: lag compensation)
    acceleration mode:  a_sp = u

v_des' is a dirty derivative (``vdes_tau``) of v_des. With k2 tau_loop = 1 the velocity setpoint is
v_des + tau_loop (v_des' - E_hat): a lead on the virtual velocity, corrected by the observer.
"""

from __future__ import annotations

import numpy as np

from .backstepping import _Base, bearing_term
from .edges import EdgeSet
from .filters import DirtyDerivative, saturate_norm
from .gains import PX4LawGains
from .observer import NonlinearDisturbanceObserver


class PX4NDOController(_Base):
    """After ``step``: ``velocity_command`` (the velocity setpoint), ``u``, ``v_des``, ``d_hat``,
    ``E_hat`` (..., na, d); ``n_valid`` (..., na)."""

    def __init__(self, edges: EdgeSet, gains: PX4LawGains = PX4LawGains(), batch_shape: tuple = ()):
        super().__init__(edges, gains, batch_shape)
        gn = gains
        self.observer = NonlinearDisturbanceObserver(gn.r, gn.m1, gn.m2, gn.m3, gn.m4, self.shape,
                                                     gn.observer_arg_limit, gn.observer_max_substep, "zoh")
        self.differentiator = DirtyDerivative(gn.vdes_tau, self.shape)
        self.bearing_rate = DirtyDerivative(gn.rate_tau, self.batch_shape + (edges.m, edges.dim))
        self.inv_range = 1.0 / (edges.range_star if edges.range_star is not None else np.ones(edges.m))
        # the drift observer reads only bearings to leaders (they move with v0): a neighbouring
        # follower moving with us would hide our own motion and turn the term into positive feedback
        self.observe_edge = (edges.to_leader if edges.to_leader is not None else np.ones(edges.m, bool))
        self.reset()

    def reset(self, v: np.ndarray | None = None) -> None:
        """Observer from v (or the first measured v), d_hat kept: the drift outlives a hold."""
        self.observer.reset(None if v is None else self._agent_array(v, "v"))
        self.differentiator.reset()
        self.bearing_rate.reset()
        self._last_valid = None
        self.v_rep_f: np.ndarray | None = None
        z = np.zeros(self.shape)
        self.g_dot = np.zeros(self.batch_shape + (self.edges.m, self.edges.dim))
        self.w_hat = z  # drift estimate from the bearing rates (velocity disturbance)
        if not hasattr(self, "d_hat"):
            self.d_hat = z
        self.velocity_command = self.u = self.v_des = self.vdes_dot = z
        self.E_hat = self.observer.E_hat
        self._last_sp: np.ndarray | None = None
        self.saturated = np.zeros(self.shape[:-1], bool)
        self.n_valid = np.zeros(self.shape[:-1], int)

    def _drift_from_bearing_rates(self, dt, g, ok, v, v0, g_dot) -> np.ndarray:
        """w_hat = true velocity (from the bearing rates) - reported velocity, low-passed alike.

        g_ij' = P_gij (v_j - v_i) / rho_ij; over the edges to leaders (moving at v0) this sums to
        M (v0 - v_i), M = sum_j P_gij / rho_ij (rho: the desired ranges), so v_i = v0 - M^-1 sum g'.
        Agents with fewer than 2 leader bearings get no drift estimate."""
        a = dt / (self.gains.rate_tau + dt)
        self.v_rep_f = v.copy() if self.v_rep_f is None else self.v_rep_f + a * (v - self.v_rep_f)
        use = ok & self.observe_edge
        P = np.eye(g.shape[-1]) - g[..., :, None] * g[..., None, :]
        w = np.where(use, self.inv_range, 0.0)[..., None, None]
        M = np.einsum("am,...mij->...aij", self.edges._scatter, P * w)
        rhs = self.edges.sum_per_agent(np.where(use[..., None], g_dot, 0.0))
        M = M + 1e-3 * np.eye(g.shape[-1])
        v_true = v0 - np.linalg.solve(M, rhs[..., None])[..., 0]
        enough = (self.edges.degree(use) >= 2)[..., None]
        w_hat = np.where(enough, v_true - self.v_rep_f, 0.0)
        self.w_hat, _ = saturate_norm(w_hat, self.gains.d_max)
        return self.w_hat

    def rate_problems(self, dt: float) -> list[str]:
        out = []
        if self.gains.vdes_tau < dt:
            out.append(f"vdes_tau = {self.gains.vdes_tau:g} s is shorter than dt = {dt:g} s: the derivative rings")
        return out

    def step(self, dt: float, g, valid, v, v0, v0_dot=None, age=None) -> np.ndarray:
        """Bearings and the reported velocity at t -> acceleration u; ``velocity_command`` is the
        velocity-mode setpoint. ``age`` (..., M) s: how old each bearing is; the bearing is then
        predicted to now (+ ``predict_ahead_s``) with its measured rate."""
        gn = self.gains
        g, ok, restart = self._begin(dt, g, valid)
        self.g_dot = np.where(ok[..., None], self.bearing_rate.step(dt, g, restart), 0.0)
        horizon = gn.predict_ahead_s
        if age is not None:
            age = np.broadcast_to(np.asarray(age, float), ok.shape)
            horizon = horizon + np.clip(np.where(np.isfinite(age), age, 0.0), 0.0, 0.5)
        if np.any(horizon):
            gp = g + self.g_dot * np.asarray(horizon)[..., None]
            norm = np.linalg.norm(gp, axis=-1, keepdims=True)
            g = np.where(ok[..., None] & (norm > 0.5), gp / np.where(norm > 0.5, norm, 1.0), g)
        v = self._agent_array(v, "v")
        v = np.where(np.isfinite(v), v, 0.0)
        v0 = self._agent_array(v0, "v0")
        b = bearing_term(self.edges, g, ok)
        n_valid = self.edges.degree(ok)
        enough = (n_valid >= 2)[..., None]
        # conditional integration: only near the formation (no wind-up during the approach)
        near = enough & (np.linalg.norm(b, axis=-1, keepdims=True) < gn.integrate_below)
        d_hat = np.where(near, self.d_hat + dt * gn.ki * b, self.d_hat)
        self.d_hat, _ = saturate_norm(d_hat, gn.d_max)
        v_des, _ = saturate_norm(v0 + gn.k1 * b + self.d_hat, gn.max_speed)
        vdes_dot = self.differentiator.step(dt, v_des)
        if gn.kw > 0:
            w_hat = self._drift_from_bearing_rates(dt, g, ok, v, v0, self.g_dot)
            # the desired ranges stand in for the true ones only near the formation: far away they
            # under-read the own speed and the term would push on (1 below, 0 above twice the band)
            weight = np.clip(2.0 - np.linalg.norm(b, axis=-1, keepdims=True) / gn.integrate_below, 0.0, 1.0)
            v_des = v_des - gn.kw * weight * w_hat

        if not self.observer.initialised:
            self.observer.reset(v)
        # the model acceleration of the previous period (what the observer compares against)
        if self._last_sp is not None:
            model_u = (self._last_sp - v) / gn.tau_loop if gn.mode == "velocity" else self._last_sp
            self.observer.step(dt, v, model_u)
        E_hat = self.observer.E_hat if gn.use_observer else np.zeros(self.shape)
        E_hat = np.where(np.isfinite(E_hat), E_hat, 0.0)
        u, self.saturated = saturate_norm(gn.k2 * (v_des - v) + vdes_dot - E_hat, gn.max_accel)
        if gn.mode == "velocity":
            sp, _ = saturate_norm(v + gn.tau_loop * u, gn.max_speed)
        else:
            sp = u
        self._last_sp = sp
        self.velocity_command = sp if gn.mode == "velocity" else v_des
        self.u, self.v_des, self.vdes_dot, self.E_hat = u, v_des, vdes_dot, E_hat
        self.n_valid = n_valid
        return u
