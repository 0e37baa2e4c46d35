"""Shim: the PX4 commander of a simulated vehicle is sim_bridge.commander."""
# moved to sim_bridge.commander (issue 10); shim removed in the final pass
from sim_bridge.commander import *  # noqa: F401,F403
from sim_bridge.commander import ACCEPTED, DENIED, FAILED, MODES, Commander, Setpoint, decode_setpoint  # noqa: F401

Px4Vehicle = Commander
