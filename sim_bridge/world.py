"""Shim: the world is sim_bridge.world_config (WorldConfig), sim_bridge.world_loader (world files),
offboard.core.layout (spawn layouts) and offboard.sim.world_adapter (paper scenario files)."""
# moved to sim_bridge.world_config / world_loader, offboard.core.layout (issue 10); shim removed in the final pass
from offboard.core.layout import ground_layout, shape_ned  # noqa: F401
from offboard.core.layout import lift as airborne_layout  # noqa: F401
from sim_bridge.world_config import PX4_HOME, WindParams, WorldConfig, geodetic_to_ned, ned_to_geodetic  # noqa: F401
from sim_bridge.world_loader import load_world  # noqa: F401
