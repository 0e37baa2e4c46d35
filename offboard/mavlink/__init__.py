"""The daemon's MAVLink link to the autopilot (docs/mavlink.md).

url (parse_url) -> link (MavlinkLink) -> px4 (PX4Vehicle, VehicleState) -> setpoints (builders,
SetpointSender) -> handshake (enter_offboard); mavsdk_backend is the MAVSDK alternative (import it
explicitly: it loads MAVSDK's native library).
"""
