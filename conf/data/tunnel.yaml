# `data=tunnel`: the simulated tunnel scene (an alias of data=sim_tunnel).
defaults:
  - sim_tunnel
  - _self_
