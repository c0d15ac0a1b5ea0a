# IR: the IMU network (1D-CNN over the step's IMU samples -> 2-layer GRU -> MLP heads for the
# pose delta in W and the inertial features). A partial: RangingOdometry builds it.
_target_: nrio.models.inertial.InertialNet
_partial_: true
feat_dim: 16        # inertial features concatenated to the graph's body node
channels: 32        # 1D-CNN channels (2 layers)
kernel: 3
hidden: 64          # GRU hidden size
gru_layers: 2       # the paper: a two-layer GRU
gravity: 9.81       # m/s^2, removed along W's z
accel_scale: 1.0    # m/s^2 per input unit
gyro_scale: 1.0     # rad/s per input unit
vel_scale: 1.0      # m/s per input unit
delta_scale: 0.05   # m (rad) per unit of the network's correction of the kinematic delta
