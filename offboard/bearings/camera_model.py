"""Shim: offboard.core.camera_model."""
# moved to offboard.core.camera_model (issue 10); shim removed in the final pass
from offboard.core.camera_model import *  # noqa: F401,F403
