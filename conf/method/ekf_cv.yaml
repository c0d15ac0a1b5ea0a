# EKF-CV: UWB-only EKF of position and velocity, constant-velocity model (docs/ekf_cv.md).
_target_: nrio.baselines.ekf_cv.EKFCV
name: ekf_cv
accel_sigma: 1.0          # m/s^2/sqrt(Hz): white-acceleration process noise per axis
range_noise: learned      # config (the three range_* keys) | learned (fitted on data.train)
range_sigma: 0.1          # m, range noise std (range_noise=config)
range_sigma_per_m: 0.003  # m/m, std growing with distance: sqrt(sigma^2 + (k d)^2) (config)
range_bias: 0.1           # m, subtracted from every range (config)
learn_bias: true          # with range_noise=learned: fit the constant bias too (else 0)
pair_bias: null           # mean | median: ranges minus a per tag-anchor pair bias fitted on data.train
gate_prob: 0.99           # chi-square (1 dof) gate per range on its normalized innovation; null: off
huber: 1.5                # Huber threshold on the normalized innovation; null: Gaussian update
init:                     # (re)initialisation: multilateration of a window of ranges
  window: 0.5             # s of ranges; the latest of each tag-anchor pair is used
  min_anchors: null       # distinct anchors the window needs; null: 3 planar, 4 otherwise
  max_residual: 0.5       # m, largest RMS range residual of an accepted solution
  max_dop: 10.0           # largest position dilution of precision of an accepted solution
  pos_sigma: 0.3          # m, initial position std added to the solution's own
  vel_sigma: 1.0          # m/s, initial velocity std (the velocity starts at 0)
reinit_after: 2.0         # s of ranges (nearly) all rejected (lock-out): restart from a multilateration
reinit_fraction: 0.9      # the fraction of those seconds' ranges the gate must reject (1: every one)
lever_arm: vertical       # body position = reference point (tags' mean lever arm) minus that lever arm's
                          #   vertical part (vertical; yaw unknown) | minus all of it (identity rotation)
backend: auto             # auto | numba | numpy: what runs the per-range filter loop
