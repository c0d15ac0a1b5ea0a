# @package _global_
# A ground robot with one UWB tag that ranges its 4-8 anchors one at a time (round-robin
# two-way ranging), each flight over an anchor layout of its own (conf/scene/rover.yaml,
# docs/simulator.md). The steps are assembled at 10 Hz from the asynchronous ranges
# (data.resample_hz); val and test fly layouts never seen in training (data=sim_rover_seen:
# test on the train flights' layouts). Any variant:
#   nrio-train experiment=rover model=ug|ulsg|ir_ug|ir_ulsg
defaults:
  - /method@baselines.eskf: eskf   # the classical UWB+IMU peer (docs/eskf.md)
  - override /data: sim_rover
  - override /model: ulsg
threads: 1
# every anchor device keeps its bias in every layout: the models read the ranges less the
# per-pair constants fitted on train, as ULS-calib does
range_bias: mean
windows:
  window: 32         # 3.2 s of 10 Hz steps
  stride: 8
  batch_size: 32
  val_window: 200    # 20 s validation windows (batched)
trainer:
  max_epochs: 15
module:
  init_pos_sigma: 0.3
  init_yaw_sigma_deg: 30.0
  init_tilt_sigma_deg: 2.0
model:
  length_scale: 10.0         # metres: the anchors spread over ~24 m x 24 m
  prior_residual: true
  ls_rotation: false         # one tag: ULS solves no rotation
baselines:
  eskf:
    range_noise: learned     # range noise and bias fitted on data.train (not the simulator's)
  uls_knn: null              # its bias map is over positions of the train layouts
callbacks:
  checkpoint:
    monitor: val/ape_xyz_rmse  # z is solved: choose the checkpoint on the 3-D error
