# robot_localization's own test bag (test1): a Clearpath Husky, odometry twist + IMU.
# The bag has no tf for the IMU; robot_localization's test publishes base_link -> imu_link
# as translation (0, -0.3, 0.52), yaw -pi/2, pitch 0, roll +pi/2 (ZYX: "the IMU was rotated
# +90 deg about X, then -90 deg about Z"). Sensor mounting belongs in the robot profile.
robot:
  imu:
    frame_id: imu_link
    x: 0.0
    y: -0.3
    z: 0.52
    roll: 1.5707963267948966
    pitch: 0.0
    yaw: -1.5707963267948966
odometry:
  source: twist
