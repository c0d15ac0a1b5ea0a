# @package _global_
# experiment=outdoor, model=ir_ulsg (applied after the experiment; the command line wins):
# the heading held by the ranges (the lever-arm yaw step, fusion.py), the ranges and anchors
# calibrated on train (range_bias=installation: each anchor's position with the pair biases,
# docs/training.md), the graph's translation applied through a learned Kalman-like gain
# (fusion.py, correction_gain), the start's height fused with the train flights' heights
# (fusion.py, start_height_prior), and the body node given one Gauss-Newton update of the
# prior by the step's ranges (fusion.py, prior_gn_step). Decided on the 8 outdoor decision
# flights (docs/results/log/decisions-2026-12-14a.md to
# docs/results/log/decisions-2026-12-18a.md): IR-ULSG mean xyz 0.319 m (the paper's graph rotation, raw ranges) -> 0.269
# (yaw step) -> 0.267 m (ranges corrected per pair); then, re-trained on another machine,
# 0.318 -> 0.293 m with the learned gain -> 0.216 m with the height prior -> 0.196 m with a ULS
# start std of 2 m (30 m out a ULS height is off by more than 1 m) -> 0.200 m compiled -> 0.180
# m with the Gauss-Newton input on calibrated anchors (the calibration alone: 0.201 m). IR-UG
# lost with the yaw step (0.380 -> 0.435 m), so it keeps the graph's rotation.
range_bias: installation
model:
  rotation_correction: ${oc.select:ir_rotation_correction,ranging}
  correction_gain: learned
  start_height_prior: true
  start_pos_sigma: 2.0
  prior_gn_step: true
module:
  # the training step through torch.compile (docs/training.md, Compiling; rule 28 of
  # docs/results/log/decisions-2026-12-17d.md)
  compile: true
