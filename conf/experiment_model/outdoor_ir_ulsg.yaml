# @package _global_
# experiment=outdoor, model=ir_ulsg (applied after the experiment; the command line wins):
# the heading held by the ranges (the lever-arm yaw step, fusion.py) and the ranges corrected
# per tag-anchor pair (fitted on train). Decided on the 8 outdoor decision flights, rules 15
# and 17 of docs/results/decision_rules_session9.md / _session10.md: IR-ULSG mean xyz 0.319 m
# (the paper's graph rotation, raw ranges) -> 0.269 (yaw step) -> 0.267 m (both); IR-UG lost
# with the yaw step (0.380 -> 0.435 m), so it keeps the graph's rotation.
range_bias: mean
model:
  rotation_correction: ${oc.select:ir_rotation_correction,ranging}
