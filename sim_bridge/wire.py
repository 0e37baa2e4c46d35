"""Shim: the simulator's MAVLink 2 framing is sim_bridge.framing."""
# moved to sim_bridge.framing (issue 10); shim removed in the final pass
from sim_bridge.framing import *  # noqa: F401,F403
from sim_bridge.framing import FrameEncoder, decode_set_position_target_local_ned, msg_id_of, payload_dtype  # noqa: F401
