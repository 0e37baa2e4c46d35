"""Shim: quaternions and the attitude history live in offboard.core.rotation."""
# moved to offboard.core.rotation (issue 10); shim removed in the final pass
from offboard.core.rotation import *  # noqa: F401,F403
from offboard.core.rotation import IDENTITY, AttitudeHistory, conjugate, from_euler, from_yaw, multiply, normalize, rotate, rotate_inverse, slerp, to_dcm, to_euler  # noqa: F401
