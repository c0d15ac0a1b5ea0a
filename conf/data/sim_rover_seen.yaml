# The simulated rover scene as conf/data/sim_rover.yaml, tested on the test_seen flights: new
# trajectories over the anchor layouts of the train flights (train_layout_000-003). Compared
# with data=sim_rover (test over layouts never seen in training), it tells whether a model
# learned the layouts or takes any anchors.
defaults:
  - sim_rover
  - _self_
test: ${nrio.sim_split:rover,test_seen}
