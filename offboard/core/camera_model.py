"""The synthetic camera: true geometry -> noisy, limited bearings. Pure numpy: no I/O, no clock.

Every synthetic camera (the SITL virtual camera, the simulator's camera) calls this model, so
noise, field of view, range and dropout mean the same everywhere. The caller owns time: it calls
``measure`` every ``params.period_s`` seconds, stamps the frames with the exposure time and
delivers them ``params.latency_s`` later.

Noise: isotropic on the tangent plane of the true bearing g. A tangent vector w ~ N(0, s^2 I_2)
(s = ``noise_deg`` in rad, per tangent axis) is applied with the exponential map on the sphere,
``g' = cos|w| g + sin|w| w/|w|``, so the angular error is exactly |w| (Rayleigh, RMS s*sqrt(2)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offboard import formation as fm

from . import rotation as att
from .bearing_wire import encode
from .measurement import FRAMES, BearingMeasurement


@dataclass(frozen=True)
class CameraParams:
    """``noise_deg``: per-axis tangent-plane standard deviation (deg); ``fov_half_angle_deg``:
    half-angle of the view cone about body +x (None: sees all around); ``range_m``: max distance
    (None: unlimited); ``dropout``: probability that a visible bearing is missing from a frame;
    ``frame``: "frd" (body, needs attitude) or "ned"; ``rate_hz``: frames per second;
    ``latency_s``: exposure-to-delivery delay applied by the caller."""

    noise_deg: float = 0.5
    fov_half_angle_deg: float | None = None
    range_m: float | None = None
    dropout: float = 0.0
    frame: str = "frd"
    rate_hz: float = 30.0
    latency_s: float = 0.0

    def __post_init__(self) -> None:
        def bad(field: str, what: str, value) -> None:
            raise ValueError(f"camera.{field}: {what}, got {value!r}")

        if not (np.isfinite(self.noise_deg) and self.noise_deg >= 0):
            bad("noise_deg", "must be a finite number >= 0", self.noise_deg)
        if self.fov_half_angle_deg is not None and not (0 < self.fov_half_angle_deg <= 180):
            bad("fov_half_angle_deg", "must be in (0, 180] or None", self.fov_half_angle_deg)
        if self.range_m is not None and not (self.range_m > 0):
            bad("range_m", "must be > 0 or None", self.range_m)
        if not (0.0 <= self.dropout <= 1.0):
            bad("dropout", "must be in [0, 1]", self.dropout)
        if self.frame not in FRAMES:
            bad("frame", f"must be one of {FRAMES}", self.frame)
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            bad("rate_hz", "must be > 0", self.rate_hz)
        if not (np.isfinite(self.latency_s) and self.latency_s >= 0):
            bad("latency_s", "must be >= 0", self.latency_s)

    @property
    def sigma_rad(self) -> float:
        return float(np.radians(self.noise_deg))

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def needs_attitude(self) -> bool:
        return self.frame == "frd" or self.fov_half_angle_deg is not None


@dataclass(frozen=True)
class CameraFrame:
    """What one observer's camera saw: neighbour agent ids (k,), unit vectors (k, 3) in
    ``frame``, and the per-axis tangent-plane sigma (rad) of every bearing."""

    observer: int
    ids: np.ndarray
    vectors: np.ndarray
    sigma: float
    frame: str

    def encode(self, t: float) -> bytes:
        """The wire datagram of this frame exposed at UNIX time ``t``."""
        return encode(self.observer, t, self.frame, self.ids, self.vectors, self.sigma)

    def measurements(self, t: float) -> list[BearingMeasurement]:
        return [BearingMeasurement(self.observer, int(a), v, self.frame, t, self.sigma)
                for a, v in zip(self.ids.tolist(), self.vectors)]


@dataclass(frozen=True)
class EdgeBearings:
    """All directed edges at once, sorted by observer then target index (the order of
    ``sim_bridge.camera.Camera.edges``): ``edges`` (E, 2) indices (observer, target), ``vectors``
    (E, 3) noisy unit bearings in ``frame`` (zeros where not ``seen``), ``seen`` (E,) bool,
    ``dist`` (E,) true distances (m)."""

    edges: np.ndarray
    vectors: np.ndarray
    seen: np.ndarray
    dist: np.ndarray
    frame: str


def tangent_basis(u) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangent basis (e1, e2) at unit vectors u (..., 3): e1 = z x u / |z x u|
    (the direction of increasing azimuth), e2 = u x e1 (towards +z: down in NED/FRD); where u is
    (anti)parallel to z, e1 = y. The covariance convention of docs/bearings.md."""
    u = np.asarray(u, float)
    z = np.broadcast_to([0.0, 0.0, 1.0], u.shape)
    e1 = np.cross(z, u)
    n = np.linalg.norm(e1, axis=-1, keepdims=True)
    e1 = np.where(n > 1e-9, e1 / np.where(n > 1e-9, n, 1.0), np.broadcast_to([0.0, 1.0, 0.0], u.shape))
    return e1, np.cross(u, e1)


