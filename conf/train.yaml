# nrio-train: train a model variant, then evaluate it online on val and test next to the
# classical baselines. `nrio-train` alone runs experiment=indoor model=ulsg.
defaults:
  - _self_                               # first: groups and the experiment override it
  - data: indoor
  - model: ulsg
  - loss: combined
  - optimizer: adam
  - scheduler: cosine
  - trainer: cpu
  - logger: tensorboard
  - callbacks: default
  - method@baselines.uls: uls            # classical baselines run in the same table
  - method@baselines.uls_calib: uls_calib
  - method@baselines.uls_knn: uls_knn
  - method@baselines.ekf_cv: ekf_cv       # the UWB-only filter peer
  - experiment: indoor                   # after the baselines: it may switch one off (null)
  # after the experiment: what every variant shares (full: the experiment's own design;
  # paper: the paper's, conf/recipe/paper.yaml); the command line still wins
  - recipe: full
  - sweep: null                          # sweep=optuna_lr_width: an Optuna search (docs/sweeps.md)
  - debug: null                          # debug=smoke: a tiny run (applied last)

seed: 0
recipe: full             # set by the recipe group (conf/recipe/): full | paper
# What the variants with an IMU (ir_ug, ir_ulsg) alone read (conf/model/ir_ug.yaml): a sweep
# over all four variants may set them (ir.rotation_correction=ranging); model.* still wins.
ir:
  rotation_correction: graph   # graph (the paper's) | ranging (fusion.py)
  correction_gain: full        # full (the paper's) | learned (fusion.py)
threads: null            # torch intra-op threads (null: torch's default)
ckpt_path: null          # resume: a checkpoint path, or "last"
windows:                 # the datamodule (datamodules.WindowDataModule)
  window: 16             # steps per training window (K)
  stride: 8              # steps between window starts
  batch_size: 64
  val_window: 64
  num_workers: 0
# mean | median: the models (and their ULS prior) read every range minus a constant bias per
# tag-anchor pair fitted on data.train against ground truth, as ULS-calib does; installation:
# the anchors' positions fitted with the pair biases (docs/training.md, Range calibration);
# the fitted table goes into the checkpoints (nrio-predict, Localizer). null: raw ranges (the
# paper's).
range_bias: null
prior_uls:               # the least-squares prior of ULSG (nrio.lsq.uls.SolverOptions)
  residual: squared
  # also: max_residual, max_dop, min_anchors (frames flagged invalid give no ULS input),
  # side, robust, robust_scale, ...: the fields of SolverOptions
module:                  # nrio.training.module.NRIOModule
  init_pos_sigma: 0.05   # m, noise on the ground-truth start of a training window
  init_yaw_sigma_deg: 3.0
  init_tilt_sigma_deg: 0.0   # roll/pitch noise on the start (6-DoF scenes)
  init_vel_sigma: 0.1    # m/s, noise on the ground-truth start velocity (IR variants)
  init_uls_prob: 0.3     # probability of starting a window from its ULS pose instead
  tbptt: null            # truncated BPTT length in steps (null: whole window)
  compile: false         # the training step through torch.compile (docs/training.md, Compiling)
  compile_backend: inductor
augment:
  anchor_dropout: {p: 0.1, p_measurement: 0.02}
  anchor_outage: null    # multi-second loss of part of the anchors (on in experiment=tunnel)
  range_noise: {sigma: 0.01}
  imu_bias: {accel_sigma: 0.05, gyro_sigma: 0.002}   # per-window IMU bias (IR variants only)
evaluate:
  splits: [val, test]    # online passes after training (baselines: cfg.baselines)
  rotation_correction: null  # IR variants: graph | ranging for these passes (null: as trained)
paths:
  run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: outputs/train/${model.name}/${now:%Y-%m-%d_%H-%M-%S-%f}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    name: train        # the run log is train.log
    chdir: false
