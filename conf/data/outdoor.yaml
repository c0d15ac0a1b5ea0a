# `data=outdoor`: the simulated outdoor scene (an alias of data=sim_outdoor).
defaults:
  - sim_outdoor
  - _self_
