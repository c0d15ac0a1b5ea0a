# The paper's indoor dataset (planar UWB, CUHK-SZ, MIT License), embedded in nrio/resources.
# Protocol: train on fast + slow, test on mid; validation = the last 15 % of each training track.
defaults:
  - folder
  - _self_
root: ${nrio.resource:datasets/planar_uwb_cuhksz}
train: ["fast[0:0.85]", "slow[0:0.85]"]
val: ["fast[0.85:1]", "slow[0.85:1]"]
test: [mid]
