# Rover: a ground robot with one UWB tag that ranges to its anchors one at a time (round-robin
# two-way ranging), in a 20 m x 20 m yard with parked vehicles and containers that block the
# line of sight. The anchors are set up anew for every flight: 4-8 tripods at random places and
# heights. The train flights each have a layout of their own; val and test flights have layouts
# drawn from streams the train flights never use (never seen in training); test_seen flights
# drive new trajectories over the train flights' layouts.
name: rover
test_layouts: unseen        # val / test flights: a fresh layout each (same: the train layouts)
# Tripods over 20 m are about coplanar, so ranges alone fit a pose and its mirror image through
# their plane: estimators get the prior that the robot (tag 0.35 m up) is below them (meta.yaml).
body_side: below

geometry:
  kind: field
  anchors: []               # none fixed: every flight draws its own (layouts below)
  anchor_survey_sigma: 0.02 # m, std of the anchor positions given to estimators (tape + laser)
  # Boxes on the ground: centre xy (m), size xy (m), height (m). The tag (0.35 m above the
  # ground) sees over none of them; anchors above a box's top see past it from far enough.
  obstacles:
    - {center: [-4.0, 4.5], size: [2.0, 5.0], height: 2.2}   # van
    - {center: [4.5, 5.0], size: [4.5, 1.9], height: 1.5}    # parked car
    - {center: [1.0, -5.0], size: [1.2, 2.4], height: 1.0}   # stacked pallets

layouts:                    # the anchors of a flight (nrio/sim/layouts.py)
  kit: 8                    # anchor devices a00-a07; each keeps its pair biases in every layout
  count: [4, 8]             # anchors per layout (both included), devices taken at random
  region: {low: [-12.0, -12.0], high: [12.0, 12.0]}   # m, box of the anchors' xy
  height: [1.0, 3.0]        # m, tripod and mast heights
  min_spacing: 4.0          # m, smallest xy distance between two anchors
  min_area: 150.0           # m^2, smallest xy hull (over a third of the driving area)
  min_height_spread: 0.8    # m, smallest spread of the heights (z stays observable)
  clearance: 0.5            # m, anchors stand this far from the obstacles at least
  train: null               # distinct train layouts (flight i flies i % train); null: one each

tags:                       # m, lever arm in B: one tag on a mast above the body origin
  - [0.0, 0.0, 0.2]

trajectory:
  kind: ground              # a vehicle on rolling ground; z follows the ground, z is not known
  height: 0.15              # m, body origin above the ground (the tag is 0.35 m up)
  terrain: {std: 0.03, wavelength: [4.0, 12.0], waves: 4}   # m, m: gentle bumps (2-3 deg)
  region: {low: [-10.0, -10.0], high: [10.0, 10.0]}   # m, box of the goals (20 m x 20 m)
  clearance: 1.2            # m, goals and the straight paths between them keep off obstacles
  speed: [0.5, 2.0]         # m/s, cruise speed per goal
  max_speed: 2.0            # m/s, hard bound (in xy)
  max_accel: 1.0            # m/s^2, hard bound (in xy)
  knot_spacing: 0.5         # s, B-spline knot spacing
  reach: 0.5                # m, a goal counts as reached within this distance
  rest: 1.0                 # s, at rest at the start
  yaw: {mode: follow, max_rate: 1.0}   # the robot faces where it goes, rad/s bound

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
  schedule: round_robin     # one exchange at a time, the anchors in turn
  poll_rate: 50.0           # Hz, exchanges per second in all: 6.25-12.5 Hz per anchor
  poll_jitter: 0.004        # s, each exchange is stamped up to this long after its slot start
  poll_drop: 0.05           # probability that an exchange fails as a whole (no range)
  sigma: 0.05               # m, LOS noise std at short range ...
  sigma_per_m: 0.003        # m/m, ... growing with distance: 0.07 m at 15 m
  pair_bias_mean: 0.10      # m, per tag-anchor pair constant bias ~ N(mean, std)
  pair_bias_std: 0.05       # m
  nlos:
    wall: {bias_mean: 0.8, loss: 0.4}       # unused (no walls)
    obstacle: {bias_mean: 0.4, loss: 0.15}  # m, exponential excess delay; loss probability
  nlos_corr_time: 1.0       # s, time constant of the NLOS bias of a pair
  multipath:                # ground reflections: heavy-tailed excursions
    p_los: 0.03
    p_nlos: 0.20
    scale: 0.10             # m
    dof: 2.0
    positive: true
  packet_loss: 0.0          # per measurement, on top of poll_drop
  max_range: 60.0           # m (every anchor is in range)

splits:                     # flights per split and their durations (s); no anchor loss
  train: {count: 12, duration: 60.0, anchor_loss: none}
  val: {count: 4, duration: 60.0, anchor_loss: none}        # unseen layouts
  test: {count: 4, duration: 60.0, anchor_loss: none}       # unseen layouts
  test_seen: {count: 4, duration: 60.0, anchor_loss: none}  # over train_layout_000-003
