# The simulated outdoor scene (conf/scene/outdoor.yaml), generated on first use and cached in
# $NRIO_CACHE_DIR/sim (docs/simulator.md). Train/val/test come from different seeds.
defaults:
  - folder
  - _self_
root: ${nrio.sim:outdoor,0}
train: ${nrio.sim_split:outdoor,train}
val: ${nrio.sim_split:outdoor,val}
test: ${nrio.sim_split:outdoor,test}
