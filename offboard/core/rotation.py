"""Frames and rotations: quaternions (w, x, y, z) rotating body FRD into local NED, a short
attitude history, and the one ENU <-> NED conversion.

Convention (MAVLink ATTITUDE_QUATERNION, PX4): ``q`` maps a body-frame vector to NED,
``v_ned = R(q) v_frd``; Euler angles are aerospace ZYX (yaw about NED z, then pitch, then roll).
All functions broadcast over leading axes: quaternions ``(..., 4)``, vectors ``(..., 3)``. Pure numpy.
"""

from __future__ import annotations

import numpy as np

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # its own inverse


def enu_to_ned(v) -> np.ndarray:
    """ENU vectors (..., 3) -> NED (north = y, east = x, down = -z); exact (a swap and a sign)."""
    v = np.asarray(v, dtype=float)
    return v[..., [1, 0, 2]] * np.array([1.0, 1.0, -1.0])


ned_to_enu = enu_to_ned  # the same swap both ways


def normalize(q) -> np.ndarray:
    """Unit quaternion(s); a zero or non-finite quaternion raises ValueError."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(norm < 1e-9):
        raise ValueError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    return q / norm


def multiply(a, b) -> np.ndarray:
    """Hamilton product a * b (apply b first, then a)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def conjugate(q) -> np.ndarray:
    q = np.asarray(q, float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def to_dcm(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) body -> NED of unit quaternions (..., 4)."""
    w, x, y, z = np.moveaxis(np.asarray(q, float), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def rotate(q, v) -> np.ndarray:
    """Body FRD -> NED: R(q) v for (..., 4) and (..., 3)."""
    return np.einsum("...ij,...j->...i", to_dcm(q), np.asarray(v, float))


def rotate_inverse(q, v) -> np.ndarray:
    """NED -> body FRD: R(q)^T v."""
    return np.einsum("...ji,...j->...i", to_dcm(q), np.asarray(v, float))


def from_euler(roll, pitch, yaw) -> np.ndarray:
    """Quaternion of aerospace ZYX Euler angles (rad), as in MAVLink ATTITUDE."""
    cr, sr = np.cos(np.asarray(roll, float) / 2), np.sin(np.asarray(roll, float) / 2)
    cp, sp = np.cos(np.asarray(pitch, float) / 2), np.sin(np.asarray(pitch, float) / 2)
    cy, sy = np.cos(np.asarray(yaw, float) / 2), np.sin(np.asarray(yaw, float) / 2)
    return np.stack([cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy], axis=-1)


def to_euler(q) -> np.ndarray:
    """(..., 3) roll, pitch, yaw (rad) of unit quaternions."""
    w, x, y, z = np.moveaxis(np.asarray(q, float), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def from_yaw(yaw) -> np.ndarray:
    return from_euler(0.0, 0.0, yaw)


def slerp(q0, q1, s) -> np.ndarray:
    """Spherical interpolation from q0 (s = 0) to q1 (s = 1) along the shorter arc."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    s = np.asarray(s, float)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # q and -q are the same rotation
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-6  # nearly equal: linear interpolation is exact enough and avoids 0/0
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1 - s, np.sin((1 - s) * theta) / safe)
    w1 = np.where(near, s, np.sin(s * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


class AttitudeHistory:
    """Ring buffer of the last ``maxlen`` attitude samples (t UNIX seconds, q body->NED).

    ``at(t)`` interpolates (slerp) between the two samples around ``t``; within ``tolerance_s``
    before the first or after the last sample it holds that sample; further out it returns None
    (no attitude known for that instant). Samples must arrive in time order: an older or
    non-finite sample is refused (``add`` returns False, ``rejected`` counts it).
    """

    def __init__(self, maxlen: int = 256, tolerance_s: float = 0.1):
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        if not tolerance_s >= 0:
            raise ValueError(f"tolerance_s must be >= 0, got {tolerance_s}")
        self.maxlen = int(maxlen)
        self.tolerance_s = float(tolerance_s)
        self._t = np.zeros(self.maxlen)
        self._q = np.zeros((self.maxlen, 4))
        self._head = 0  # next slot to write
        self._count = 0
        self.rejected = 0

    def __len__(self) -> int:
        return self._count

    def add(self, t: float, q) -> bool:
        q = np.asarray(q, dtype=float)
        norm = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
        if not (np.isfinite(t) and np.all(np.isfinite(q)) and norm > 1e-9):
            self.rejected += 1
            return False
        if self._count and t < self._t[(self._head - 1) % self.maxlen]:
            self.rejected += 1
            return False
        self._t[self._head] = t
        self._q[self._head] = q / norm
        self._head = (self._head + 1) % self.maxlen
        self._count = min(self._count + 1, self.maxlen)
        return True

    def _ordered(self) -> tuple[np.ndarray, np.ndarray]:
        idx = (self._head - self._count + np.arange(self._count)) % self.maxlen
        return self._t[idx], self._q[idx]

    @property
    def span(self) -> tuple[float, float] | None:
        if not self._count:
            return None
        t, _ = self._ordered()
        return float(t[0]), float(t[-1])

    def latest(self) -> tuple[float, np.ndarray] | None:
        if not self._count:
            return None
        k = (self._head - 1) % self.maxlen
        return float(self._t[k]), self._q[k].copy()

    def at_many(self, ts) -> tuple[np.ndarray, np.ndarray]:
        """Attitudes (k, 4) at times (k,) and a (k,) bool mask of which are known."""
        ts = np.asarray(ts, dtype=float).reshape(-1)
        out = np.tile(IDENTITY, (ts.size, 1))
        if not self._count:
            return out, np.zeros(ts.size, bool)
        t, q = self._ordered()
        ok = np.isfinite(ts) & (ts >= t[0] - self.tolerance_s) & (ts <= t[-1] + self.tolerance_s)
        tc = np.clip(np.where(ok, ts, t[0]), t[0], t[-1])
        hi = np.clip(np.searchsorted(t, tc, side="left"), 0, t.size - 1)
        lo = np.maximum(hi - 1, 0)
        dt = t[hi] - t[lo]
        s = np.where(dt > 0, (tc - t[lo]) / np.where(dt > 0, dt, 1.0), 0.0)
        s = np.where(hi == lo, 0.0, s)
        out[ok] = slerp(q[lo[ok]], q[hi[ok]], s[ok])
        return out, ok

    def at(self, t: float) -> np.ndarray | None:
        q, ok = self.at_many([t])
        return q[0] if ok[0] else None