def perturb(g: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Isotropic tangent-plane noise on unit vectors g (..., 3) via the exponential map."""
    if sigma <= 0:
        return g.copy()
    w = fm.project(g, rng.normal(0.0, sigma, g.shape))  # P_g of isotropic 3D noise: 2D isotropic
    ang = np.linalg.norm(w, axis=-1, keepdims=True)
    axis = w / np.where(ang > 0, ang, 1.0)
    out = np.cos(ang) * g + np.sin(ang) * axis
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


class CameraModel:
    """Synthetic bearings for every directed edge of ``formation`` (its ids and edges only)."""

    def __init__(self, formation: fm.Formation, params: CameraParams | None = None,
                 rng: np.random.Generator | int | None = None):
        self.formation = formation
        self.params = params or CameraParams()
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.edges, _ = formation.directed()
        order = np.lexsort((self.edges[:, 1], self.edges[:, 0]))  # by observer, then neighbour
        self.edges = self.edges[order]
        self._ids = np.asarray(formation.ids, dtype=int)
        self._cos_fov = (None if self.params.fov_half_angle_deg is None
                         else float(np.cos(np.radians(self.params.fov_half_angle_deg))))

    def measure_edges(self, positions_ned, q_body_to_ned=None, present=None) -> EdgeBearings:
        """Vectorised over all directed edges.

        ``positions_ned`` (n, 3) in formation id order; ``q_body_to_ned`` (n, 4) wxyz, required
        when the frame is "frd" or a FOV is set; ``present`` (n,) bool: agents that exist right
        now (absent agents neither see nor are seen).
        """
        p = np.asarray(positions_ned, dtype=float)
        n = self.formation.n
        if p.shape != (n, 3):
            raise ValueError(f"positions_ned must have shape ({n}, 3), got {p.shape}")
        pr = np.ones(n, bool) if present is None else np.asarray(present, bool).reshape(n)
        i, j = self.edges[:, 0], self.edges[:, 1]
        g, dist = fm.bearings(p, self.edges)
        seen = pr[i] & pr[j] & np.isfinite(dist) & (dist > 1e-6)
        if self.params.range_m is not None:
            seen &= dist <= self.params.range_m
        g = np.where(seen[:, None], g, [1.0, 0.0, 0.0])  # keep NaN out of the arithmetic
        g = perturb(g, self.params.sigma_rad, self.rng)
        if self.params.needs_attitude:
            if q_body_to_ned is None:
                raise ValueError("q_body_to_ned is required for frame 'frd' or a field of view")
            q = np.asarray(q_body_to_ned, dtype=float)
            if q.shape != (n, 4):
                raise ValueError(f"q_body_to_ned must have shape ({n}, 4), got {q.shape}")
            qn = np.linalg.norm(q, axis=-1)
            q_ok = np.isfinite(qn) & (qn > 1e-9)
            seen &= q_ok[i]
            q = np.where(q_ok[:, None], q, att.IDENTITY) / np.where(q_ok, qn, 1.0)[:, None]
            g_body = att.rotate_inverse(q[i], g)
            if self._cos_fov is not None:
                seen &= g_body[:, 0] >= self._cos_fov
            if self.params.frame == "frd":
                g = g_body
        if self.params.dropout > 0:
            seen &= self.rng.random(seen.shape) >= self.params.dropout
        vectors = np.where(seen[:, None], g, 0.0)
        return EdgeBearings(self.edges, vectors, seen, dist, self.params.frame)

    def measure(self, positions_ned, q_body_to_ned=None, present=None) -> list[CameraFrame]:
        """One CameraFrame per present observer (formation id order), possibly with no bearings."""
        eb = self.measure_edges(positions_ned, q_body_to_ned, present)
        n = self.formation.n
        pr = np.ones(n, bool) if present is None else np.asarray(present, bool).reshape(n)
        if self.params.needs_attitude and q_body_to_ned is not None:
            qn = np.linalg.norm(np.asarray(q_body_to_ned, float), axis=-1)
            pr = pr & np.isfinite(qn) & (qn > 1e-9)
        keep = eb.seen
        obs, tgt, vec = self.edges[keep, 0], self.edges[keep, 1], eb.vectors[keep]
        bounds = np.searchsorted(obs, np.arange(n + 1))  # edges are sorted by observer
        sigma = self.params.sigma_rad
        return [CameraFrame(int(self._ids[k]), self._ids[tgt[bounds[k]:bounds[k + 1]]],
                            vec[bounds[k]:bounds[k + 1]], sigma, self.params.frame)
                for k in np.flatnonzero(pr)]
