# ULS-calib: ULS on ranges minus a constant bias per tag-anchor pair fitted on the train split.
# residual and bias_estimator were chosen on the indoor validation split (never on test).
defaults:
  - uls
  - _self_
_target_: nrio.baselines.uls.ULSCalib
name: uls_calib
residual: range
bias_estimator: mean   # mean | median of the training range errors per pair
