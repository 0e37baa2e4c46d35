"""Frames and rotations: quaternions (w, x, y, z) rotating body FRD into local NED, a short
attitude history, and the one ENU <-> NED conversion.

Convention (MAVLink ATTITUDE_QUATERNION, PX4): ``q`` maps a body-frame vector to NED,
``v_ned = R(q) v_frd``; Euler angles are aerospace ZYX (yaw about NED z, then pitch, then roll).
All functions broadcast over leading axes: quaternions ``(..., 4)``, vectors ``(..., 3)``. Pure numpy.
"""

from __future__ import annotations

import math
from bisect import bisect_left

import numpy as np

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_IDENTITY = (1.0, 0.0, 0.0, 0.0)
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


def attitude_of(name: str, msg, min_norm: float = 0.5) -> np.ndarray | None:
    """The unit quaternion (4,) body -> NED that a MAVLink ``ATTITUDE_QUATERNION`` (q1..q4) or
    ``ATTITUDE`` (roll, pitch, yaw rad) message ``msg`` carries; None for any other ``name`` and
    for an unusable attitude (a non-finite component, or norm <= ``min_norm``). The one decode of
    both messages; duck-typed (any object with those fields), no pymavlink here."""
    if name == "ATTITUDE_QUATERNION":
        q = [float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4)]
    elif name == "ATTITUDE":
        q = from_euler(msg.roll, msg.pitch, msg.yaw).tolist()
    else:
        return None
    norm = math.sqrt(sum(x * x for x in q))
    if not (math.isfinite(norm) and norm > min_norm):  # NaN/inf in any component makes norm non-finite
        return None
    return np.array(q) / norm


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
        # each sample is written twice, at k and k + maxlen: the samples in time order are then
        # always one slice, [head - count + maxlen, head + maxlen), with no copy
        self._t = np.zeros(2 * self.maxlen)
        self._q = np.zeros((2 * self.maxlen, 4))
        self._head = 0  # next slot to write
        self._count = 0
        self._last_t = -math.inf
        self.rejected = 0

    def __len__(self) -> int:
        return self._count

    def add(self, t: float, q) -> bool:
        q = np.asarray(q, dtype=float)
        if q.shape == (4,):
            w, x, y, z = q.tolist()
            norm = math.sqrt(w * w + x * x + y * y + z * z)
        else:
            norm = 0.0
        if not (math.isfinite(t) and norm > 1e-9 and math.isfinite(norm)) or t < self._last_t:
            self.rejected += 1
            return False
        k, m = self._head, self.maxlen
        self._t[k] = self._t[k + m] = self._last_t = float(t)
        self._q[k] = self._q[k + m] = (w / norm, x / norm, y / norm, z / norm)
        self._head = (k + 1) % m
        self._count = min(self._count + 1, m)
        return True

    def _ordered(self) -> tuple[np.ndarray, np.ndarray]:
        a = self._head - self._count + self.maxlen
        return self._t[a:a + self._count], self._q[a:a + self._count]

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
        """Attitudes (k, 4) at times (k,) and a (k,) bool mask of which are known.

        Each time in plain floats (bisection, slerp): ``ts`` are one camera frame's few stamps,
        where numpy's per-call overhead was the whole cost."""
        ts = np.asarray(ts, dtype=float).reshape(-1).tolist()
        if not self._count:
            return np.tile(IDENTITY, (len(ts), 1)), np.zeros(len(ts), bool)
        t, q = self._ordered()
        n, t0, t1, tol = t.size, float(t[0]), float(t[-1]), self.tolerance_s
        rows, ok = [], []
        for x in ts:
            if not (t0 - tol <= x <= t1 + tol):  # also NaN
                rows.append(_IDENTITY)
                ok.append(False)
                continue
            tc = min(max(x, t0), t1)
            hi = min(bisect_left(t, tc), n - 1)
            lo = max(hi - 1, 0)
            tl = float(t[lo])
            dt = float(t[hi]) - tl
            rows.append(_slerp1(q[lo].tolist(), q[hi].tolist(), (tc - tl) / dt if dt > 0 else 0.0))
            ok.append(True)
        return np.array(rows, float).reshape(-1, 4), np.array(ok, bool)

    def at(self, t: float) -> np.ndarray | None:
        q, ok = self.at_many([t])
        return q[0] if ok[0] else None


def _slerp1(q0: list, q1: list, s: float) -> tuple:
    """``slerp`` of two unit quaternions (plain floats, the same formula)."""
    dot = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3]
    if dot < 0:  # q and -q are the same rotation
        q1, dot = [-c for c in q1], -dot
    theta = math.acos(min(max(dot, -1.0), 1.0))
    sin_t = math.sin(theta)
    if sin_t < 1e-6:  # nearly equal: linear interpolation is exact enough and avoids 0/0
        w0, w1 = 1 - s, s
    else:
        w0, w1 = math.sin((1 - s) * theta) / sin_t, math.sin(s * theta) / sin_t
    o = [w0 * a + w1 * b for a, b in zip(q0, q1)]
    norm = math.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2] + o[3] * o[3])
    return o[0] / norm, o[1] / norm, o[2] / norm, o[3] / norm
