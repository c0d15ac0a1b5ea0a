# nrio-eval: run a classical method on a dataset and write metrics.json + TUM trajectories.
defaults:
  - data: indoor
  - method: uls
  - _self_

splits: [val, test]   # splits to evaluate (the method is fitted on data.train if it needs it)
threads: null         # torch intra-op threads (null: torch's default)

hydra:
  run:
    dir: outputs/eval/${method.name}/${now:%Y-%m-%d_%H-%M-%S-%f}
  sweep:
    dir: multirun/eval/${now:%Y-%m-%d_%H-%M-%S-%f}
    subdir: ${hydra.job.override_dirname}
  job:
    name: eval        # the run log is eval.log
    chdir: false
