# Formations, homes and control laws flown by benchmarks/px4_sitl/ (run.py, trial.py).
# Camera: bearings from SIH truth positions, delivered in NED (a camera with a known attitude): in FRD
# they would be rotated back with PX4's heading estimate, which drifts from SIH's truth by degrees
# (docs/px4-sitl.md, "What to expect"). --camera-arg adds arguments per run.
# Homes are metres north, east of PX4's default home (instance k = k-th agent of the formation).
setups:
  square:
    # the 4-vehicle square of side 4 m (configs/drones/px4-sitl/square.yaml): leaders at their
    # corners, followers 4.2 m and 5.0 m from their slots
    formation: configs/drones/px4-sitl/square.yaml
    homes: [[4, 0], [4, 4], [-3, 7], [-4, -3]]
    altitude: 5.0
    px4_params: {COM_OBL_RC_ACT: 5}
    camera: [--positions, truth, --frame, ned, --noise-deg, "0"]
  square_sim_hover:
    # as square; --backend sim only: the simulator's estimate model as fitted to one SIH vehicle
    # hovering (EstimateParams.sih_hover, the defaults before the formation-flight fit)
    formation: configs/drones/px4-sitl/square.yaml
    homes: [[4, 0], [4, 4], [-3, 7], [-4, -3]]
    altitude: 5.0
    px4_params: {COM_OBL_RC_ACT: 5}
    camera: [--positions, truth, --frame, ned, --noise-deg, "0"]
    sim_estimate: {preset: sih_hover}
  square_estimate:
    # as square, but the camera forms bearings from PX4's estimate (GLOBAL_POSITION_INT), the setup
    # the issue's first trials used: judged on the estimate-based error
    formation: configs/drones/px4-sitl/square.yaml
    homes: [[4, 0], [4, 4], [-3, 7], [-4, -3]]
    altitude: 5.0
    px4_params: {COM_OBL_RC_ACT: 5}
    camera: [--positions, estimate, --frame, ned, --noise-deg, "0"]
  triangle:
    # 2 leaders + 1 follower, the short CI flight (tests/test_px4_sitl_flight.py)
    formation: configs/drones/px4-sitl/triangle.yaml
    homes: [[4, 0], [4, 4], [-2, 5]]
    altitude: 5.0
    px4_params: {COM_OBL_RC_ACT: 5}
    camera: [--positions, truth, --frame, ned, --noise-deg, "0"]
laws:
  plain_velocity:
    law: bearing_plain
    setpoint: velocity
    gains: {k: 3.0}
  plain_acceleration:
    law: bearing_plain
    setpoint: acceleration
    gains: {k: 3.0, kv: 2.0}
  paper_velocity:
    law: ndo_backstepping
    setpoint: velocity
  paper_acceleration:
    law: ndo_backstepping
    setpoint: acceleration
  px4_velocity:
    law: ndo_px4
    setpoint: velocity
  px4_velocity_no_ndo:
    # ablation: without the sinh observer on the reported velocity
    law: ndo_px4
    setpoint: velocity
    gains: {use_observer: false}
  px4_velocity_no_rate:
    # ablation: without the bearing-rate drift observer
    law: ndo_px4
    setpoint: velocity
    gains: {kw: 0.0}
  plain_velocity_k2:
    law: bearing_plain
    setpoint: velocity
    gains: {k: 2.0}
  plain_velocity_k5:
    law: bearing_plain
    setpoint: velocity
    gains: {k: 5.0}
  px4_acceleration:
    law: ndo_px4
    setpoint: acceleration
  px4_velocity_no_leader_i:
    # the leaders on PX4's position hold alone (control.leader_ki 0, the default)
    law: ndo_px4
    setpoint: velocity
    extra: {control: {leader_ki: 0.0}}
  px4_velocity_leader_i:
    # the leaders' hold with the integral on their error (control.leader_ki 0.3); flown as
    # "px4_velocity" in docs/results/px4-sitl/leader-integral, when 0.3 was the default
    law: ndo_px4
    setpoint: velocity
    extra: {control: {leader_ki: 0.3}}
