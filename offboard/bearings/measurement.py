"""The bearing measurement type that every bearing source produces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FRAMES = ("frd", "ned")  # body FRD (camera rigidly on the body) or local NED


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
        v = np.asarray(self.vector, dtype=float)
        if self.frame not in FRAMES:
            return f"frame {self.frame!r} is not one of {FRAMES}"
        if v.shape != (3,):
            return f"vector must have 3 components, got shape {v.shape}"
        if not np.all(np.isfinite(v)):
            return "vector is not finite"
        norm = float(np.linalg.norm(v))
        if norm < 1e-9:
            return "vector is zero"
        if abs(norm - 1.0) > tol:
            return f"vector is not unit (norm {norm:.4g})"
        if not np.isfinite(self.timestamp):
            return "timestamp is not finite"
        if self.sigma is not None and not (np.isfinite(self.sigma) and self.sigma >= 0):
            return f"sigma must be a finite number >= 0, got {self.sigma}"
        if self.covariance is not None:
            c = np.asarray(self.covariance, dtype=float)
            if c.shape != (2, 2) or not np.all(np.isfinite(c)):
                return "covariance must be a finite 2x2 matrix"
        if self.observer == self.neighbour:
            return "observer and neighbour are the same vehicle"
        return None
