"""Nonlinear disturbance observer (paper eq. 6), one per controlled agent and axis:

    vhat' = Ehat + u_obs
    Ehat' = r^2 ( -m1 sinh(m2 (vhat - v)) - m3 sinh(m4 Ehat / r) )

Linearised: (vhat - v, Ehat) has characteristic polynomial s^2 + r m3 m4 s + r^2 m1 m2
(poles -200 +- 245j at r = 100, m1 = 5, m2 = m3 = m4 = 2).

Discretisation: over one control interval the input u_obs is held (zero-order hold), the measured
velocity is either predicted from the sample with the observer's model (default) or held, and the
ODE is integrated with classical RK4 in equal sub-steps no longer than
``substep_bound()`` (evaluated from the state at the start of the interval), so the update is
stable at any outer dt (50 Hz daemon or 1 kHz sim), and the literal and the protected observer
take the very same sub-steps while no argument comes near the limit.
"""

from __future__ import annotations

import math

import numpy as np

ARG_MARGIN = 0.5  # the sub-step bound assumes sinh arguments this much larger than now
OBSERVER_HOLDS = ("predicted", "zoh")
MAX_SUBSTEPS = 2000  # per call; only an escaping literal observer gets here


def sinh_limited(x: np.ndarray, c: float | None) -> np.ndarray:
    """sinh(x) for |x| <= c, continued linearly (value and slope matched) beyond; c=None: sinh."""
    if c is None:
        return np.sinh(x)
    xc = np.clip(x, -c, c)
    return np.sinh(xc) + np.cosh(c) * (x - xc)


class NonlinearDisturbanceObserver:
    """State ``v_hat``, ``E_hat`` of shape ``shape`` (..., na, d)."""

    def __init__(self, r: float, m1: float, m2: float, m3: float, m4: float, shape: tuple,
                 arg_limit: float | None = None, max_substep: float = 1e-3, hold: str = "predicted"):
        if hold not in OBSERVER_HOLDS:
            raise ValueError(f"observer hold: must be one of {OBSERVER_HOLDS}, got {hold!r}")
        self.hold = hold
        self.r, self.m1, self.m2, self.m3, self.m4 = map(float, (r, m1, m2, m3, m4))
        self.shape, self.arg_limit, self.max_substep = tuple(shape), arg_limit, float(max_substep)
        self.v_hat = np.zeros(self.shape)
        self.E_hat = np.zeros(self.shape)
        self.initialised = False
        self.last_substeps = 0

    def reset(self, v: np.ndarray | None = None) -> None:
        self.v_hat = np.zeros(self.shape) if v is None else np.broadcast_to(np.asarray(v, float), self.shape).copy()
        self.E_hat = np.zeros(self.shape)
        self.initialised = v is not None

    def substep_bound(self, v: np.ndarray | None = None) -> float:
        """Largest stable RK4 sub-step at the current state, capped by ``max_substep``.

        The Jacobian is [[0, 1], [-r^2 m1 m2 c_v, -r m3 m4 c_E]] with c_v = cosh(m2 (vhat - v)),
        c_E = cosh(m4 Ehat / r) (arguments limited to ``arg_limit`` if set), so its spectral radius
        is at most rho = max(r m3 m4 c_E, r sqrt(m1 m2 c_v)). RK4 is stable for every
        left-half-plane h*lambda with |h*lambda| <= 2.6; we take h <= 2 / rho, with the arguments
        enlarged by ``ARG_MARGIN`` because they move during the interval.
        """
        a_v = 0.0 if v is None else float(np.max(np.abs(self.m2 * (self.v_hat - v)), initial=0.0))
        a_E = float(np.max(np.abs(self.m4 * self.E_hat / self.r), initial=0.0))
        lim = math.inf if self.arg_limit is None else self.arg_limit
        with np.errstate(over="ignore", invalid="ignore"):
            c_v = np.cosh(min(a_v + ARG_MARGIN, lim))
            c_E = np.cosh(min(a_E + ARG_MARGIN, lim))
        rho = max(self.r * self.m3 * self.m4 * c_E, self.r * math.sqrt(self.m1 * self.m2 * c_v), 1e-12)
        if not math.isfinite(rho):
            return 0.0
        return min(self.max_substep, 2.0 / rho)

    def _rhs(self, vh, E, v, u):
        c, r2 = self.arg_limit, self.r * self.r
        dE = (-r2 * self.m1) * sinh_limited(self.m2 * (vh - v), c) - (r2 * self.m3) * sinh_limited(
            (self.m4 / self.r) * E, c)
        return E + u, dE

    def step(self, dt: float, v: np.ndarray, u_obs: np.ndarray) -> None:
        """Advance (v_hat, E_hat) from t to t + dt; u_obs is held over the interval.

        Between samples the measured velocity is reconstructed as v(t + tau) = v + slope * tau with
        slope = E_hat(t) + u_obs ("predicted": the observer's own model of the plant, eq. 5) or
        slope = 0 ("zoh": v held). n equal RK4 sub-steps, n = ceil(dt / substep_bound(state at t)),
        at most ``MAX_SUBSTEPS`` (only an escaping literal observer needs more).
        """
        if not self.initialised:
            self.reset(v)
        vh, E = self.v_hat, self.E_hat
        bound = self.substep_bound(v)
        n = MAX_SUBSTEPS if not bound > 0 else min(MAX_SUBSTEPS, max(1, math.ceil(dt / bound - 1e-9)))
        h = dt / n
        with np.errstate(over="ignore", invalid="ignore"):
            slope = E + u_obs if self.hold == "predicted" else 0.0
            for k in range(n):
                v0 = v + (k * h) * slope
                vm = v0 + (0.5 * h) * slope
                v1 = v0 + h * slope
                a1, b1 = self._rhs(vh, E, v0, u_obs)
                a2, b2 = self._rhs(vh + 0.5 * h * a1, E + 0.5 * h * b1, vm, u_obs)
                a3, b3 = self._rhs(vh + 0.5 * h * a2, E + 0.5 * h * b2, vm, u_obs)
                a4, b4 = self._rhs(vh + h * a3, E + h * b3, v1, u_obs)
                vh = vh + (h / 6.0) * (a1 + 2.0 * (a2 + a3) + a4)
                E = E + (h / 6.0) * (b1 + 2.0 * (b2 + b3) + b4)
        self.v_hat, self.E_hat = vh, E
        self.last_substeps = n
