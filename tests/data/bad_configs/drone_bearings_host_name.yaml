# breaks: bearings.host given a name, not an address to bind
# expect: line 25: bearings.host
vehicle:
  id: 3
  sysid: 3
  url: udpin://127.0.0.1:14542
formation: ../../../configs/formations/cube.yaml
control:
  law: ndo_backstepping
  rate_hz: 50
  setpoint: velocity
  gains:
    k1: 2.0
limits:
  max_speed: 3.0
geofence:
  min: [-50, -50, -30]
  max: [50, 50, 0]
timeouts:
  link_loss_s: 3.0
start:
  altitude: 5.0
bearings:
  source: udp
  host: localhost  # <-- broken here
  port: 15542
reference:
  profile: static
on_stop: hold
log:
  dir: logs
  rate_hz: 25
