# Tunnel (the paper's Table II: 4 tags / 36 anchors, xyz, 330 m x 60 m; bias, noise, multipath,
# NLOS, anchor switch). A curved road tunnel with anchors along both walls at about one height,
# so z is weakly observable; ranges only within 40 m, so the anchor set switches as the drone
# flies. Train sequences lose 30 % of the anchors at random; val/test sequences have 10 s windows
# with 50 % of the anchors missing, each with a moment where only one or two anchors remain.
name: tunnel
# The anchors are about coplanar, so ranges alone fit a pose and its mirror image through their
# plane: estimators get the installation's prior that the drone flies below them (meta.yaml).
# The flights rise up to 0.8 m above the anchors (altitude below), where the prior is wrong.
body_side: below

geometry:
  kind: tunnel
  # Centreline pieces in order: length (m) and radius (m; > 0 turns left, < 0 right, null is
  # straight). 330 m in all, about 310 m x 62 m from end to end.
  pieces:
    - {length: 50.0, radius: null}
    - {length: 50.0, radius: 60.0}
    - {length: 30.0, radius: null}
    - {length: 50.0, radius: -60.0}
    - {length: 150.0, radius: null}
  width: 10.0               # m, wall to wall (rock: the bends hide anchors on the inner wall)
  wall_step: 2.0            # m, chord length of the wall polylines on the bends (sagitta < 1 cm)
  anchors:
    per_wall: 18            # anchors on each wall (36 in all)
    first: 8.0              # m, s of the first anchor on the left wall
    spacing: 18.0           # m along each wall; the right wall is staggered by half a spacing
    inset: 0.15             # m, distance of the antennas from the wall surface
    height: 2.2             # m, mounting height of all anchors ...
    height_jitter: 0.1      # m, ... up to this std (the anchors are at about one height)
  anchor_survey_sigma: 0.05 # m, std of the anchor positions given to estimators (fitted by LS)
  # Boxes on the floor (parked vehicles, equipment) in tunnel coordinates: s along the
  # centreline (m), n to its left (m), length x width x height (m). They stand between the
  # flight corridor (|n| <= 2 m) and the walls, shadowing the wall anchors behind them.
  obstacles:
    - {s: 35.0, n: 3.6, length: 7.0, width: 1.8, height: 2.8}
    - {s: 95.0, n: -3.6, length: 5.0, width: 1.8, height: 2.5}
    - {s: 150.0, n: 3.6, length: 10.0, width: 1.8, height: 3.0}
    - {s: 205.0, n: -3.6, length: 6.0, width: 1.8, height: 2.6}
    - {s: 250.0, n: 3.6, length: 4.0, width: 1.8, height: 2.4}
    - {s: 290.0, n: -3.6, length: 8.0, width: 1.8, height: 3.0}

tags:                       # m, lever arms in B: four tags on the arms of a ~0.6 m quadrotor
  - [0.30, 0.00, 0.05]
  - [0.00, 0.30, -0.05]
  - [-0.30, 0.00, 0.05]
  - [0.00, -0.30, -0.05]

trajectory:
  kind: tunnel              # fly along the tunnel, turning back near its ends
  end_margin: 5.0           # m, goals stay this far from the portals
  leg: 15.0                 # m, mean distance between goals along the tunnel
  lateral: 2.0              # m, |n| of the goals
  altitude: [1.2, 3.0]      # m, z range of the goals (around the anchors' height)
  speed: [0.8, 2.0]         # m/s, cruise speed drawn per goal
  max_speed: 2.5            # m/s, hard bound
  max_accel: 1.0            # m/s^2, hard bound (tilt <= 6 deg)
  knot_spacing: 0.5         # s, B-spline knot spacing
  reach: 1.5                # m, a goal counts as reached within this distance
  rest: 1.0                 # s, hovering at the start
  yaw: {mode: follow, max_rate: 0.5}   # yaw follows the flight direction, rad/s bound

imu:                        # a typical MEMS IMU (EuRoC's ADIS16448 densities)
  rate: 200.0               # Hz
  accel_noise_density: 2.0e-3      # m/s^2/sqrt(Hz)
  gyro_noise_density: 1.7e-4       # rad/s/sqrt(Hz)
  accel_bias_random_walk: 3.0e-3   # m/s^3/sqrt(Hz)
  gyro_bias_random_walk: 2.0e-5    # rad/s^2/sqrt(Hz)
  accel_bias_init: 0.03     # m/s^2, std of the turn-on bias per axis
  gyro_bias_init: 2.0e-3    # rad/s, std of the turn-on bias per axis
  gravity: 9.81             # m/s^2

uwb:
  rate: 10.0                # Hz: 4 tags x ~9 anchors two-way exchanges per cycle
  sigma: 0.05               # m, LOS noise std at short range ...
  sigma_per_m: 0.003        # m/m, ... growing with distance: sqrt(sigma^2 + (k d)^2), 0.13 m at 40 m
  pair_bias_mean: 0.10      # m, per tag-anchor pair constant bias (antenna delays) ~ N(mean, std)
  pair_bias_std: 0.05       # m
  nlos:                     # per surface kind crossed by the straight path
    wall: {bias_mean: 0.8, loss: 0.4}       # m, exponential excess delay; loss probability
    obstacle: {bias_mean: 0.4, loss: 0.1}
  nlos_corr_time: 1.0       # s, time constant of the NLOS bias of a pair
  multipath:                # heavy-tailed excursions: scale * |Student-t(dof)| with probability p
    p_los: 0.05
    p_nlos: 0.20
    scale: 0.15             # m
    dof: 2.0
    positive: true          # a later path is detected, never an earlier one
  packet_loss: 0.03         # probability per measurement
  max_range: 40.0           # m, ranges beyond are not measured (the paper's 40 m)

anchor_loss:
  random:                   # train: anchors switch off at random
    fraction: 0.3           # of the time each anchor is off (30 % of the anchors on average)
    mean_duration: 3.0      # s, mean outage length
  windows:                  # val/test: scripted windows
    count: 2                # windows per sequence
    duration: 10.0          # s
    fraction: 0.5           # of all anchors off in a window
    margin: 15.0            # s, no window this close to the start or end
    few: {duration: 3.0, keep: [1, 2]}   # s in mid-window with only 1 (then 2) anchors left

splits:                     # sequences per split and their durations (s)
  train: {count: 8, duration: 120.0, anchor_loss: random}
  # val: 4 flights, enough to choose checkpoints and configs on (docs/results/log/training-setup.md)
  val: {count: 4, duration: 180.0, anchor_loss: windows}
  test: {count: 4, duration: 180.0, anchor_loss: windows}
