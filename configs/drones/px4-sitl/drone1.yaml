# Square agent 1 (leader) on PX4 SITL (SIH instance = agent - 1), bearings from `offboard camera`
# (the SITL virtual camera, docs/px4-sitl.md). Each instance's home (PX4_HOME_LAT/LON) is its
# corner of the square on the ground, so a leader's start position is straight above home.
vehicle: {id: 1, sysid: 1, url: 'udpin://0.0.0.0:14540'}
formation: square.yaml
role: leader
control:
  law: ndo_px4
  setpoint: velocity
  rate_hz: 50.0
  gains: {}
bearings: {source: udp, host: 127.0.0.1, port: 15540}
start: {altitude: 5.0}
reference:
  profile: static
  start_position: [0.0, 0.0, -5.0]
on_stop: hold
log: {dir: logs}
