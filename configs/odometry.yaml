# `loctool odometry`: dead reckoning with the chapter's error model.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
odometry:
  source: auto  # motion input: wheel encoders, Odometry twist, or Odometry poses (increments taken from them); auto takes the first the log has in that order
  fuse: none  # fuse the IMU (--fuse imu)
  imu_mode: auto  # with --fuse imu: the gyro's yaw rate in a 2D Kalman filter, or the IMU's full orientation in 3D; auto uses the orientation when the IMU has one
  gyro_noise: 0.002  # gyro noise per sample when the Imu message gives no angular velocity covariance [rad/s]
  velocity_noise: 0.01  # 3D mode: body velocity noise density when the twist covariance is empty [m/s/sqrt(Hz)]
  initial_sigma: [0.0, 0.0, 0.0]  # initial pose standard deviations (x, y, theta) [m, m, rad]
  max_gap_s: 1.0  # a gap between inputs longer than this is reported [s]
  ellipse_every_m: 2.0  # odometry.png: a 3-sigma ellipse every this distance [m]
