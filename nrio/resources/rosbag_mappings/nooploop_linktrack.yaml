# Nooploop LinkTrack (the nlink_parser driver), node frame 2: one message per ranging round of
# the tag, with a list of nodes (the anchors in range).
#
#   /nlink_linktrack_nodeframe2  nlink_parser/LinktrackNodeframe2
#       (no header)    the bag's receive time is the time of the round; where a variant of
#                      the message has a header, its stamp is used (stamp: auto)
#       id             the tag's id
#       nodes[].id     anchor ids (0, 1, ...)
#       nodes[].dis    metres (0: no measurement, dropped)
#   /imu/data          sensor_msgs/Imu  linear_acceleration, angular_velocity
#
# The node frames carry no anchor positions: pass --anchors FILE (YAML id: [x, y, z] or CSV
# anchor_id,x,y,z). Ground truth: --groundtruth TOPIC or FILE.tum. The definitions below are
# used only where the bag carries none of its own (ROS 1 bags and recent ROS 2 bags do).
ranges:
  - topic: /nlink_linktrack_nodeframe2
    kind: array
    tag_id: id
    anchor_id: nodes.id
    range: nodes.dis
imu: /imu/data
msg_types:
  nlink_parser/msg/LinktrackNode2: |
    uint8 role
    uint8 id
    float32 dis
    float32 fp_rssi
    float32 rx_rssi
  nlink_parser/msg/LinktrackNodeframe2: |
    uint8 role
    uint8 id
    uint32 local_time
    uint32 system_time
    float32 voltage
    float32[3] pos_3d
    float32[3] eop_3d
    float32[3] vel_3d
    float32[3] angle_3d
    float32[4] quaternion
    float32[3] imu_gyro_3d
    float32[3] imu_acc_3d
    LinktrackNode2[] nodes
