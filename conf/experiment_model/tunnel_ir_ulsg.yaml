# @package _global_
# experiment=tunnel, model=ir_ulsg (applied after the experiment; the command line wins): the
# heading held by the ranges (the lever-arm yaw step, fusion.py), the learned gyro correction
# kept, and the body node given one Gauss-Newton update of the prior by the step's ranges
# (fusion.py, prior_gn_step). Decided on the 12-flight tunnel's 8 decision flights, rule 19 of
# docs/results/log/decisions-2026-12-14b.md: IR-ULSG mean xyz 0.669 -> 0.626 m, missing-anchor
# windows 1.284 -> 1.187 m, rotation RMSE 30-95 -> 9 deg; docs/results/log/decisions-2026-12-18a.md (against
# session 14's runs of the default then: 0.709 m): 0.546 m, missing-anchor windows 1.486 ->
# 1.053 m, normal 0.517 -> 0.444 m (the longest recovery 1.6-2.5 -> 3.3-8.0 s). The weights'
# moving average validated and kept (docs/training.md): docs/results/log/decisions-2026-12-21.md, mean xyz 0.546
# -> 0.539 m, missing-anchor windows 1.053 -> 1.036 m, longest recovery 3.3-8.0 -> 1.0 s.
model:
  rotation_correction: ${oc.select:ir_rotation_correction,ranging}
  prior_gn_step: true
callbacks:
  ema:
    decay: 0.98   # a time constant of 50 optimiser steps, about 3 of the tunnel's 20 epochs
