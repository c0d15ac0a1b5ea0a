# The simulated tunnel scene (conf/scene/tunnel.yaml), generated on first use and cached in
# $NRIO_CACHE_DIR/sim (docs/simulator.md). Train/val/test come from different seeds.
defaults:
  - folder
  - _self_
root: ${nrio.sim:tunnel,0}
train: ${nrio.sim_split:tunnel,train}
val: ${nrio.sim_split:tunnel,val}
test: ${nrio.sim_split:tunnel,test}
