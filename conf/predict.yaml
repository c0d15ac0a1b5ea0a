# nrio-predict ckpt=PATH data.root=DIR data.test=[seq,...]: run a trained model online over
# sequences in the generic format (ground truth optional: metrics only where it is present).
defaults:
  - data: folder
  - _self_

ckpt: ???            # a checkpoint of nrio-train (checkpoints/best.ckpt), or pretrained:indoor_ug|indoor_ulsg
splits: [test]       # which of data.train / data.val / data.test to run on
threads: 1           # one step at a time is latency-bound: one thread is fastest
rotation_correction: null  # IR variants: graph | ranging (null: as trained; fusion.py)
data:
  train: []
  val: []

hydra:
  run:
    dir: outputs/predict/${now:%Y-%m-%d_%H-%M-%S-%f}
  job:
    name: predict     # the run log is predict.log
    chdir: false
