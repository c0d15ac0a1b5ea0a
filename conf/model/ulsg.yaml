# ULSG: UG with the least-squares x, y (in N) on the body node.
defaults:
  - ug
  - _self_
name: ulsg
use_ls: true
