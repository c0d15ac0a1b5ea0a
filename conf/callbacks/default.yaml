checkpoint:              # first: trainer.checkpoint_callback, whose best model nrio-train evaluates
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  monitor: val/ape_xy_rmse
  mode: min
  save_last: false       # last.ckpt is last_checkpoint's (Lightning >= 2.6 writes a save_last
  save_top_k: 1          # copy only when a best one is written: stale for a resume)
  filename: best
last_checkpoint:         # checkpoints/last.ckpt after every epoch's validation (ckpt_path=last)
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  save_top_k: 1          # no monitor: the newest only, overwritten in place
  save_last: false
  filename: last
  enable_version_counter: false
step_checkpoint:         # checkpoints/step.ckpt every N optimiser steps: a killed run loses < N
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  every_n_train_steps: 200
  save_top_k: 1          # no monitor: the newest only, overwritten in place
  save_last: false
  filename: step
  enable_version_counter: false
rng_state:               # torch/numpy/python RNG states in every checkpoint (docs/training.md)
  _target_: nrio.training.resume.RNGStateCallback
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
progress:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar   # behaves in log files (Rich does not)
  refresh_rate: 10
divergence:              # stops a run whose val error stays > factor x its best (nrio/training/callbacks.py)
  _target_: nrio.training.callbacks.DivergenceStop
  monitor: ${callbacks.checkpoint.monitor}
  factor: 10.0
  patience: 3
ema:                     # the weights' moving average, validated and checkpointed (docs/training.md)
  _target_: nrio.training.callbacks.weight_ema
  decay: null            # null: off; e.g. 0.98 (a time constant of 50 optimiser steps)
  start_step: 0
summary:
  _target_: nrio.training.callbacks.EpochSummary
