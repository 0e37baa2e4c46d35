"""NDO-based bearing-only backstepping formation law (paper eqs. 6, 16, 17, 21); see
docs/algorithm.md for every sign and interpretation.

Per controlled agent i, with measured bearings g_ij of its valid edges:

    b_i      = sum_j P_gij (g_ij - g*_ij)          (= -sum_j P_gij g*_ij; bearing-only, no 1/|e|)
    alpha_i  = k1 b_i                               (eq. 16), saturated to max_speed
    s_i      = (v_i - v0) - alpha_i                 (eq. 17)
    u_i      = -k2 s_i + alphadot_i + k_cross b_i - Ehat_i + v0dot     (eq. 21), saturated to max_accel

alphadot_i is a Tustin dirty derivative of alpha_i across steps (bearing-only) unless the caller
passes ``alphadot_exact``. The observer (eq. 6) is fed the applied u (default) or the Butterworth-
filtered u (``observer_input="filtered"``, the paper's literal u^f).
"""

from __future__ import annotations

import numpy as np

from ..formation import project
from .edges import EdgeSet
from .filters import NYQUIST_FRACTION, ButterworthFilter, DirtyDerivative, saturate_norm
from .gains import BacksteppingGains
from .observer import NonlinearDisturbanceObserver

# Spectral radius of the sampled observer (predicted hold, paper m's) reaches 1 near r dt = 1.3.
OBSERVER_R_DT_MAX = 1.2


