# breaks: a YAML alias bomb (10^10 'lol's if expanded) given as control.rate_hz; must stay cheap
# expect: line 10: control.rate_hz
vehicle:
  id: 3
  sysid: 3
  url: udpin://127.0.0.1:14542
formation: ../../../configs/formations/cube.yaml
control:
  law: ndo_backstepping
  rate_hz: [&a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol], &a1 [*a0, *a0, *a0, *a0, *a0, *a0, *a0, *a0, *a0, *a0], &a2 [*a1, *a1, *a1, *a1, *a1, *a1, *a1, *a1, *a1, *a1], &a3 [*a2, *a2, *a2, *a2, *a2, *a2, *a2, *a2, *a2, *a2], &a4 [*a3, *a3, *a3, *a3, *a3, *a3, *a3, *a3, *a3, *a3], &a5 [*a4, *a4, *a4, *a4, *a4, *a4, *a4, *a4, *a4, *a4], &a6 [*a5, *a5, *a5, *a5, *a5, *a5, *a5, *a5, *a5, *a5], &a7 [*a6, *a6, *a6, *a6, *a6, *a6, *a6, *a6, *a6, *a6], &a8 [*a7, *a7, *a7, *a7, *a7, *a7, *a7, *a7, *a7, *a7], &a9 [*a8, *a8, *a8, *a8, *a8, *a8, *a8, *a8, *a8, *a8]]  # <-- broken here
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
  host: 127.0.0.1
  port: 15542
reference:
  profile: static
on_stop: hold
log:
  dir: logs
  rate_hz: 25
