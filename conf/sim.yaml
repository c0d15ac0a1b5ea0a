# nrio-sim scene=indoor|outdoor|tunnel|rover seed=0 out=DIR: simulate a scene's train/val/test
# (and test_seen) sequences into DIR (generic format + labels.csv, range_labels.csv,
# imu_bias.csv per sequence; splits.yaml, scene.yaml and scene.png at the top).
# See docs/simulator.md.
defaults:
  - scene: tunnel
  - _self_

seed: 0            # dataset seed: installation (pair biases, survey errors) and every sequence
out: ???           # output directory (required)
plot: true         # write DIR/scene.png
compress: false    # gzip the CSVs
overwrite: false   # replace DIR if it holds another simulated dataset

hydra:
  run:
    dir: outputs/sim/${scene.name}/${now:%Y-%m-%d_%H-%M-%S-%f}
  sweep:
    dir: multirun/sim/${now:%Y-%m-%d_%H-%M-%S-%f}
    subdir: ${hydra.job.override_dirname}
  job:
    name: sim        # the run log is sim.log
    chdir: false
