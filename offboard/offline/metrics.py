"""Performance indices as the paper's Table 2 defines them, vectorised over a batch of runs.

- ``RMS(sum_i v~_i,a)``: the root mean square over a time window of the *sum over followers* of
  the velocity-error component on axis ``a`` (v~_i = v_i - v0), one number per axis;
- ``RMS(sum_(i,j) |g_ij - g*_ij|)``: RMS over the window of the total bearing error;
- ``Max(CT(.))``: convergence time, "the duration needed for the error to diminish to a value below
  0.01", read as the earliest time in the window after which |error| stays below 0.01 until the
  window's end; for the velocity errors it is taken per follower and axis, and the maximum over
  followers is reported (the table's "Max"). The window's start if the error is already below the
  threshold throughout; ``inf`` if it is not below at the window's end (never converged).
Beyond the paper: minimum distance between any two agents, and peak |u_i| (Euclidean norm).
Windows are half-open ``[a, b)`` unless ``closed=True`` (the paper's last window is [10, 20]).
"""

from __future__ import annotations

import numpy as np

from offboard.core.metrics import THRESHOLD, convergence_time, rms, window_mask



from .simulator import SimResult


def window_metrics(res: SimResult, a: float, b: float, closed: bool = False,
                   threshold: float = THRESHOLD) -> dict[str, np.ndarray]:
    """Table 2's indices over [a, b) (or [a, b]); every value has shape (B,) or (B, d)."""
    m = window_mask(res.t, a, b, closed)
    if m.sum() < 2:
        raise ValueError(f"window [{a}, {b}] holds fewer than 2 samples of a run of {res.t[-1]:.3g} s")
    ve = res.velocity_error                                       # (T, B, nf, d)
    ct_v = convergence_time(res.t, ve, m, threshold)              # (B, nf, d)
    return {
        "rms_velocity_error": rms(ve.sum(axis=2), m),             # (B, d)
        "rms_bearing_error": rms(res.bearing_error, m),           # (B,)
        "ct_velocity_error": ct_v.max(axis=1),                    # (B, d): max over followers
        "ct_bearing_error": convergence_time(res.t, res.bearing_error, m, threshold),  # (B,)
    }


def run_metrics(res: SimResult, windows, threshold: float = THRESHOLD) -> dict:
    """All indices of a batch: per window (the last window is closed) plus whole-run ones."""
    out = {"windows": []}
    for k, (a, b) in enumerate(windows):
        w = window_metrics(res, a, b, closed=k == len(windows) - 1, threshold=threshold)
        out["windows"].append({"window": [float(a), float(b)], **w})
    out["final_bearing_error"] = res.bearing_error[-1]
    out["final_velocity_error"] = np.linalg.norm(res.velocity_error[-1], axis=-1).max(axis=-1)
    out["max_bearing_error"] = np.nanmax(np.where(np.isfinite(res.bearing_error), res.bearing_error, np.inf), axis=0)
    out["min_distance"] = res.min_distance
    out["peak_u"] = res.peak_u
    return out

