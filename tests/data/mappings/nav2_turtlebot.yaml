# evo's Nav2 TurtleBot mcap: odometry twist as inputs; odometry, TF and AMCL poses as outputs.
# Topics run at 27 and 10 Hz, and /odom pauses for 2 s several times. The recorder logged
# /odom in batches (receive times repeat), so time comes from the stamps (simulation clock).
period: 0.05
max_gap: 1.0
clock: header
channels:
  u.v: {topic: /odom, field: twist.twist.linear.x, unit: m/s}
  u.w: {topic: /odom, field: twist.twist.angular.z, unit: rad/s}
  y.x: {topic: /odom, field: pose.pose.position.x, unit: m}
  y.y: {topic: /odom, field: pose.pose.position.y, unit: m}
  y.map_odom_x:
    topic: /tf
    field: "transforms[child_frame_id=odom].transform.translation.x"
    stamp: "transforms[child_frame_id=odom].header.stamp"
    unit: m
  y.left_wheel_qz:
    topic: /tf
    field: "transforms[child_frame_id=left_wheel].transform.rotation.z"
    stamp: "transforms[child_frame_id=left_wheel].header.stamp"
    unit: "1"
