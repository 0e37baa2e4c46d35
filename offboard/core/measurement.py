"""The bearing measurement type that every bearing source produces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FRAMES = ("frd", "ned")  # body FRD (camera rigidly on the body) or local NED
# Reason codes of BearingMeasurement.check(), in the order they are tested.
PROBLEM_CODES = ("bad_frame", "bad_shape", "nan", "zero", "non_unit", "bad_timestamp", "bad_sigma",
                 "bad_covariance", "bad_predicted", "self_bearing")
COV_SYMMETRY_TOL = 1e-9  # |c01 - c10| allowed, relative to the largest entry


@dataclass(frozen=True, slots=True)
class BearingMeasurement:
    """One bearing from ``observer`` to ``neighbour`` (formation agent ids).

    ``vector``: (3,) unit vector in ``frame``; ``timestamp``: UNIX seconds (``time.time()``) of the
    exposure; ``sigma``: isotropic tangent-plane standard deviation in rad, or ``covariance``: (2, 2)
    tangent-plane covariance in rad^2; ``predicted``: tracker output with no detection this frame.
    """

    observer: int
    neighbour: int
    vector: np.ndarray
    frame: str
    timestamp: float
    sigma: float | None = None
    covariance: np.ndarray | None = None
    predicted: bool = False

    def problem(self, tol: float = 1e-3) -> str | None:
        """Why this measurement must not be used, or None when it is well formed."""
        found = self.check(tol)
        return None if found is None else found[1]

    def check(self, tol: float = 1e-3) -> tuple[str, str] | None:
        """Like ``problem()`` but as ``(reason_code, message)``; codes are in ``PROBLEM_CODES``."""
        v = np.asarray(self.vector, dtype=float)
        if self.frame not in FRAMES:
            return "bad_frame", f"frame {self.frame!r} is not one of {FRAMES}"
        if v.shape != (3,):
            return "bad_shape", f"vector must have 3 components, got shape {v.shape}"
        if not np.all(np.isfinite(v)):
            return "nan", "vector is not finite"
        norm = float(np.linalg.norm(v))
        if norm < 1e-9:
            return "zero", "vector is zero"
        if abs(norm - 1.0) > tol:
            return "non_unit", f"vector is not unit (norm {norm:.4g})"
        if not np.isfinite(self.timestamp):
            return "bad_timestamp", "timestamp is not finite"
        if self.sigma is not None and not (np.isfinite(self.sigma) and self.sigma >= 0):
            return "bad_sigma", f"sigma must be a finite number >= 0, got {self.sigma}"
        if self.covariance is not None:
            c = np.asarray(self.covariance, dtype=float)
            if c.shape != (2, 2) or not np.all(np.isfinite(c)):
                return "bad_covariance", "covariance must be a finite 2x2 matrix"
            why = covariance_problem(c)
            if why:
                return "bad_covariance", "covariance is " + why
        if not isinstance(self.predicted, (bool, np.bool_)):
            return "bad_predicted", f"predicted must be a boolean, got {self.predicted!r}"
        if self.observer == self.neighbour:
            return "self_bearing", "observer and neighbour are the same vehicle"
        return None


def covariance_problem(c: np.ndarray) -> str | None:
    """Why a finite 2x2 matrix is not a covariance (symmetric positive semi-definite), or None."""
    return covariance_problem_2x2(float(c[0, 0]), float(c[0, 1]), float(c[1, 0]), float(c[1, 1]))


def covariance_problem_2x2(a: float, b: float, c: float, d: float) -> str | None:
    """``covariance_problem`` of the finite matrix [[a, b], [c, d]] in plain floats. A symmetric
    2x2 matrix is PSD iff both diagonal entries and the determinant are >= 0; the determinant is
    taken on the matrix scaled to 1, so that tiny entries do not underflow to 0."""
    scale = max(abs(a), abs(b), abs(c), abs(d))
    if abs(b - c) > COV_SYMMETRY_TOL * scale:
        return f"not symmetric ({b:.3g} vs {c:.3g})"
    if scale > 0:
        a, b, c, d = a / scale, b / scale, c / scale, d / scale
    off = 0.5 * (b + c)
    det = a * d - off * off
    if a < 0 or d < 0 or det < -1e-12:
        return f"not positive semi-definite (diagonal {a * scale:.3g}, {d * scale:.3g})"
    return None
