# IR-ULSG: the paper's full model: IR-UG with the least-squares x, y (in N) on the body node.
defaults:
  - ir_ug
  - _self_
name: ir_ulsg
use_ls: true
