# @package _global_
# Optuna (TPE) search over the learning rate and the graph network's width, minimising the
# model's validation APE (never the test split):
#   nrio-train -m sweep=optuna_lr_width experiment=tunnel model=ulsg
#   nrio-train -m sweep=optuna_lr_width hydra.sweeper.n_trials=40 hydra.sweeper.n_jobs=2 \
#       hydra/launcher=joblib hydra.launcher.n_jobs=2
# Needs the `sweep` extra (pip install -e '.[sweep]'); see docs/sweeps.md. Trials are run
# directories of the sweep like any other: nrio-compare reads them (one row per lr/width).
defaults:
  - override /hydra/sweeper: optuna

# The metrics.json key whose value each run returns to the sweeper.
optimized_metric: ${model.name}/val/ape_xy_rmse

hydra:
  sweeper:
    sampler:
      seed: 0              # the sampler's seed (the runs keep their own `seed`)
    direction: minimize
    study_name: ${model.name}_lr_width
    storage: null          # e.g. sqlite:///optuna.db to resume or inspect the study
    n_trials: 20
    n_jobs: 1              # trials launched at once (with hydra/launcher=joblib: in parallel)
    max_failure_rate: 0.25 # a failed trial (diverged, out of memory) does not stop the study
    params:
      optimizer.lr: tag(log, interval(1e-4, 3e-3))
      model.graph_net.hidden: choice(32, 64, 128)   # divisible by graph_net.heads (4)
