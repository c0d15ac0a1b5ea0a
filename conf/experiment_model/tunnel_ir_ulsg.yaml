# @package _global_
# experiment=tunnel, model=ir_ulsg (applied after the experiment; the command line wins): the
# heading held by the ranges (the lever-arm yaw step, fusion.py), the learned gyro correction
# kept. Decided on the 12-flight tunnel's 8 decision flights, rule 19 of
# docs/results/decision_rules_session10.md: IR-ULSG mean xyz 0.669 -> 0.626 m, missing-anchor
# windows 1.284 -> 1.187 m, rotation RMSE 30-95 -> 9 deg.
model:
  rotation_correction: ${oc.select:ir_rotation_correction,ranging}
