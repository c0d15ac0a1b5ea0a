# IR-UG: UG whose prior is the previous estimate (+) the IMU network's pose delta, with the
# inertial features on the body node (needs IMU data).
defaults:
  - ug
  - components/inertial@inertial: ir
  - _self_
name: ir_ug
velocity_gain: 0.2   # initial gain of the velocity correction (learned; fusion.py)
bias_gain: 0.02      # initial gain of the accelerometer-bias correction (learned)
max_speed: 20.0      # m/s, bound on the carried velocity
max_accel_bias: 1.0  # m/s^2 per axis, bound on the carried accelerometer bias
# The IR variants' orientation: graph (the paper's: the graph's rotation output) or ranging;
# set for the IR variants alone by the top-level ir.rotation_correction (train.yaml)
rotation_correction: ${oc.select:ir.rotation_correction,graph}
# rotation_correction=ranging: each step turns the yaw by heading_gain x the Gauss-Newton yaw
# step of the range residuals through the tags' lever arms (fusion.py)
heading_gain: 0.05      # fraction of the per-frame yaw step applied per step
heading_huber: 0.3      # m, range residuals beyond it are down-weighted
max_heading_step: 0.02  # rad, bound on one step's turn
# correction_gain=learned: a Kalman-like gain per axis applies the graph's translation, from the
# prior's variance (carried, grown by a learned process noise) and the graph's own variance of
# its correction (fusion.py); full (the paper's) applies it whole
correction_gain: ${oc.select:ir.correction_gain,full}
process_noise: 0.1      # m^2/s per axis, initial value (learned)
start_pos_sigma: 1.0    # m, std of an online run's start (its ULS pose): the variance's start