def bearing_term(edges: EdgeSet, g: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """b_i = sum over valid j of P_gij (g_ij - g*_ij): (..., M, d), (..., M) -> (..., na, d).

    ``g`` must already be sanitised (invalid rows zero). P_g (g - g*) = -P_g g* since P_g g = 0.
    """
    per_edge = -project(g, np.broadcast_to(edges.g_star, g.shape))
    return edges.sum_per_agent(np.where(valid[..., None], per_edge, 0.0))


class _Base:
    def __init__(self, edges: EdgeSet, gains, batch_shape: tuple = ()):
        self.edges, self.gains, self.batch_shape = edges, gains, tuple(batch_shape)
        self.shape = self.batch_shape + (edges.na, edges.dim)

    def _agent_array(self, x, name: str) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        try:
            return np.broadcast_to(x, self.shape)
        except ValueError:
            raise ValueError(f"{name}: cannot broadcast shape {x.shape} to {self.shape}") from None

    def _bearings(self, g, valid):
        g = np.broadcast_to(np.asarray(g, float), self.batch_shape + (self.edges.m, self.edges.dim))
        if valid is not None:
            valid = np.broadcast_to(np.asarray(valid, bool), self.batch_shape + (self.edges.m,))
        return self.edges.sanitize(g, valid)

    def _begin(self, dt: float, g, valid) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The start of every bearing law's step: dt checked, bearings sanitised, and the per-edge
        restart mask (..., M, 1) of edges whose validity changed since the last step (None at first)."""
        if not dt > 0:
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        g, ok = self._bearings(g, valid)
        restart = None if getattr(self, "_last_valid", None) is None else (ok != self._last_valid)[..., None]
        self._last_valid = ok
        return g, ok, restart


class NDOBacksteppingController(_Base):
    """Discrete-time NDO backstepping controller for the agents of ``edges``.

    After ``step``: ``alpha``, ``alphadot``, ``s``, ``E_hat``, ``v_hat`` (the estimates used for this
    step's u, i.e. at time t), ``u_law`` (before saturation), ``u`` (returned command),
    ``u_filtered`` (Butterworth output), all (..., na, d); ``saturated`` and ``alpha_saturated``
    (..., na) bool; ``n_valid`` (..., na) valid edges per agent.
    """

    def __init__(self, edges: EdgeSet, gains: BacksteppingGains = BacksteppingGains(), batch_shape: tuple = ()):
        super().__init__(edges, gains, batch_shape)
        gn = gains
        self.observer = NonlinearDisturbanceObserver(gn.r, gn.m1, gn.m2, gn.m3, gn.m4, self.shape,
                                                     gn.observer_arg_limit, gn.observer_max_substep,
                                                     gn.observer_hold)
        self.filter = ButterworthFilter(gn.filter_order, gn.filter_cutoff_hz, self.shape)
        self.differentiator = DirtyDerivative(gn.alphadot_tau, self.shape)
        self.reset()

    def reset(self, v: np.ndarray | None = None) -> None:
        """Initial state: vhat := v (or the first measured v), Ehat := 0, filters at rest."""
        self.observer.reset(None if v is None else self._agent_array(v, "v"))
        self.filter.reset(0.0)
        self.differentiator.reset()
        self._last_valid: np.ndarray | None = None
        z = np.zeros(self.shape)
        self.alpha = self.alphadot = self.s = self.u = self.u_law = self.u_filtered = self.velocity_command = z
        self.E_hat, self.v_hat = self.observer.E_hat, self.observer.v_hat
        self.saturated = self.alpha_saturated = np.zeros(self.shape[:-1], bool)
        self.n_valid = np.zeros(self.shape[:-1], int)

    def rate_problems(self, dt: float) -> list[str]:
        """Why these gains should not run at control interval dt (empty: fine). For config checks
        at start-up (the daemon knows its rate); ``step`` itself never refuses a dt."""
        gn, out = self.gains, []
        if gn.observer_hold == "predicted" and gn.r * dt > OBSERVER_R_DT_MAX:
            out.append(f"observer: r * dt = {gn.r * dt:.3g} > {OBSERVER_R_DT_MAX}: the sampled observer is unstable "
                       f"at dt = {dt:g} s; use r <= {OBSERVER_R_DT_MAX / dt:.3g}")
        if gn.filter_cutoff_hz > self.filter.effective_cutoff_hz(dt):
            out.append(f"filter_cutoff_hz = {gn.filter_cutoff_hz:g} is above {NYQUIST_FRACTION} / dt; "
                       f"it is clamped to {self.filter.effective_cutoff_hz(dt):.3g} Hz")
        if gn.alphadot_tau < dt:
            out.append(f"alphadot_tau = {gn.alphadot_tau:g} s is shorter than dt = {dt:g} s: the derivative rings")
        return out

    def _repair_observer(self, v: np.ndarray) -> None:
        # Protected mode only: a non-finite estimate (e.g. after a NaN velocity) restarts from v.
        bad = ~(np.isfinite(self.observer.v_hat) & np.isfinite(self.observer.E_hat))
        if np.any(bad):
            self.observer.v_hat = np.where(bad, np.where(np.isfinite(v), v, 0.0), self.observer.v_hat)
            self.observer.E_hat = np.where(bad, 0.0, self.observer.E_hat)

    def virtual_velocity(self, g, valid=None) -> np.ndarray:
        """alpha (..., na, d) of eq. 16, saturated to max_speed if set. No state change."""
        g, ok = self._bearings(g, valid)
        alpha, _ = saturate_norm(self.gains.k1 * bearing_term(self.edges, g, ok), self.gains.max_speed)
        return alpha

    def step(self, dt: float, g, valid, v, v0, v0_dot, alphadot_exact=None, age=None) -> np.ndarray:
        """One control period: bearings at time t -> acceleration command u (..., na, d);
        ``velocity_command`` = v0 + alpha (the velocity-mode setpoint). ``age`` is accepted for a
        uniform interface and unused."""
        if not dt > 0:
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        gn = self.gains
        g, ok = self._bearings(g, valid)
        v = self._agent_array(v, "v")
        v0 = self._agent_array(v0, "v0")
        v0_dot = self._agent_array(v0_dot, "v0_dot")
        b = bearing_term(self.edges, g, ok)
        alpha, self.alpha_saturated = saturate_norm(gn.k1 * b, gn.max_speed)

        # An agent whose valid edge set changed restarts its differentiator (no derivative spike).
        restart = None
        if self._last_valid is not None and np.any(ok != self._last_valid):
            changed = self.edges.degree(ok != self._last_valid) > 0
            restart = np.broadcast_to(changed[..., None], self.shape)
        self._last_valid = ok
        alphadot = self.differentiator.step(dt, alpha, restart)
        if alphadot_exact is not None:
            alphadot = self._agent_array(alphadot_exact, "alphadot_exact")

        if not self.observer.initialised:
            self.observer.reset(v)
        E_hat, v_hat = self.observer.E_hat, self.observer.v_hat
        s = (v - v0) - alpha
        u_law = -gn.k2 * s + alphadot + gn.k_cross * b - E_hat + v0_dot
        u, self.saturated = saturate_norm(u_law, gn.max_accel)
        u_f = self.filter.step(dt, u)
        self.observer.step(dt, v, u if gn.observer_input == "applied" else u_f)
        if gn.protected:
            self._repair_observer(v)

        self.alpha, self.alphadot, self.s, self.u_law, self.u, self.u_filtered = alpha, alphadot, s, u_law, u, u_f
        self.velocity_command = v0 + alpha
        self.E_hat, self.v_hat = E_hat, v_hat
        self.n_valid = self.edges.degree(ok)
        return u
