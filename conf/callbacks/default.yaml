checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  monitor: val/ape_xy_rmse
  mode: min
  save_last: true
  save_top_k: 1
  filename: best
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
progress:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar   # behaves in log files (Rich does not)
  refresh_rate: 10
summary:
  _target_: nrio.training.callbacks.EpochSummary
