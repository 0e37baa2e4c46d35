"""Array metrics over time series, the building blocks of the paper's Table 2 (offboard/offline/metrics.py
applies them to a simulation result) and of the daemon's and demo's summaries. Pure numpy.

- ``rms(x, mask)``: root mean square over the time axis within a window;
- ``convergence_time``: "the duration needed for the error to diminish to a value below 0.01", read
  as the earliest time in the window after which |error| stays below the threshold until the
  window's end; the window's start if the error is already below the threshold throughout; ``inf``
  if it is not below at the window's end (never converged).
Windows are half-open ``[a, b)`` unless ``closed=True`` (the paper's last window is [10, 20]).
"""

from __future__ import annotations

import numpy as np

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
