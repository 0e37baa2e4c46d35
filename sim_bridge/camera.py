"""Simulated bearing camera: each vehicle's bearings to its formation neighbours, from TRUE
positions and attitudes, as bearing wire datagrams (offboard.bearings.wire).

Per frame and directed edge (i -> j): the NED bearing from offboard.formation.bearings, rotated into
body FRD by the true attitude (or left in NED), perturbed by isotropic tangent-plane noise
(exponential map of a N(0, sigma^2 I_2) tangent vector), then dropped if outside the field of view
(half-angle about body x), beyond the range limit, or by random dropout. Frames are captured at
``rate_hz`` and released ``latency_s`` after exposure. Pure numpy + JSON encoding, no sockets.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from offboard.bearings.wire import encode
from offboard.formation import Formation, bearings
from sim_bridge.physics import quaternion_to_rotation


@dataclass(frozen=True)
class CameraParams:
    """``fov_half_angle_deg`` None = no field-of-view limit; ``range_m`` None = unlimited."""

    enabled: bool = True
    rate_hz: float = 30.0
    noise_deg: float = 0.5            # tangent-plane std per axis
    fov_half_angle_deg: float | None = None
    range_m: float | None = None
    dropout: float = 0.0              # probability that one bearing is missing from a frame
    latency_s: float = 0.03
    frame: str = "frd"                # "frd" (body) or "ned"
    send_empty: bool = True           # send a frame with no bearings when none survived

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"CameraParams.rate_hz: must be > 0, got {self.rate_hz}")
        for name in ("noise_deg", "latency_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"CameraParams.{name}: must be a finite number >= 0, got {v}")
        if self.fov_half_angle_deg is not None and not 0 < self.fov_half_angle_deg <= 180:
            raise ValueError(f"CameraParams.fov_half_angle_deg: must be in (0, 180] or none, got {self.fov_half_angle_deg}")
        if self.range_m is not None and not self.range_m > 0:
            raise ValueError(f"CameraParams.range_m: must be > 0 or none, got {self.range_m}")
        if not 0 <= self.dropout <= 1:
            raise ValueError(f"CameraParams.dropout: must be in [0, 1], got {self.dropout}")
        if self.frame not in ("frd", "ned"):
            raise ValueError(f"CameraParams.frame: must be 'frd' or 'ned', got {self.frame!r}")

    @property
    def sigma_rad(self) -> float:
        return math.radians(self.noise_deg)


def perturb(g: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Unit vectors (k, 3) rotated by isotropic tangent-plane noise of std ``sigma`` rad per axis:
    g' = cos|w| g + sin|w| w/|w| with w ~ N(0, sigma^2 (I - g g^T))."""
    if sigma <= 0 or len(g) == 0:
        return g.copy()
    w = sigma * rng.standard_normal(g.shape)
    w -= g * np.sum(w * g, axis=1, keepdims=True)
    a = np.linalg.norm(w, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = np.where(a > 1e-15, w / a, 0.0)
    out = np.cos(a) * g + np.sin(a) * direction
    return out / np.linalg.norm(out, axis=1, keepdims=True)


class Camera:
    """Bearings for every vehicle of ``formation`` (vehicle k = agent ``formation.ids[k]``).

    ``capture(t_wall, pos_true, q_true)``: takes a frame for every vehicle if a frame is due
    (rate-gated: call it as often as you like); ``t_wall`` is UNIX seconds (the exposure time).
    ``due(t_wall)`` -> [(k, datagram)] frames whose latency has passed, oldest first.
    """

    def __init__(self, formation: Formation, params: CameraParams | None = None,
                 rng: np.random.Generator | None = None):
        self.params = params or CameraParams()
        self.rng = rng or np.random.default_rng()
        self.ids = tuple(formation.ids)
        self.n = len(self.ids)
        self.edges, _ = formation.directed()  # (2m, 2): observer index, neighbour index
        self.edges = np.asarray(self.edges, dtype=int)
        order = np.lexsort((self.edges[:, 1], self.edges[:, 0]))  # group by observer
        self.edges = self.edges[order]
        self._starts = np.searchsorted(self.edges[:, 0], np.arange(self.n + 1))
        self._nb_ids = np.array(self.ids)[self.edges[:, 1]]
        self._next_t: float | None = None
        self._heap: list[tuple[float, int, int, bytes]] = []
        self._seq = 0
        self.frames_captured = 0

    def measure(self, pos_true: np.ndarray, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bearings (2m, 3) in the configured frame, noisy, and a keep mask (2m,) after FOV, range
        and dropout, for the sorted directed edges ``self.edges``."""
        P = self.params
        g_ned, dist = bearings(np.asarray(pos_true, dtype=float), self.edges)
        R = quaternion_to_rotation(np.asarray(q_true, dtype=float))  # (n, 3, 3) body -> NED
        Ro = R[self.edges[:, 0]]
        g_frd = np.einsum("kji,kj->ki", Ro, g_ned)  # R^T g
        keep = np.isfinite(dist) & (dist > 1e-9)
        if P.fov_half_angle_deg is not None:
            keep &= g_frd[:, 0] >= math.cos(math.radians(P.fov_half_angle_deg)) - 1e-12
        if P.range_m is not None:
            keep &= dist <= P.range_m
        if P.dropout > 0:
            keep &= self.rng.random(len(keep)) >= P.dropout
        g = g_frd if P.frame == "frd" else g_ned
        g = np.where(keep[:, None], g, np.array([1.0, 0.0, 0.0]))  # placeholders stay finite
        return perturb(g, P.sigma_rad, self.rng), keep

    def capture(self, t_wall: float, pos_true: np.ndarray, q_true: np.ndarray) -> None:
        P = self.params
        if not P.enabled:
            return
        if self._next_t is None:
            self._next_t = t_wall
        if t_wall < self._next_t - 1e-6:  # UNIX seconds resolve ~0.2 us
            return
        period = 1.0 / P.rate_hz
        # next exposure on the rate grid; skip missed slots instead of bursting
        self._next_t += period * max(1, math.floor((t_wall - self._next_t) / period) + 1)
        g, keep = self.measure(pos_true, q_true)
        release = t_wall + P.latency_s
        sigma = P.sigma_rad
        for k in range(self.n):
            a, b = self._starts[k], self._starts[k + 1]
            sel = keep[a:b]
            if not sel.any() and not P.send_empty:
                continue
            data = encode(self.ids[k], t_wall, P.frame, self._nb_ids[a:b][sel], g[a:b][sel], sigma)
            heapq.heappush(self._heap, (release, self._seq, k, data))
            self._seq += 1
        self.frames_captured += 1

    def due(self, t_wall: float) -> list[tuple[int, bytes]]:
        out = []
        while self._heap and self._heap[0][0] <= t_wall + 1e-6:
            _, _, k, data = heapq.heappop(self._heap)
            out.append((k, data))
        return out

    @property
    def next_capture_t(self) -> float | None:
        """UNIX time of the next exposure (None before the first capture): skip computing the
        attitude for ``capture`` before it."""
        return self._next_t

    def pending(self) -> int:
        return len(self._heap)
