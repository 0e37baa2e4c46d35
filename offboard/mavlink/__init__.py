"""The daemon's MAVLink link to the autopilot (docs/mavlink.md).

url (parse_url) -> link (MavlinkLink) -> px4 (MavlinkVehicle, VehicleState) -> setpoints (PX4
masks, encoding, SetpointSender for ``core.setpoint.Setpoint``) -> handshake (enter_offboard);
vehicle (the ``Vehicle`` interface, ``open_vehicle``); signing (MAVLink 2 signing from the drone
config, ``LinkSigning``); mavsdk_backend is the MAVSDK
implementation (imported only when asked for: it loads MAVSDK's native library).
"""
