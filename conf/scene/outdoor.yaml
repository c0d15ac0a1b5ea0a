# Outdoor (the paper's Table II: 4 tags / 4 anchors, xyz, 40 m x 4 m; bias, noise, outside the
# envelope). Four tripod anchors span a 10 m x 4 m rectangle at different heights; every flight
# starts about 30 m outside their convex hull and flies in, so that most of its 40 m lies
# outside the hull (labels.csv marks each step inside / outside).
name: outdoor

geometry:
  kind: field
  anchors:                  # m, in W: corners of a 10 m x 4 m rectangle, tripods of four heights
    - [-5.0, -2.0, 0.6]
    - [5.0, -2.0, 2.2]
    - [5.0, 2.0, 0.9]
    - [-5.0, 2.0, 1.9]
  anchor_survey_sigma: 0.03 # m, std of the anchor positions given to estimators
  obstacles: []             # open field: no blocking surfaces

tags:                       # m, lever arms in B: four tags on the arms of a ~0.6 m quadrotor
  - [0.30, 0.00, 0.05]
  - [0.00, 0.30, -0.05]
  - [-0.30, 0.00, 0.05]
  - [0.00, -0.30, -0.05]

trajectory:
  kind: approach            # start far out along +x or -x, fly in, then roam inside the hull
  start_distance: [33.0, 35.0]   # m, |x| of the start (the hull spans |x| <= 5 m)
  leg: 8.0                  # m, goal spacing along x on the way in
  lateral: 2.0              # m, |y| of the goals on the way in
  altitude: [1.0, 3.0]      # m, z range of the goals on the way in
  inside: {low: [-4.5, -1.8, 1.0], high: [4.5, 1.8, 3.0]}   # m, box of the goals once in
  speed: [0.8, 1.8]         # m/s, cruise speed drawn per goal
  max_speed: 2.0            # m/s, hard bound
  max_accel: 1.0            # m/s^2, hard bound
  knot_spacing: 0.5         # s, B-spline knot spacing
  reach: 1.0                # m, a goal counts as reached within this distance
  rest: 1.0                 # s, hovering at the start
  yaw: {mode: wander, max_rate: 0.5, max_accel: 0.5}   # yaw varies on its own (rad/s, rad/s^2)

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
  rate: 20.0                # Hz: 4 tags x 4 anchors two-way exchanges per cycle
  sigma: 0.05               # m, LOS noise std at short range ...
  sigma_per_m: 0.003        # m/m, ... growing with distance: 0.13 m at 40 m
  pair_bias_mean: 0.10      # m, per tag-anchor pair constant bias ~ N(mean, std)
  pair_bias_std: 0.05       # m
  nlos:                     # unused here (no blocking surfaces), stated for completeness
    wall: {bias_mean: 0.8, loss: 0.4}
    obstacle: {bias_mean: 0.4, loss: 0.1}
  nlos_corr_time: 1.0       # s
  multipath:                # ground reflections: rare heavy-tailed excursions
    p_los: 0.02
    p_nlos: 0.20
    scale: 0.10             # m
    dof: 2.0
    positive: true
  packet_loss: 0.02         # probability per measurement
  max_range: 100.0          # m (every anchor is in range over the whole flight)

splits:                     # sequences per split and their durations (s); no anchor loss
  train: {count: 8, duration: 60.0, anchor_loss: none}
  val: {count: 2, duration: 60.0, anchor_loss: none}
  test: {count: 4, duration: 60.0, anchor_loss: none}
