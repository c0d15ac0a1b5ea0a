# IR-UG: UG whose prior is the previous estimate (+) the IMU network's pose delta, with the
# inertial features on the body node (needs IMU data).
defaults:
  - ug
  - components/inertial@inertial: ir
  - _self_
name: ir_ug
velocity_gain: 0.2   # initial gain of the velocity correction (learned; see fusion.py)
