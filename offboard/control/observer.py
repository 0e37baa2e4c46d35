"""Nonlinear disturbance observer (paper eq. 6), one per controlled agent and axis:

    vhat' = Ehat + u_obs
    Ehat' = r^2 ( -m1 sinh(m2 (vhat - v)) - m3 sinh(m4 Ehat / r) )

Linearised: (vhat - v, Ehat) has characteristic polynomial s^2 + r m3 m4 s + r^2 m1 m2
(poles -200 +- 245j at r = 100, m1 = 5, m2 = m3 = m4 = 2).

Discretisation: over one control interval the input u_obs and the measured velocity v are held
(zero-order hold) and the ODE is integrated with classical RK4 in equal sub-steps no longer than
``substep_bound()``, so the update is stable at any outer dt (50 Hz daemon or 1 kHz sim).
"""

from __future__ import annotations

import math

import numpy as np


def sinh_limited(x: np.ndarray, c: float | None) -> np.ndarray:
    """sinh(x) for |x| <= c, continued linearly (value and slope matched) beyond; c=None: sinh."""
    if c is None:
        with np.errstate(over="ignore", invalid="ignore"):
            return np.sinh(x)
    xc = np.clip(x, -c, c)
    return np.sinh(xc) + np.cosh(c) * (x - xc)


class NonlinearDisturbanceObserver:
    """State ``v_hat``, ``E_hat`` of shape ``shape`` (..., na, d)."""

    def __init__(self, r: float, m1: float, m2: float, m3: float, m4: float, shape: tuple,
                 arg_limit: float | None = None, max_substep: float = 1e-3):
        self.r, self.m1, self.m2, self.m3, self.m4 = map(float, (r, m1, m2, m3, m4))
        self.shape, self.arg_limit, self.max_substep = tuple(shape), arg_limit, float(max_substep)
        self.v_hat = np.zeros(self.shape)
        self.E_hat = np.zeros(self.shape)
        self.initialised = False

    def reset(self, v: np.ndarray | None = None) -> None:
        self.v_hat = np.zeros(self.shape) if v is None else np.broadcast_to(np.asarray(v, float), self.shape).copy()
        self.E_hat = np.zeros(self.shape)
        self.initialised = v is not None

    def substep_bound(self) -> float:
        """Largest RK4 sub-step: 1 / (spectral bound of the Jacobian), capped by max_substep.

        The Jacobian is [[0, 1], [-r^2 m1 m2 c, -r m3 m4 c]] with c = cosh of the (limited)
        arguments; with a limit c <= cosh(limit), without one the nominal c = 1 is used (the
        literal law: large arguments can then make the update unstable, by design).
        """
        c = 1.0 if self.arg_limit is None else math.cosh(self.arg_limit)
        rho = self.r * self.m3 * self.m4 * c + self.r * math.sqrt(self.m1 * self.m2 * c) + 1e-12
        return min(self.max_substep, 1.0 / rho)

    def _rhs(self, vh, E, v, u):
        c = self.arg_limit
        dE = self.r ** 2 * (-self.m1 * sinh_limited(self.m2 * (vh - v), c)
                            - self.m3 * sinh_limited(self.m4 * E / self.r, c))
        return E + u, dE

    def step(self, dt: float, v: np.ndarray, u_obs: np.ndarray) -> None:
        """Advance (v_hat, E_hat) from t to t + dt with v and u_obs held."""
        if not self.initialised:
            self.reset(v)
        n = max(1, math.ceil(dt / self.substep_bound() - 1e-9))
        h = dt / n
        vh, E = self.v_hat, self.E_hat
        with np.errstate(over="ignore", invalid="ignore"):
            for _ in range(n):
                a1, b1 = self._rhs(vh, E, v, u_obs)
                a2, b2 = self._rhs(vh + 0.5 * h * a1, E + 0.5 * h * b1, v, u_obs)
                a3, b3 = self._rhs(vh + 0.5 * h * a2, E + 0.5 * h * b2, v, u_obs)
                a4, b4 = self._rhs(vh + h * a3, E + h * b3, v, u_obs)
                vh = vh + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
                E = E + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
        self.v_hat, self.E_hat = vh, E
