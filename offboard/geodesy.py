"""Shim: offboard.core.geodesy."""
# moved to offboard.core.geodesy (issue 10); shim removed in the final pass
from offboard.core.geodesy import *  # noqa: F401,F403
from offboard.core.geodesy import EARTH_RADIUS_M, GeoReference  # noqa: F401
