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
  # 20 epochs (was 10): at 10 the train loss was still falling and the val error moved by 2x
  # between the last epochs (IR-ULSG seed 0, ls_rotation off, a99b079: val xy 0.27 / 0.56 /
  # 0.69 / 0.29 m at epochs 7-10); outdoors 10 -> 30 epochs took IR-ULSG's val xyz from 0.248
  # to 0.180 m. Sweep at 20 epochs: README, docs/results/tunnel_ep20/.
  max_epochs: 20
module:
  init_pos_sigma: 0.5        # m: start windows off the truth, as a ULS start is
  init_yaw_sigma_deg: 10.0
  init_tilt_sigma_deg: 2.0   # roll/pitch errors (an accelerometer levelling in motion)
  init_uls_prob: 0.3
augment:
  # Anchors fail for seconds at a time in a tunnel (power, network): half of the training windows
  # lose half of their anchors for 3-6 s, half of those down to one or two for 1-3 s. The scene's
  # windows last 10 s (3 s with 1-2 anchors) and in sparse stretches leave 1-2 for all of it;
  # 2-5 s outages with 0.5-1.5 s of 1-2 anchors (until session 8) let the IR variants' error grow
  # to metres there. Decided on 8 val flights no run had seen (rule 10 of
  # docs/results/log/decisions-2026-12-13c.md: IR-ULSG's mean xyz in the missing-anchor windows
  # 1.950 -> 1.284 m, mean xyz 0.846 -> 0.669 m).
  anchor_outage: {p: 0.5, steps: [30, 60], fraction: 0.5, p_few: 0.5, few_steps: [10, 30]}
prior_uls:
  # ULS frames whose RMS range residual exceeds 0.3 m are invalid for the models (no ULS input
  # to ULSG / IR-ULSG there, no start from them): in the tunnel the residual tells the good ULS
  # frames from the bad ones (val: xy error 0.18 m in its lowest quartile, 1.2 m in the top
  # one), and 1.0 m let poor ULS into the network (val xyz over 3 seeds: ULSG 0.79 -> 0.59 m,
  # IR-ULSG 2.92 -> 0.60 m; docs/results/README.md). The ULS baseline keeps conf/method/uls.yaml.
  max_residual: 0.3
# The design every variant shares (recipe=full; recipe=paper resets it). Why: the tunnel
# entries of docs/results/log/ (decisions-2026-12-14b.md, decisions-2026-12-18a.md,
# decisions-2026-12-21.md).
model:
  length_scale: 10.0         # metres: the anchors in range span ~40 m around the drone
  prior_residual: true       # per-measurement residual + direction at the prior (measurement.py)
  ls_rotation: true          # ULSG's body node also reads the ULS orientation
  prior_gn_step: true        # the body node reads one Gauss-Newton update of the prior (measurement.py)
ir:                          # the IR variants alone
  rotation_correction: ranging   # the heading held by the lever-arm yaw step (filter.py)
baselines:
  eskf:
    range_noise: learned     # range noise and bias fitted on data.train (not the simulator's)
  uls_knn: null              # fingerprinting is meaningless along a 330 m tunnel
callbacks:
  checkpoint:
    monitor: val/ape_xyz_rmse  # a 3-D scene: choose the checkpoint on the 3-D error
  ema:
    decay: 0.98   # validate and keep the weights' moving average: a time constant of 50 steps
