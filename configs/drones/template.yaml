# offboard per-drone config: one file per drone, read by `offboard run CONFIG` and checked by
# `offboard check CONFIG`. Schema: offboard/schemas/drone-config.schema.json (point your editor's
# YAML language server at it). Vectors are local NED (x north, y east, z down; metres) unless
# stated. Everything except vehicle.{id,sysid,url} and formation has a default (shown here).
# Full description: docs/daemon.md; field deployment: docs/field-deployment.md.

vehicle:
  id: 3                        # formation agent id this drone flies
  sysid: 3                     # the autopilot's MAV_SYS_ID (HEARTBEATs from another sysid are refused)
  url: udpin://0.0.0.0:14540   # MAVLink: udpin://HOST:PORT, udpout://HOST:PORT, serial:///dev/ttyS1:921600
  companion_sysid: null        # our source system id (null: the autopilot's, as a companion computer)
  companion_compid: 191        # MAV_COMP_ID_ONBOARD_COMPUTER
  backend: pymavlink           # pymavlink | mavsdk (MAVSDK 4: velocity setpoints only, no signing; docs/daemon.md)
  receive: batched             # batched: in flight, telemetry read before each tick and bearing frame (fewer wake-ups) | per_datagram

formation: ../formations/cube.yaml   # relative to this file; ENU or NED, 2D or 3D
role: follower                 # optional: leader | follower; must agree with the formation's leaders

control:
  law: ndo_px4                 # ndo_px4 (the paper's law for PX4, docs/algorithm.md C9b) | ndo_backstepping (the paper, literal) | bearing_plain | bearing_pd
  rate_hz: 50                  # fixed control rate
  setpoint: velocity           # velocity (what flies PX4 best) | acceleration: the law's u
  gains: {}                    # overrides of the daemon's gains (docs/daemon.md), e.g. {k1: 0.6, k2: 1.5}
  leader_kp: 1.0               # 1/s: leader feedback on its reference position (and of every hold)
  leader_ki: 0.0               # 1/s^2: integral on the leader's error in PX4's position hold (0 = PX4's alone; 0.3 tried on PX4)
  leader_setpoint: position    # position: PX4's position hold on the reference | velocity: v0 + leader_kp (p_ref - p)
  min_neighbours: 2            # fewer valid bearings than this for timeouts.bearing_loss_s -> hold
  trigger: frame               # frame: tick at once on a fresh camera frame (same rate bound) | tick: bearings wait for the next tick

limits:                        # applied to every setpoint (safety envelope)
  max_speed: 3.0               # m/s, vector norm
  max_accel: 3.0               # m/s^2, vector norm
  max_vertical_speed: 1.5      # m/s, |vz|
  max_vertical_accel: 2.0      # m/s^2, |az|

geofence:                      # box in local NED; outside -> velocity back inside at return_speed
  min: [-100, -100, -50]       # z = -50: 50 m above the local origin
  max: [100, 100, 0]
  margin: 1.0                  # m: outward velocity fades to zero over the last metre
  return_speed: 1.0            # m/s
  brake_gain: 1.0              # 1/s: acceleration setpoints in the margin brake the outward velocity

timeouts:
  bearing_loss_s: 1.0          # too few valid bearings this long -> hold position
  link_loss_s: 3.0             # no HEARTBEAT this long -> stop streaming, wait, re-handshake
  handshake_s: 60.0            # give up entering OFFBOARD after this long
  mode_confirm_s: 5.0          # HOLD/LAND/OFFBOARD must show in HEARTBEAT within this

start:
  altitude: 5.0                # m above the take-off point: climb during the handshake
  time: null                   # mission start, UNIX s (or --start-at); null: when this drone is ready

bearings:
  source: udp                  # udp: wire-format datagrams (a camera, `offboard camera`, the simulator)
                               # sitl_camera: run the SITL virtual camera in this daemon
  host: 127.0.0.1              # bind address: loopback = only this machine can send (docs/bearings.md, Security)
  port: 15540                  # 15540 + instance for the simulator and `offboard camera`
  allowed_senders: []          # source addresses/networks allowed to send, e.g. [192.168.1.20, 10.0.0.0/24]
  key_file: null               # HMAC-SHA256 key (mode 0600): frames authenticated as in docs/bearings.md
  require_auth: false          # reject frames without a valid HMAC (needs key_file)
  replay_window_s: 2.0         # authenticated frames: |t - arrival| bound; seq must increase
  sender_rate_hz: 300.0        # flood budget of a sender that delivered a valid frame, datagrams/s
  unproven_rate_hz: 600.0      # flood budget shared by all other senders, datagrams/s
  max_age_s: 0.5               # older bearings are invalid
  max_future_s: 0.2            # bearings stamped further ahead are dropped
  gcs_url: udpin://0.0.0.0:14550   # sitl_camera only: where the vehicles' GCS telemetry arrives
  share: false                 # sitl_camera only: also send the other vehicles their bearings

reference:                     # v0(t), t = mission time; leaders fly it, followers feed it forward
  profile: static              # static | constant | sinusoid: v0 = velocity + amplitude sin(2 pi t / period_s)
  velocity: [0, 0, 0]
  amplitude: [0, 0, 0]
  period_s: 20.0
  frame: null                  # frame of velocity/amplitude: ned | enu | null (the formation file's)
  start_position: null         # leaders: local NED point to fly to before the start

on_stop: hold                  # SIGINT/SIGTERM/--duration: hold (AUTO.LOITER) | land

log:
  dir: logs                    # relative to this file; one CSV per run
  flush_s: 1.0
  rate_hz: null                # rows per second (null: every control tick)

signing:                       # MAVLink 2 signing of the autopilot link (docs/mavlink.md, Signing); pymavlink only
  key_file: null               # 32-byte key, mode 0600 (python -m offboard.mavlink.signing --new-key FILE); null: off
  link_id: 0                   # our signing link id
  timestamp_file: null         # persisted signing timestamp (null: KEY_FILE.timestamp)
