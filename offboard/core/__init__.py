"""The I/O-free foundation shared by both sides of the wire (the control side in ``offboard`` and
the simulator ``sim_bridge``): rotations and attitude history (``rotation``), geodesy, port plans,
plants and leader motion, array metrics, spawn layouts, the bearing wire format, measurement and
camera model, the one setpoint type, the config-file mechanism. Import the modules themselves;
this package imports nothing."""
