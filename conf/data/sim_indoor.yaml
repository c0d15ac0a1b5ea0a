# The simulated indoor scene (conf/scene/indoor.yaml), generated on first use and cached in
# $NRIO_CACHE_DIR/sim (docs/simulator.md). Train/val/test come from different seeds.
defaults:
  - folder
  - _self_
root: ${nrio.sim:indoor,0}
train: ${nrio.sim_split:indoor,train}
val: ${nrio.sim_split:indoor,val}
test: ${nrio.sim_split:indoor,test}
