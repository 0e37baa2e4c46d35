"""Geodetic <-> local NED on a flat earth (pure numpy): the one conversion used by the
simulator's GLOBAL_POSITION_INT / HOME_POSITION and by the SITL virtual camera.

Spherical earth of radius 6371 km, as PX4's own lat/lon <-> local maps
(CONSTANTS_RADIUS_OF_EARTH): north = dlat R, east = dlon R cos(lat0), down = alt0 - alt. The
flat-earth error grows with distance squared and stays below 1 cm within 300 m of the origin.
Origins may be arrays (one per vehicle); everything broadcasts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH: its lat/lon <-> local NED maps use it


@dataclass(frozen=True)
class GeoReference:
    """Origin of the local NED frame: latitude, longitude (deg) and AMSL altitude (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def to_ned(self, lat_deg, lon_deg, alt_m) -> np.ndarray:
        """Flat-earth NED (..., 3) in metres of geodetic positions (broadcasting)."""
        lat0 = np.radians(self.lat_deg)
        north = np.radians(np.asarray(lat_deg, float) - self.lat_deg) * EARTH_RADIUS_M
        dlon = (np.asarray(lon_deg, float) - self.lon_deg + 180.0) % 360.0 - 180.0
        east = np.radians(dlon) * EARTH_RADIUS_M * np.cos(lat0)
        down = -(np.asarray(alt_m, float) - self.alt_m)
        return np.stack(np.broadcast_arrays(north, east, down), axis=-1)

    def ned_of(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """Scalar ``to_ned`` for the per-message path (no array overhead)."""
        dlon = (lon_deg - self.lon_deg + 180.0) % 360.0 - 180.0
        return (math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M,
                math.radians(dlon) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg)),
                self.alt_m - alt_m)

    def to_geodetic(self, ned) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Inverse of ``to_ned``: (lat deg, lon deg, alt m)."""
        ned = np.asarray(ned, float)
        lat0 = np.radians(self.lat_deg)
        lat = self.lat_deg + np.degrees(ned[..., 0] / EARTH_RADIUS_M)
        lon = self.lon_deg + np.degrees(ned[..., 1] / (EARTH_RADIUS_M * np.cos(lat0)))
        return lat, lon, self.alt_m - ned[..., 2]
