# @package _global_
# The paper's indoor scene (planar UWB, CUHK-SZ): train fast + slow, test mid. No IMU, so the
# variants are UG and ULSG (`experiment=indoor model=ug|ulsg`).
defaults:
  - override /data: indoor
windows:
  window: 32        # 0.32 s of 100 Hz steps per training window
  stride: 16
  batch_size: 32
  val_window: 500   # 5 s validation windows: close to the online test, still batched
trainer:
  max_epochs: 10
# Every range the models read (their ULS prior too) minus a constant bias per tag-anchor pair
# fitted on the train tracks against ground truth (docs/training.md; why:
# docs/results/log/indoor-ulsg.md). The Localizer needs the tag and anchor ids to apply it.
range_bias: mean
module:
  # Start windows with heading errors so that the model learns to fix them (why 30 degrees:
  # docs/results/log/heading.md; measured with bench/recovery.py).
  init_yaw_sigma_deg: 30.0
model:
  length_scale: 3.0          # metres: the anchors span ~7 m x 6 m
  prior_residual: true       # per-measurement residual + direction at the prior (measurement.py)
  ls_rotation: true          # ULSG also sees the ULS heading (UG has no ULS input)
