# evo's tf_example bag (ROS1 and ROS2 sqlite3): the odom -> base_footprint transform at 10 Hz.
channels:
  y.x: {topic: /tf, field: "transforms[child_frame_id=base_footprint].transform.translation.x", unit: m}
  y.y: {topic: /tf, field: "transforms[child_frame_id=base_footprint].transform.translation.y", unit: m}
  y.qz: {topic: /tf, field: "transforms[child_frame_id=base_footprint].transform.rotation.z", unit: "1"}
  y.qw: {topic: /tf, field: "transforms[child_frame_id=base_footprint].transform.rotation.w", unit: "1"}
