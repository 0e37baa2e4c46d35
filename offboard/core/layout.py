"""Where a formation's vehicles start: its shape in NED, that shape lifted to an altitude, or laid
out on the ground. The one implementation used by the simulator's worlds, the demo and the
swarm-config generation. Pure numpy; positions (n, 3) world NED metres (z down, ground z = 0).
"""

from __future__ import annotations

import math

import numpy as np

from offboard.formation import Formation, FormationError

SHEAR = np.array([0.5, 0.25])  # ground layout: stacked vehicles move by SHEAR * height


def shape_ned(formation: Formation, which: str = "target") -> np.ndarray:
    """The formation's target (or nominal) shape as 3D NED positions (n, 3). A 2D formation is
    embedded horizontally (third coordinate 0)."""
    f = formation.embed_3d().to_frame("ned")
    if which == "target":
        if f.leader_positions is not None:
            return f.target()
        which = "nominal"
    if which == "nominal" and f.nominal_positions is not None:
        return np.array(f.nominal_positions, dtype=float)
    raise FormationError(f"{formation.source}: no leader_positions or nominal_positions to spawn from")


def min_spacing(xy: np.ndarray) -> float:
    """Smallest distance between two rows of ``xy`` (n, k); inf for fewer than two (NaN rows ignored)."""
    if len(xy) < 2:
        return math.inf
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    d[np.diag_indices(len(xy))] = np.inf
    return float(d.min())


def lift(shape: np.ndarray, altitude_m: float) -> np.ndarray:
    """The 3D NED shape (n, 3) moved vertically so that its lowest vehicle flies ``altitude_m``
    above the ground (a copy; the geometry is kept)."""
    shape = np.asarray(shape, dtype=float).copy()
    shape[:, 2] += -altitude_m - shape[:, 2].max()
    return shape


def ground_layout(shape: np.ndarray, spacing_m: float = 2.0) -> np.ndarray:
    """Horizontal ground positions (n, 3), z = 0, for a 3D NED shape: the shape's horizontal
    layout (vehicles stacked in height are sheared apart by SHEAR * height), scaled about its
    centroid so that no two vehicles are closer than ``spacing_m``; a grid if still degenerate."""
    shape = np.asarray(shape, dtype=float)
    n = len(shape)
    size = max(float(np.ptp(shape, axis=0).max()) if n else 0.0, 1e-9)
    xy = shape[:, :2].copy()
    if min_spacing(xy) < 1e-3 * size:
        xy = xy + (-shape[:, 2:3]) * SHEAR  # height up = -z
    if min_spacing(xy) < 1e-3 * size:
        cols = math.ceil(math.sqrt(n))
        xy = np.array([(k // cols, k % cols) for k in range(n)], dtype=float)
    gap = min_spacing(xy)
    if gap < spacing_m:
        c = xy.mean(axis=0)
        xy = c + (xy - c) * (spacing_m / gap)
    return np.column_stack([xy, np.zeros(n)])


def spawn_layout(shape: np.ndarray, airborne, altitude_m: float = 5.0, spacing_m: float = 2.0) -> np.ndarray:
    """Spawn positions (n, 3) for a 3D NED shape: vehicle k airborne (``airborne`` (n,) bool or one
    bool) at its place in the shape lifted to ``altitude_m``, else at its place in the ground layout."""
    shape = np.asarray(shape, dtype=float)
    air = np.broadcast_to(np.asarray(airborne, dtype=bool), (len(shape),))
    return np.where(air[:, None], lift(shape, altitude_m), ground_layout(shape, spacing_m))
