"""Shim: offboard.core.plants."""
# moved to offboard.core.plants (issue 10); shim removed in the final pass
from offboard.core.plants import *  # noqa: F401,F403
