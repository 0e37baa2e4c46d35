"""Bearing formation geometry: pure numpy, no I/O.

Conventions (Zhao & Zelazo; the paper's Section 2):
- positions ``p`` have shape ``(..., n, d)``; leading axes batch over runs;
- an edge ``k = (i, j)`` is stored once, as indices into ``Formation.ids``;
  ``e_k = p_j - p_i`` and ``g_k = e_k / |e_k|`` (the bearing *from i to j*);
- desired bearings ``g_star`` have shape ``(m, d)``; ``g*_ji = -g*_ij``.

Everything in SI units, in the frame the formation states (``ned`` or ``enu``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from .configfile import ConfigError
from .core.rotation import ENU_TO_NED  # the one ENU <-> NED

FRAMES = ("ned", "enu")


class FormationError(ConfigError):
    """A formation that cannot be used; the message names what and where (one error type: a ConfigError)."""


@dataclass(frozen=True)
class UniquenessReport:
    unique: bool
    lambda_min: float  # smallest eigenvalue of B_ff (B_ff is symmetric PSD)
    condition_number: float  # lambda_max / lambda_min of B_ff (inf if singular)
    underconstrained: tuple[int, ...] = ()  # follower ids that move in B_ff's null space


@dataclass(frozen=True)
class Formation:
    """A bearing-defined leader-follower formation.

    ``edges`` (m, 2) int: indices into ``ids``; ``bearings`` (m, d): g*_ij, unit.
    ``leader_positions`` (n_l, d) in the order of ``leaders``, or None.
    ``nominal_positions`` (n, d) in the order of ``ids``, or None.
    """

    name: str
    ids: tuple[int, ...]
    leaders: tuple[int, ...]
    edges: np.ndarray
    bearings: np.ndarray
    frame: str
    leader_positions: np.ndarray | None = None
    nominal_positions: np.ndarray | None = None
    source: str = "<memory>"
    _index: dict = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_index", {a: k for k, a in enumerate(self.ids)})

    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def m(self) -> int:
        return int(self.edges.shape[0])

    @property
    def dim(self) -> int:
        return int(self.bearings.shape[1])

    def index(self, agent_id: int) -> int:
        try:
            return self._index[agent_id]
        except KeyError:
            raise FormationError(f"{self.source}: unknown agent id {agent_id}") from None

    @property
    def leader_idx(self) -> np.ndarray:
        return np.array([self.index(a) for a in self.leaders], dtype=int)

    @property
    def follower_idx(self) -> np.ndarray:
        lead = set(self.leaders)
        return np.array([k for k, a in enumerate(self.ids) if a not in lead], dtype=int)

    @property
    def followers(self) -> tuple[int, ...]:
        return tuple(self.ids[k] for k in self.follower_idx)

    def is_leader(self, agent_id: int) -> bool:
        return agent_id in self.leaders

    def neighbours(self, agent_id: int) -> tuple[int, ...]:
        k = self.index(agent_id)
        out = [self.ids[j] for i, j in self.edges if i == k] + [self.ids[i] for i, j in self.edges if j == k]
        return tuple(sorted(out))

    def desired_bearing(self, i_id: int, j_id: int) -> np.ndarray:
        """g*_ij for the ids ``i_id -> j_id`` (either orientation of a stored edge)."""
        i, j = self.index(i_id), self.index(j_id)
        hit = np.flatnonzero((self.edges[:, 0] == i) & (self.edges[:, 1] == j))
        if hit.size:
            return self.bearings[hit[0]].copy()
        hit = np.flatnonzero((self.edges[:, 0] == j) & (self.edges[:, 1] == i))
        if hit.size:
            return -self.bearings[hit[0]]
        raise FormationError(f"{self.source}: no edge between agents {i_id} and {j_id}")

    def directed(self) -> tuple[np.ndarray, np.ndarray]:
        """Both orientations of every edge: (2m, 2) index pairs and their (2m, d) g*."""
        return (np.concatenate([self.edges, self.edges[:, ::-1]]),
                np.concatenate([self.bearings, -self.bearings]))

    def to_frame(self, frame: str) -> "Formation":
        """The same formation expressed in ``frame`` (3D only changes; 2D is frame-free)."""
        if frame not in FRAMES:
            raise FormationError(f"{self.source}: frame must be one of {FRAMES}, got {frame!r}")
        if frame == self.frame or self.dim != 3:
            return self
        conv = lambda a: None if a is None else a @ ENU_TO_NED.T  # the same involution both ways  # noqa: E731
        return Formation(self.name, self.ids, self.leaders, self.edges.copy(), conv(self.bearings),
                         frame, conv(self.leader_positions), conv(self.nominal_positions), self.source)

    def embed_3d(self, height: float = 0.0) -> "Formation":
        """A 2D formation as a horizontal 3D one (bearings gain a zero third component; stored
        positions sit at third coordinate ``height``, in this formation's frame). 3D: unchanged."""
        if self.dim == 3:
            return self
        pad = lambda a: None if a is None else np.column_stack([a, np.full(len(a), height)])  # noqa: E731
        g = np.column_stack([self.bearings, np.zeros(self.m)])
        return Formation(self.name, self.ids, self.leaders, self.edges.copy(), g, self.frame,
                         pad(self.leader_positions), pad(self.nominal_positions), self.source)

    def bearing_laplacian(self) -> np.ndarray:
        return bearing_laplacian(self.bearings, self.edges, self.n)

    def uniqueness(self) -> UniquenessReport:
        return uniqueness(self.bearings, self.edges, self.n, self.leader_idx, [self.ids[k] for k in range(self.n)])

    def target(self, leader_positions: np.ndarray | None = None) -> np.ndarray:
        """Target configuration (n, d) for the given (or stored) leader positions."""
        pl = self.leader_positions if leader_positions is None else np.asarray(leader_positions, float)
        if pl is None:
            raise FormationError(f"{self.source}: leader_positions: not given")
        return target_configuration(self.bearings, self.edges, self.n, self.leader_idx, pl)


# ---------------------------------------------------------------- vectorised geometry

def edge_vectors(p: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """e_k = p_j - p_i: (..., n, d), (m, 2) -> (..., m, d)."""
    return p[..., edges[:, 1], :] - p[..., edges[:, 0], :]


def bearings(p: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit bearings g_k (..., m, d) and distances |e_k| (..., m) of a configuration."""
    e = edge_vectors(np.asarray(p, float), edges)
    dist = np.linalg.norm(e, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        g = e / dist[..., None]
    return g, dist


def projections(g: np.ndarray) -> np.ndarray:
    """P_g = I - g g^T: (..., d) -> (..., d, d)."""
    d = g.shape[-1]
    return np.eye(d) - g[..., :, None] * g[..., None, :]


def project(g: np.ndarray, x: np.ndarray) -> np.ndarray:
    """P_g x without forming P: (..., d), (..., d) -> (..., d)."""
    return x - g * np.sum(g * x, axis=-1, keepdims=True)


def bearing_error(g: np.ndarray, g_star: np.ndarray) -> np.ndarray:
    """Total bearing error sum_k |g_k - g*_k|: (..., m, d) -> (...)."""
    return np.linalg.norm(g - g_star, axis=-1).sum(axis=-1)


def bearings_from_positions(positions: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Desired bearings (m, d) from nominal positions (n, d); coincident ends are an error."""
    g, dist = bearings(positions, edges)
    bad = np.flatnonzero(~(dist > 1e-9))
    if bad.size:
        i, j = edges[bad[0]]
        raise FormationError(f"edge {bad[0]} ({i}, {j}): its two agents share a position")
    return g


def bearing_laplacian(g_star: np.ndarray, edges: np.ndarray, n: int) -> np.ndarray:
    """Bearing Laplacian B (dn, dn): B_ij = -P_g*ij on edges, B_ii = sum_k P_g*ik."""
    d = g_star.shape[1]
    P = projections(g_star)  # (m, d, d)
    blocks = np.zeros((n, n, d, d))
    i, j = edges[:, 0], edges[:, 1]
    np.add.at(blocks, (i, j), -P)
    np.add.at(blocks, (j, i), -P)
    np.add.at(blocks, (i, i), P)
    np.add.at(blocks, (j, j), P)
    return blocks.transpose(0, 2, 1, 3).reshape(n * d, n * d)


def _dof(idx: np.ndarray, d: int) -> np.ndarray:
    return (np.asarray(idx)[:, None] * d + np.arange(d)).ravel()


def partition(B: np.ndarray, leader_idx, follower_idx, d: int):
    """(B_ll, B_lf, B_fl, B_ff) of a bearing Laplacian."""
    lo, fo = _dof(leader_idx, d), _dof(follower_idx, d)
    return B[np.ix_(lo, lo)], B[np.ix_(lo, fo)], B[np.ix_(fo, lo)], B[np.ix_(fo, fo)]


def rigidity_matrix(p: np.ndarray, edges: np.ndarray, *, scaled: bool = True) -> np.ndarray:
    """Bearing rigidity matrix R = diag(P_gk / |e_k|) (H kron I_d): (m d, n d).

    ``scaled=False`` gives the paper's bearing-only R_hat = diag(P_gk) (H kron I_d).
    H has +1 at the head j and -1 at the tail i of edge k, so that e = (H kron I) p.
    """
    n, d = p.shape[-2], p.shape[-1]
    m = edges.shape[0]
    g, dist = bearings(p, edges)
    P = projections(g)
    if scaled:
        P = P / dist[:, None, None]
    R = np.zeros((m, d, n, d))
    k = np.arange(m)
    R[k, :, edges[:, 1], :] = P
    R[k, :, edges[:, 0], :] = -P
    return R.reshape(m * d, n * d)


def uniqueness(g_star, edges, n, leader_idx, ids=None, tol: float = 1e-9) -> UniquenessReport:
    """Lemma 1: the target is unique iff B_ff is nonsingular (with >= 2 leaders)."""
    d = g_star.shape[1]
    leader_idx = np.asarray(leader_idx, dtype=int)
    follower_idx = np.setdiff1d(np.arange(n), leader_idx)
    if follower_idx.size == 0:
        return UniquenessReport(True, float("inf"), 1.0)
    B = bearing_laplacian(g_star, edges, n)
    Bff = partition(B, leader_idx, follower_idx, d)[3]
    w, V = np.linalg.eigh(Bff)
    lam_min, lam_max = float(w[0]), float(w[-1])
    unique = lam_min > tol * max(1.0, lam_max)
    cond = lam_max / lam_min if unique else float("inf")
    under: tuple[int, ...] = ()
    if not unique:
        null = V[:, w <= tol * max(1.0, lam_max)].reshape(follower_idx.size, d, -1)
        moving = np.linalg.norm(null, axis=(1, 2)) > 1e-6
        names = ids if ids is not None else list(range(n))
        under = tuple(names[k] for k in follower_idx[moving])
    return UniquenessReport(bool(unique), lam_min, cond, under)


def target_configuration(g_star, edges, n, leader_idx, leader_positions) -> np.ndarray:
    """p_f* = -B_ff^-1 B_fl p_l; returns the full (n, d) target configuration."""
    d = g_star.shape[1]
    leader_idx = np.asarray(leader_idx, dtype=int)
    follower_idx = np.setdiff1d(np.arange(n), leader_idx)
    pl = np.asarray(leader_positions, float).reshape(leader_idx.size, d)
    B = bearing_laplacian(g_star, edges, n)
    _, _, Bfl, Bff = partition(B, leader_idx, follower_idx, d)
    p = np.zeros((n, d))
    p[leader_idx] = pl
    if follower_idx.size:
        p[follower_idx] = np.linalg.solve(Bff, -Bfl @ pl.ravel()).reshape(-1, d)
    return p


def connected(edges: np.ndarray, n: int) -> np.ndarray:
    """Component label per agent (n,) via scipy's sparse graph routines."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    A = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(A, directed=False)[1]


def make_formation(name: str, ids: Iterable[int], leaders: Iterable[int], edges_ids, bearings_or_none,
                   frame: str, *, nominal_positions=None, leader_positions=None, normalize=False,
                   source: str = "<memory>", locate=None, tol: float = 1e-6) -> Formation:
    """Build and validate a Formation from ids (not indices); ``formation_file`` reads files.

    ``locate(field) -> "file:line: field"`` lets errors point into the source file.
    """
    ids = tuple(int(a) for a in ids)
    loc = locate or (lambda fld: f"{source}: {fld}")
    if len(set(ids)) != len(ids):
        raise FormationError(f"{loc('agents')}: duplicate ids in {list(ids)}")
    if frame not in FRAMES:
        raise FormationError(f"{loc('frame')}: must be 'ned' or 'enu', got {frame!r}")
    index = {a: k for k, a in enumerate(ids)}
    leaders = tuple(int(a) for a in leaders)
    if len(set(leaders)) < 2:
        raise FormationError(f"{loc('leaders')}: need at least 2 leaders, got {list(leaders)}")
    for a in leaders:
        if a not in index:
            raise FormationError(f"{loc('leaders')}: unknown agent {a}")
    nominal = None
    if nominal_positions is not None:
        nominal = np.asarray(nominal_positions, float)
    pairs: dict[tuple[int, int], np.ndarray | None] = {}
    order: list[tuple[int, int]] = []
    first_dim = None
    for k, (i_id, j_id) in enumerate(edges_ids):
        for a in (i_id, j_id):
            if a not in index:
                raise FormationError(f"{loc(f'edges[{k}]')} ({i_id}, {j_id}): unknown agent {a}")
        if i_id == j_id:
            raise FormationError(f"{loc(f'edges[{k}]')} ({i_id}, {j_id}): an edge needs two agents")
        g = None if bearings_or_none is None or bearings_or_none[k] is None else np.asarray(bearings_or_none[k], float)
        if g is None:
            if nominal is None:
                raise FormationError(f"{loc(f'edges[{k}]')} ({i_id}, {j_id}): no bearing and no nominal_positions")
            g = bearings_from_positions(nominal[[index[i_id], index[j_id]]], np.array([[0, 1]]))[0]
        if first_dim is None:
            first_dim = nominal.shape[1] if nominal is not None else g.shape[0]
        dim = first_dim
        if g.shape != (dim,) or not np.all(np.isfinite(g)):
            raise FormationError(f"{loc(f'edges[{k}]')} ({i_id}, {j_id}): bearing must be {dim} finite numbers, got {g.tolist()}")
        norm = float(np.linalg.norm(g))
        if norm < 1e-9:
            raise FormationError(f"{loc(f'edges[{k}]')} ({i_id}, {j_id}): bearing is the zero vector")
        if abs(norm - 1.0) > tol:
            if not normalize:
                raise FormationError(f"{loc(f'edges[{k}]')} ({i_id}, {j_id}): bearing {g.tolist()} is not a unit vector "
                                     f"(norm {norm:.6g}); fix it or set 'normalize: true'")
            g = g / norm
        if (j_id, i_id) in pairs:
            other = pairs[(j_id, i_id)]
            if np.linalg.norm(other + g) > 1e-6:
                raise FormationError(f"{loc(f'edges[{k}]')} ({i_id}, {j_id}): contradicts edge ({j_id}, {i_id}): "
                                     f"g*_{i_id}{j_id} = {np.round(g, 6).tolist()} but -g*_{j_id}{i_id} = {np.round(-other, 6).tolist()}")
            continue
        if (i_id, j_id) in pairs:
            if np.linalg.norm(pairs[(i_id, j_id)] - g) > 1e-6:
                raise FormationError(f"{loc(f'edges[{k}]')} ({i_id}, {j_id}): listed twice with different bearings")
            continue
        pairs[(i_id, j_id)] = g
        order.append((i_id, j_id))
    if not order:
        raise FormationError(f"{loc('edges')}: no edges")
    dims = {pairs[e].shape[0] for e in order}
    if len(dims) != 1 or dims.pop() not in (2, 3):
        raise FormationError(f"{loc('edges')}: all bearings must be 2D or all 3D")
    edges = np.array([[index[i], index[j]] for i, j in order], dtype=int)
    g_star = np.array([pairs[e] for e in order])
    d = g_star.shape[1]
    labels = connected(edges, len(ids))
    if np.unique(labels).size > 1:
        cut = [ids[k] for k in np.flatnonzero(labels != labels[index[leaders[0]]])]
        raise FormationError(f"{loc('edges')}: graph is disconnected; agents {cut} are not connected to leader {leaders[0]}")
    lp = None
    if leader_positions is not None:
        lp = np.asarray(leader_positions, float)
        if lp.shape != (len(leaders), d):
            raise FormationError(f"{loc('leader_positions')}: need {len(leaders)} positions of dimension {d}")
    if nominal is not None and nominal.shape != (len(ids), d):
        raise FormationError(f"{loc('nominal_positions')}: need {len(ids)} positions of dimension {d}")
    f = Formation(name, ids, leaders, edges, g_star, frame, lp, nominal, source)
    rep = f.uniqueness()
    if not rep.unique:
        raise FormationError(f"{loc('edges')}: target formation is not unique: B_ff is singular "
                             f"(lambda_min = {rep.lambda_min:.3g}); under-constrained followers: {list(rep.underconstrained)}")
    return f
