"""A PX4-like MAVLink point-mass multi-vehicle simulator (the other side of the wire).

By job: ``server`` (SimBridge: lifecycle, the step), ``links`` (UDP links, setpoint fast path),
``dispatch`` (MAVLink messages), ``clock`` (real-time pacing), ``senders`` and ``telemetry``
(streams, SIH display link), ``framing`` (MAVLink 2 framing), ``commander`` (PX4's modes,
arming, failsafes), ``params`` (PARAM protocol); ``dynamics``, ``position_control``, ``wind``,
``estimator``, ``camera``, ``parts`` (the numeric model); ``world_config``, ``world_loader`` (world
files). It imports only offboard.core, offboard.formation, offboard.formation_file, offboard.configfile
and offboard.signing (tests/test_architecture.py).
"""
import offboard  # noqa: F401  (sets MAVLINK20 before any pymavlink import)

