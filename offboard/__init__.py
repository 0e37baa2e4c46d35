"""Bearing-only formation control for PX4 vehicles."""
import os

# MAVLink 2 for every pymavlink user of both packages (sim_bridge imports this package first);
# pymavlink reads it once, at import
os.environ.setdefault("MAVLINK20", "1")

__version__ = "0.1.0"
