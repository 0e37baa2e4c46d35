"""Simulated bearing camera: each vehicle's bearings to its formation neighbours, from TRUE
positions and attitudes, as bearing wire datagrams (offboard.core.bearing_wire).

The geometry, noise, field of view, range and dropout are the shared camera model
(offboard.core.camera_model, also used by the SITL virtual camera); this module adds the
simulator's clock: frames are captured at ``rate_hz`` and released ``latency_s`` after exposure.
No sockets.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from offboard.core.camera_model import CameraModel
from offboard.core.camera_model import CameraParams as ModelParams
from offboard.core.bearing_wire import encode
from offboard.formation import Formation


@dataclass(frozen=True)
class CameraParams(ModelParams):
    """The shared camera model's parameters (offboard.core.camera_model) plus the
    simulator's own: ``enabled`` and ``send_empty`` (send a frame with no bearings when none
    survived). The simulator's default latency is 30 ms."""

    latency_s: float = 0.03
    enabled: bool = True
    send_empty: bool = True

    def __post_init__(self) -> None:
        try:
            super().__post_init__()
        except ValueError as exc:  # name the simulator's parameter set
            raise ValueError(str(exc).replace("camera.", "CameraParams.", 1)) from None


class Camera:
    """Bearings for every vehicle of ``formation`` (vehicle k = agent ``formation.ids[k]``).

    ``capture(t_wall, pos_true, q_true, stamp_offset)``: takes a frame for every vehicle if a frame
    is due (rate-gated: call it as often as you like); ``t_wall`` is UNIX seconds (the exposure
    time, on the simulator's schedule); the frames are stamped ``t_wall + stamp_offset`` (the
    system clock's step: a camera stamps with the host's clock, stepped or not).
    ``due(t_wall)`` -> [(k, datagram)] frames whose latency has passed, oldest first.
    """

    def __init__(self, formation: Formation, params: CameraParams | None = None,
                 rng: np.random.Generator | None = None):
        self.params = params or CameraParams()
        self.rng = rng or np.random.default_rng()
        self.ids = tuple(formation.ids)
        self.n = len(self.ids)
        self._model = CameraModel(formation, self.params, self.rng)
        self.edges = self._model.edges  # (2m, 2) observer, neighbour index; grouped by observer
        self._starts = np.searchsorted(self.edges[:, 0], np.arange(self.n + 1))
        self._nb_ids = np.array(self.ids)[self.edges[:, 1]]
        self._next_t: float | None = None
        self._heap: list[tuple[float, int, int, bytes]] = []
        self._seq = 0
        self.frames_captured = 0

    def measure(self, pos_true: np.ndarray, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bearings (2m, 3) in the configured frame, noisy, and a keep mask (2m,) after FOV, range
        and dropout, for the sorted directed edges ``self.edges`` (the shared camera model)."""
        eb = self._model.measure_edges(pos_true, q_true)
        return np.where(eb.seen[:, None], eb.vectors, np.array([1.0, 0.0, 0.0])), eb.seen

    def capture(self, t_wall: float, pos_true: np.ndarray, q_true: np.ndarray, stamp_offset: float = 0.0) -> None:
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
            data = encode(self.ids[k], t_wall + stamp_offset, P.frame, self._nb_ids[a:b][sel], g[a:b][sel], sigma)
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
