# @package _global_
# experiment=tunnel, model=ir_ug (applied after the experiment; the command line wins): the
# heading held by the ranges (the lever-arm yaw step, fusion.py), the learned gyro correction
# kept. Decided on the tunnel's 8 decision flights, rule 19 of
# docs/results/log/decisions-2026-12-14b.md: no seed loses its heading any more (rotation RMSE
# 9-10 deg; worst seed's xyz 3.194 -> 1.155 m, mean 1.490 -> 0.844 m), but the two seeds that
# held it with the graph's rotation were better (0.691 / 0.583 m against 0.513 / 0.863 / 1.155).
model:
  rotation_correction: ${oc.select:ir_rotation_correction,ranging}
