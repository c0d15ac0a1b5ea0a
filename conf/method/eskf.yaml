# ESKF: tightly-coupled error-state Kalman filter of UWB ranges and the IMU (docs/eskf.md).
_target_: nrio.baselines.eskf.ESKF
name: eskf
imu:                      # continuous-time IMU noise; defaults: the simulator's spec (conf/scene)
  accel_noise_density: 2.0e-3      # m/s^2/sqrt(Hz)
  gyro_noise_density: 1.7e-4       # rad/s/sqrt(Hz)
  accel_bias_random_walk: 3.0e-3   # m/s^3/sqrt(Hz)
  gyro_bias_random_walk: 2.0e-5    # rad/s^2/sqrt(Hz)
  accel_bias_init: 0.03            # m/s^2, prior std of the turn-on bias per axis
  gyro_bias_init: 2.0e-3           # rad/s, prior std of the turn-on bias per axis
gravity: 9.81             # m/s^2, when the sequence's meta.yaml does not state it (sim.gravity)
range_noise: config       # config (the three range_* keys) | learned (fitted on data.train)
range_sigma: 0.1          # m: LOS noise 0.05 and the spread of the pair biases 0.05, inflated (val)
range_sigma_per_m: 0.003  # m/m, std growing with distance: sqrt(sigma^2 + (k d)^2)
range_bias: 0.1           # m, subtracted from every range (the simulator's mean pair bias)
learn_bias: true          # with range_noise=learned: fit the constant bias too (else 0)
pair_bias: null           # mean | median: ranges minus a per tag-anchor pair bias fitted on data.train (ESKF-calib)
gate_prob: 0.99           # chi-square (1 dof) gate per range on its normalized innovation; null: off
huber: 1.5                # Huber threshold on the normalized innovation; null: Gaussian update
update: batch             # batch (gate at the prior, one information-form fusion) | sequential
init:
  window: 0.8             # s of ULS solutions (and IMU) before the filter starts
  min_frames: 5           # valid ULS solutions needed in the window
  static_accel_std: 0.1   # m/s^2 and ...
  static_gyro_std: 0.01   # rad/s: per-axis stds below which the window counts as static
  pos_sigma_floor: 0.1    # m
  vel_sigma_static: 0.05  # m/s
  vel_sigma_moving: 0.5   # m/s
  tilt_sigma_static: 0.02 # rad
  tilt_sigma_moving: 0.1  # rad
  yaw_sigma_floor: 0.05   # rad
  reinit_pos_sigma: 0.3   # m, after a restart from ULS
  reinit_vel_sigma: 1.0   # m/s
reinit_after: 2.0         # s with every range rejected (lock-out): restart from ULS
min_ranges_lockout: 4     # ranges a step needs to count towards a lock-out
planar_sigma: 0.01        # m, known-height pseudo-measurement of planar sequences
uls_hold_s: 0.25          # s: asynchronous ranges: ULS starts from each pair's latest range this old at most
uls:                      # the ULS solver that initialises (nrio.baselines.uls.ULS options)
  residual: range
  max_dop: 100.0
  max_residual: 1.0
