# moved to offboard.core.measurement (issue 10); shim removed in the final pass
from ..core.measurement import *  # noqa: F401,F403
from ..core.measurement import FRAMES, PROBLEM_CODES, BearingMeasurement  # noqa: F401
