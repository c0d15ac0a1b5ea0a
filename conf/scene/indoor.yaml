# Indoor (the paper's Table II: 3 tags / 8 anchors, xy, 3 m x 3 m; bias, noise, multipath),
# modelled on the public CUHK-SZ planar dataset (nrio/resources/datasets/planar_uwb_cuhksz):
# the same anchors and tag lever arms, a trolley at a constant height, raw (biased) ranges.
name: indoor

geometry:
  kind: room
  anchors:                  # m, in W: the real dataset's anchors around a ~7 m x 6 m box
    - [-3.4203, 3.0053, 1.0442]
    - [0.0016, 3.0110, 1.0446]
    - [3.6056, 2.9795, 1.0463]
    - [3.6011, -0.0008, 1.0422]
    - [3.5674, -3.0087, 1.0443]
    - [-0.0072, -2.9652, 1.0444]
    - [-3.4673, -2.9587, 1.0445]
    - [-3.4858, -0.0098, 1.0457]
  anchor_survey_sigma: 0.005   # m, std of the surveyed anchor positions (motion capture)
  # Boxes on the floor: centre xy (m), size xy (m), height (m). A pillar hides anchor a02
  # from most of the trolley's area: about 8 % of the ranges are NLOS.
  obstacles:
    - {center: [2.5, 1.9], size: [0.4, 0.4], height: 3.0}

tags:                       # m, lever arms in B (the real dataset's)
  - [-0.0689, -0.1423, 0.0011]
  - [-0.0750, 0.1402, 0.0016]
  - [0.2034, 0.1451, -0.0008]

trajectory:
  kind: planar              # a trolley: x, y and yaw at a constant height
  height: 0.964             # m, z of the body origin (as in the real dataset)
  region: {low: [-1.5, -1.5], high: [1.5, 1.5]}   # m, box of the goals (3 m x 3 m)
  speed: [0.1, 0.5]         # m/s, cruise speed per goal (the real tracks: 0.11 / 0.23 / 0.49)
  max_speed: 0.6            # m/s, hard bound
  max_accel: 0.5            # m/s^2, hard bound
  knot_spacing: 0.5         # s, B-spline knot spacing
  reach: 0.3                # m, a goal counts as reached within this distance
  rest: 1.0                 # s, at rest at the start
  yaw: {mode: follow, max_rate: 1.0}   # the trolley faces where it goes, rad/s bound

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
  rate: 20.0                # Hz: 3 tags x 8 anchors two-way exchanges per cycle
  sigma: 0.04               # m, LOS noise std at short range ...
  sigma_per_m: 0.005        # m/m, ... growing with distance: 0.05 m at 6 m
  pair_bias_mean: 0.18      # m, per-pair constant bias ~ N(mean, std): the real data's
  pair_bias_std: 0.06       # m      0.08 - 0.30 m per pair, 0.18 m on average
  nlos:
    wall: {bias_mean: 0.8, loss: 0.4}       # unused (no walls between tags and anchors)
    obstacle: {bias_mean: 0.3, loss: 0.05}  # m, exponential excess delay; loss probability
  nlos_corr_time: 1.0       # s
  multipath:                # reflections off the room: heavy-tailed excursions
    p_los: 0.05
    p_nlos: 0.20
    scale: 0.10             # m
    dof: 3.0
    positive: true
  packet_loss: 0.02         # probability per measurement
  max_range: 30.0           # m (every anchor is in range)

splits:                     # sequences per split and their durations (s); no anchor loss
  train: {count: 6, duration: 60.0, anchor_loss: none}
  val: {count: 2, duration: 60.0, anchor_loss: none}
  test: {count: 3, duration: 60.0, anchor_loss: none}
