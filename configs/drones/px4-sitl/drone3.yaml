# Square agent 3 (follower) on PX4 SITL (SIH instance = agent - 1), bearings from `offboard camera`
# (the SITL virtual camera, docs/px4-sitl.md). Each instance's home (PX4_HOME_LAT/LON) is its
# corner of the square on the ground, so a leader's start position is straight above home.
vehicle: {id: 3, sysid: 3, url: 'udpin://0.0.0.0:14542'}
formation: square.yaml
role: follower
control:
  law: ndo_px4
  setpoint: velocity
  rate_hz: 50.0
  gains: {}
bearings: {source: udp, host: 127.0.0.1, port: 15542}
start: {altitude: 5.0}
reference: {profile: static}
on_stop: hold
log: {dir: logs}
