# ESKF-inst: the ESKF on the installation calibration fitted on the train split (each anchor's
# position and the pair biases, `nrio.lsq.bias.PairBias("installation")`), its range noise
# learned on the corrected ranges: the classical peer of range_bias=installation (docs/eskf.md).
defaults:
  - eskf_calib
  - _self_
name: eskf_inst
pair_bias: installation
