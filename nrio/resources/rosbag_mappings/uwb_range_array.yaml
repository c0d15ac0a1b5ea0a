# Array UWB messages (the Decawave / Qorvo layout): one ranging round per message, the i-th
# distance to the i-th anchor id.
#
#   /uwb/ranges  uwb_msgs/UwbRangeArray  (definition below)
#       header.stamp      time of the round: all its ranges form one step
#       tag_id            the ranging tag (string)
#       anchor_ids[]      the anchors ranged (strings)
#       distances[]       metres, one per anchor id (0 or NaN: no measurement, dropped)
#       anchor_positions[]  each anchor's position in the world frame (geometry_msgs/Point);
#                         anchors.csv holds the median of each anchor's reported positions
#   /imu/data    sensor_msgs/Imu  linear_acceleration, angular_velocity
#
# Ground truth: pass --groundtruth TOPIC (PoseStamped, PoseWithCovarianceStamped,
# TransformStamped or Odometry) or --groundtruth FILE.tum. Lever arms: one tag at the body
# origin unless a copy of this file lists them under tags: (tag id -> [x, y, z]).
ranges:
  - topic: /uwb/ranges
    kind: array
    tag_id: tag_id
    anchor_id: anchor_ids
    range: distances
    anchor_position: anchor_positions
imu: /imu/data
msg_types:
  uwb_msgs/msg/UwbRangeArray: |
    # One ranging round of a tag: the distances to several anchors.
    std_msgs/Header header
    string tag_id
    string[] anchor_ids
    float64[] distances
    geometry_msgs/Point[] anchor_positions
