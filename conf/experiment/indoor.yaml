# @package _global_
# The paper's indoor scene (planar UWB, CUHK-SZ): train fast + slow, test mid. No IMU, so the
# variants are UG and ULSG (`experiment=indoor model=ug|ulsg`).
defaults:
  - override /data: indoor
windows:
  window: 16
  stride: 8
  batch_size: 64
trainer:
  max_epochs: 8
model:
  length_scale: 3.0
