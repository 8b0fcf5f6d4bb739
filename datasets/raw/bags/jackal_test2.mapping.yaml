# Jackal robot, 61 s at 50 Hz: wheel-odometry velocities -> IMU response.
description: Jackal robot (robot_localization test2.bag); odometry velocities -> IMU yaw rate and acceleration
clock: header  # the odometry is logged in batches: receive times repeat
history: {u: 2, y: 2}
test_fraction: 0.3
channels:
  u.v_forward: {topic: /jackal_velocity_controller/odom, field: twist.twist.linear.x, unit: m/s}
  u.w_odom: {topic: /jackal_velocity_controller/odom, field: twist.twist.angular.z, unit: rad/s}
  y.yaw_rate: {topic: /imu/data, field: angular_velocity.z, unit: rad/s}
  y.accel_x: {topic: /imu/data, field: linear_acceleration.x, unit: m/s^2}
