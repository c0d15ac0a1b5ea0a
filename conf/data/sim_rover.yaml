# The simulated rover scene (conf/scene/rover.yaml), generated on first use and cached in
# $NRIO_CACHE_DIR/sim (docs/simulator.md): one tag ranging its anchors round-robin, each flight
# over its own anchor layout. test: the flights whose anchor layouts are never seen in training
# (as are val's); data=sim_rover_seen tests on flights over the train flights' layouts instead.
defaults:
  - folder
  - _self_
root: ${nrio.sim:rover,0}
train: ${nrio.sim_split:rover,train}
val: ${nrio.sim_split:rover,val}
test: ${nrio.sim_split:rover,test}
# The ranges arrive one at a time (6-12 Hz per anchor): assemble steps at 10 Hz from each
# anchor's latest range (at most resample_max_age_s old, above one polling cycle of 8 anchors).
resample_hz: 10.0
resample_max_age_s: 0.25
