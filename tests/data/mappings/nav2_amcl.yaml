# The same bag at the default period: the slowest channel (AMCL at ~1.6 Hz) sets the grid.
clock: header
channels:
  y.amcl_x: {topic: /amcl_pose, field: pose.pose.position.x, unit: m}
  y.odom_x: {topic: /odom, field: pose.pose.position.x, unit: m}
