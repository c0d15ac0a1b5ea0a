# ESKF-calib: the ESKF on ranges minus a constant bias per tag-anchor pair fitted on the train
# split (as ULS-calib), its range noise learned on the corrected ranges (docs/eskf.md).
defaults:
  - eskf
  - _self_
name: eskf_calib
range_noise: learned
pair_bias: mean
