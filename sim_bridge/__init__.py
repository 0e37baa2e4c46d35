"""A PX4-like MAVLink point-mass multi-vehicle simulator."""
