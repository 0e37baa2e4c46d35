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

from .simulator import SimResult

THRESHOLD = 0.01


def window_mask(t: np.ndarray, a: float, b: float, closed: bool = False) -> np.ndarray:
    eps = 1e-9
    return (t >= a - eps) & ((t <= b + eps) if closed else (t < b - eps))


def rms(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """RMS over the time axis 0 restricted to ``mask``: (T, ...) -> (...)."""
    x = x[mask]
    return np.sqrt(np.mean(x ** 2, axis=0))


def convergence_time(t: np.ndarray, err: np.ndarray, mask: np.ndarray, threshold: float = THRESHOLD) -> np.ndarray:
    """Earliest time in the window after which |err| < threshold until the window's end.

    err (T, ...) -> (...); NaN counts as above the threshold.
    """
    tw = t[mask]
    above = ~(np.abs(err[mask]) < threshold)                      # (Tw, ...)
    any_above = above.any(axis=0)
    last = above.shape[0] - 1 - np.argmax(above[::-1], axis=0)    # last violating sample
    after = np.minimum(last + 1, tw.size - 1)
    ct = np.where(any_above, tw[after], tw[0])
    return np.where(any_above & (last == tw.size - 1), np.inf, ct)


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


def to_jsonable(x):
    """numpy -> lists/floats; inf/NaN -> None (JSON has neither)."""
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def squeeze_run(metrics: dict, k: int = 0) -> dict:
    """The metrics of run ``k`` of a batch."""
    if isinstance(metrics, dict):
        return {key: squeeze_run(v, k) for key, v in metrics.items()}
    if isinstance(metrics, list):
        return [squeeze_run(v, k) for v in metrics]
    if isinstance(metrics, np.ndarray) and metrics.ndim >= 1:
        return metrics[k]
    return metrics
