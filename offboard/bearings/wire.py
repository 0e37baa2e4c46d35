# moved to offboard.core.bearing_wire (issue 10); shim removed in the final pass
from ..core.bearing_wire import *  # noqa: F401,F403
from ..core.bearing_wire import MAX_DATAGRAM, VERSION, WireError, WireFrame, decode, decode_frame, encode, encode_measurements  # noqa: F401
