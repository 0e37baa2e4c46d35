"""Shim: offboard.core.motion."""
# moved to offboard.core.motion (issue 10); shim removed in the final pass
from offboard.core.motion import *  # noqa: F401,F403
