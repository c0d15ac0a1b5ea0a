# UG: the UWB graph network alone; its prior is its own previous estimate.
defaults:
  - components/graph_net@graph_net: gat
  - _self_
_target_: nrio.models.fusion.RangingOdometry
name: ug
frame: nominal         # nominal (the paper's) | world: the frame the graph and the absolute loss work in
use_ls: false          # ULSG: add the ULS x, y in N to the body node
ls_rotation: false     # with use_ls: also the ULS orientation in N (not in the paper)
prior_residual: false  # add (range predicted from the prior - measured range) to anchor nodes
# add to the body node the position step (and its variance) of one Gauss-Newton update of the
# prior by the step's ranges (measurement.py); range std, Huber threshold and, without the learned
# gain, the prior's std (m)
prior_gn_step: false
gn_range_sigma: 0.1
gn_huber: 0.3
gn_prior_sigma: 0.3
length_scale: 1.0      # metres per network length unit (set per scene by the experiment)
residual_scale: 0.1    # metres per unit of the residual-like inputs
graph_layout: dense    # dense | padded | sparse: how step graphs reach the GAT (speed only; measurement.py)
# true: the start's height is fused with the train flights' heights (mean, std; fitted by
# nrio-train, carried in the checkpoint; fusion.py); a ULS height far out is metres off
start_height_prior: false
rotation_correction: graph  # graph | ranging (IR variants: a yaw step from the tags' lever arms; fusion.py)
