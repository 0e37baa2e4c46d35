"""Shim: the physics is sim_bridge.dynamics (Fleet), sim_bridge.position_control, sim_bridge.wind."""
# moved to sim_bridge.dynamics / position_control / wind (issue 10); shim removed in the final pass
from sim_bridge.dynamics import *  # noqa: F401,F403
from sim_bridge.dynamics import (G, PLANT_ACC_MAX, Fleet, Setpoint, SetpointKind, Task, as_kind,  # noqa: F401
                                 attitude_matrix, quaternion_to_rotation, rotation_to_euler,
                                 rotation_to_quaternion, wrap_pi)
from sim_bridge.position_control import PositionControl, VehicleLimits  # noqa: F401
from sim_bridge.wind import Wind  # noqa: F401
