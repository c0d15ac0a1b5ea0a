# Per-range UWB messages: one two-way range per message, with the anchor's position.
#
#   /uwb/range  uwb_msgs/UwbRange  (definition below)
#       header.stamp     time of the range (stamp: auto uses it; bag time without a header)
#       tag_id           the ranging tag (string)
#       anchor_id        the anchor (string)
#       range            metres
#       anchor_position  the anchor's position in the world frame (geometry_msgs/Point);
#                        anchors.csv holds the median of each anchor's reported positions
#   /imu/data   sensor_msgs/Imu   linear_acceleration, angular_velocity
#
# Ground truth: pass --groundtruth TOPIC (PoseStamped, PoseWithCovarianceStamped,
# TransformStamped or Odometry) or --groundtruth FILE.tum. Lever arms: one tag at the body
# origin unless a copy of this file lists them under tags: (tag id -> [x, y, z]).
ranges:
  - topic: /uwb/range
    kind: per_range
    tag_id: tag_id
    anchor_id: anchor_id
    range: range
    anchor_position: anchor_position
imu: /imu/data
msg_types:
  uwb_msgs/msg/UwbRange: |
    # One two-way range between a tag and an anchor.
    std_msgs/Header header
    string tag_id
    string anchor_id
    float64 range
    geometry_msgs/Point anchor_position
