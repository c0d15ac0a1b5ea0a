# @package _global_
# A tiny run for tests and smoke checks (applied after the experiment): 1 epoch of 2 batches,
# short validation and test slices.
defaults:
  - override /trainer: debug
  - override /logger: none
trainer:
  max_epochs: 1
  limit_train_batches: 2
  limit_val_batches: 1
windows:
  window: 4
  stride: 64
  batch_size: 4
  val_window: 8
model:
  graph_net:
    hidden: 16
    heads: 2
