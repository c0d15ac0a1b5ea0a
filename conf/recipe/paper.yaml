# @package _global_
# recipe=paper: the paper's design for every variant of any experiment: raw ranges (nothing
# fitted on ground truth), the ULS x, y alone on ULSG's body node, no inputs computed at the
# prior, the graph's rotation and translation applied whole, every run starting from its ULS
# pose, the paper's loss (lambda_rel * L_rel^W + L_abs^N, lambda_rel = 1) and the last
# weights (no moving average). The scene's scales, training windows, epochs, start noise and
# augmentations stay the experiment's.
recipe: paper
range_bias: null
prior_uls:
  max_residual: 1.0        # solve_poses' default: only grossly wrong frames are invalid
model:
  ls_rotation: false
  prior_residual: false
  prior_gn_step: false
  start_height_prior: false
  start_pos_sigma: 1.0
ir:
  rotation_correction: graph
  correction_gain: full
loss:
  lambda_rel: 1.0
callbacks:
  ema:
    decay: null
