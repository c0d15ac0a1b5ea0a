# @package _global_
# The paper's outdoor scene, simulated (docs/simulator.md): 4 tags / 4 anchors on a 10 m x 4 m
# rectangle, flights from ~30 m outside the anchors' hull into it. Any variant:
#   nrio-train experiment=outdoor model=ug|ulsg|ir_ug|ir_ulsg
defaults:
  - /method@baselines.eskf: eskf   # the classical UWB+IMU peer (docs/eskf.md)
  - /method@baselines.eskf_calib: eskf_calib   # ... on ranges corrected per pair
  - /method@baselines.eskf_inst: eskf_inst     # ... and on anchors moved where train fits them
  - override /data: sim_outdoor
  - override /model: ir_ulsg
# one torch thread: the IR variants' per-step ops are small (timings: docs/training.md, Threads)
threads: 1
windows:
  window: 64         # 3.2 s of 20 Hz steps: long enough for IMU drift to show
  stride: 16
  batch_size: 32
  val_window: 400    # 20 s validation windows (batched)
trainer:
  max_epochs: 30   # why 30: docs/results/log/training-setup.md
module:
  compile: true              # the training step through torch.compile (docs/training.md)
  init_pos_sigma: 0.5
  init_yaw_sigma_deg: 10.0
  init_tilt_sigma_deg: 2.0
  init_uls_prob: 0.3
# The design every variant shares (recipe=full; recipe=paper resets it). Why: the outdoor
# entries of docs/results/log/ (heading.md, calibration.md, gain.md, height.md, inputs.md,
# training-setup.md).
# Ranges and anchors calibrated on train: each anchor's position with the pair biases
# (docs/training.md, Range calibration).
range_bias: installation
model:
  length_scale: 5.0          # metres: the anchor rectangle is 10 m x 4 m
  prior_residual: true       # per-measurement residual + direction at the prior (measurement.py)
  ls_rotation: true          # ULSG's body node also reads the ULS orientation
  prior_gn_step: true        # the body node reads one Gauss-Newton update of the prior (measurement.py)
  start_height_prior: true   # the start's height fused with the train flights' heights
  start_pos_sigma: 2.0       # m, std of a ULS start (30 m out its height is off by > 1 m)
ir:                          # the IR variants alone
  rotation_correction: ranging   # the heading held by the lever-arm yaw step (fusion.py)
  correction_gain: learned       # the graph's translation through a learned Kalman-like gain
baselines:
  eskf:
    range_noise: learned     # range noise and bias fitted on data.train (not the simulator's)
  uls_knn: null
callbacks:
  checkpoint:
    monitor: val/ape_xyz_rmse  # a 3-D scene: choose the checkpoint on the 3-D error
