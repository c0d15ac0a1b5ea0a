# @package _global_
# The paper's tunnel scene, simulated (docs/simulator.md): 4 tags / 36 anchors along a 330 m
# curved tunnel, ranges within 40 m, NLOS, multipath, anchors switching; the val/test flights
# have 10 s windows with half of the anchors off. Any variant:
#   nrio-train experiment=tunnel model=ug|ulsg|ir_ug|ir_ulsg
defaults:
  - /method@baselines.eskf: eskf   # the classical UWB+IMU peer (docs/eskf.md)
  - /method@baselines.eskf_calib: eskf_calib   # ... on ranges corrected per pair
  - override /data: sim_tunnel
  - override /model: ir_ulsg
# one torch thread: the IR variants' per-step ops are small (timings: docs/training.md, Threads)
threads: 1
windows:
  window: 64         # 6.4 s of 10 Hz steps: long enough for IMU drift to show
  stride: 16
  batch_size: 32
  val_window: 300    # 30 s validation windows (batched)
trainer:
  max_epochs: 20   # why 20: docs/results/log/training-setup.md
module:
  init_pos_sigma: 0.5        # m: start windows off the truth, as a ULS start is
  init_yaw_sigma_deg: 10.0
  init_tilt_sigma_deg: 2.0   # roll/pitch errors (an accelerometer levelling in motion)
  init_uls_prob: 0.3
augment:
  # Anchors fail for seconds at a time in a tunnel (power, network): half of the training windows
  # lose half of their anchors for 3-6 s, half of those down to one or two for 1-3 s (why:
  # docs/results/log/outages.md).
  anchor_outage: {p: 0.5, steps: [30, 60], fraction: 0.5, p_few: 0.5, few_steps: [10, 30]}
prior_uls:
  # ULS frames whose RMS range residual exceeds 0.3 m are invalid for the models (no ULS input
  # to ULSG / IR-ULSG there, no start from them; why: docs/results/log/inputs.md).
  # The ULS baseline keeps conf/method/uls.yaml.
  max_residual: 0.3
# The design every variant shares (recipe=full; recipe=paper resets it). Why: the tunnel
# entries of docs/results/log/ (heading.md, inputs.md, training-setup.md).
model:
  length_scale: 10.0         # metres: the anchors in range span ~40 m around the drone
  prior_residual: true       # per-measurement residual + direction at the prior (measurement.py)
  ls_rotation: true          # ULSG's body node also reads the ULS orientation
  prior_gn_step: true        # the body node reads one Gauss-Newton update of the prior (measurement.py)
ir:                          # the IR variants alone
  rotation_correction: ranging   # the heading held by the lever-arm yaw step (fusion.py)
baselines:
  eskf:
    range_noise: learned     # range noise and bias fitted on data.train (not the simulator's)
  uls_knn: null              # fingerprinting is meaningless along a 330 m tunnel
callbacks:
  checkpoint:
    monitor: val/ape_xyz_rmse  # a 3-D scene: choose the checkpoint on the 3-D error
  ema:
    decay: 0.98   # validate and keep the weights' moving average: a time constant of 50 steps
