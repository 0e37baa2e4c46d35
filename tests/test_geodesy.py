"""Flat-earth geodetic <-> NED: the one conversion shared by the simulator and the virtual camera."""

import math

import numpy as np

from offboard.core.geodesy import EARTH_RADIUS_M, GeoReference
from sim_bridge.world_config import geodetic_to_ned, ned_to_geodetic


def test_round_trip_and_px4_radius():
    ref = GeoReference(47.397742, 8.545594, 488.0)
    ned = np.array([[120.0, -35.0, -12.0], [0.0, 0.0, 0.0], [-300.0, 250.0, 4.0]])
    np.testing.assert_allclose(ref.to_ned(*ref.to_geodetic(ned)), ned, atol=1e-6)
    north = ref.to_ned(ref.lat_deg + 1e-5, ref.lon_deg, ref.alt_m)[0]
    assert EARTH_RADIUS_M == 6371000.0
    assert abs(north - math.radians(1e-5) * 6371000.0) < 1e-9  # 1.112 m per 1e-5 degree, as PX4


def test_simulator_and_virtual_camera_agree_on_positions():
    origin = (47.397742, 8.545594, 488.0)
    ned = np.array([[10.0, 20.0, -5.0], [-40.0, 3.0, -8.0]])
    lat, lon, alt = ned_to_geodetic(ned, origin)
    np.testing.assert_allclose(GeoReference(*origin).to_ned(lat, lon, alt), ned, atol=1e-9)
    np.testing.assert_allclose(geodetic_to_ned(lat, lon, alt, origin), ned, atol=1e-9)


def test_per_vehicle_origins_broadcast():
    homes = np.array([[47.0, 8.0, 400.0], [47.001, 8.002, 410.0]])
    local = np.array([[5.0, 6.0, -2.0], [5.0, 6.0, -2.0]])
    lat, lon, alt = GeoReference(*homes.T).to_geodetic(local)
    for k in range(2):
        one = GeoReference(*homes[k]).to_geodetic(local[k])
        assert (lat[k], lon[k], alt[k]) == tuple(float(x) for x in one)
