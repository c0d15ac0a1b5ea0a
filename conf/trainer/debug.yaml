# A tiny run for tests and smoke checks: 1 epoch, 2 batches.
defaults:
  - cpu
  - _self_
max_epochs: 1
limit_train_batches: 2
limit_val_batches: 1
log_every_n_steps: 1
enable_progress_bar: false
