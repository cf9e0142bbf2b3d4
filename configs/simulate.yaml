# `loctool simulate`: the simulated robot's true errors, sensors and rates.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
simulate:
  runs: 0  # number of runs; 0 takes the scenario's own
  physics_rate_hz: 200.0  # integration rate of the true motion [Hz]
  odometry_rate_hz: 50.0  # rate of JointState, Odometry and /tf [Hz]
  ground_truth_rate_hz: 50.0  # rate of /ground_truth [Hz]
  start_time_s: 1700000000.0  # stamp of the first message [s]
  compression: none  # chunk compression of MCAP logs (none, zstd, lz4)
  return_position_noise: 0.003  # sigma of the tape measurement of the return position (square path) [m]
  errors:  # true systematic and non-systematic errors
    E_d: 1.0  # true wheel-diameter ratio D_R/D_L
    E_b: 1.0  # true wheelbase / nominal wheelbase
    k_r: 1.0e-05  # true slip constant of the right wheel, var = k_r*|ds_r| [m]
    k_l: 1.0e-05  # true slip constant of the left wheel, var = k_l*|ds_l| [m]
  laser:  # planar laser
    beams: 360  # beams per scan
    fov: 6.283185307179586  # field of view [rad]
    rate_hz: 10.0  # scan rate [Hz]
    range_max: 12.0  # maximum range; beyond it the beam returns +inf [m]
    range_min: 0.05  # minimum range [m]
    sigma: 0.01  # Gaussian range noise sigma_rho [m]
    dropout: 0.0  # probability that a beam returns NaN
    wall_intensity: 100.0  # intensity of a wall return
    beacon_intensity: 1000.0  # intensity of a retro-reflective beacon
  lidar3d:  # spinning 3D LiDAR (3D worlds)
    rings: 16  # laser rings
    elevation_min: -0.2618  # lowest ring's elevation [rad]
    elevation_max: 0.2618  # highest ring's elevation [rad]
    azimuth_steps: 360  # columns per sweep
    rate_hz: 10.0  # sweep rate [Hz]
    height: 0.8  # sensor height above the floor [m]
    range_max: 40.0  # maximum range [m]
    sigma: 0.02  # Gaussian range noise [m]
    frame_id: lidar  # frame id of the LiDAR
  imu:  # IMU
    rate_hz: 100.0  # IMU rate [Hz]
    gyro_noise: 0.002  # gyro white noise per sample [rad/s]
    gyro_bias: 0.001  # constant gyro bias about z [rad/s]
    accel_noise: 0.02  # accelerometer noise per sample [m/s^2]
  motion:  # controller limits
    v_max: 0.4  # maximum forward speed [m/s]
    w_max: 0.8  # maximum turn rate [rad/s]
    accel: 0.5  # forward acceleration limit [m/s^2]
    ang_accel: 1.5  # angular acceleration limit [rad/s^2]
    turn_tolerance: 1.0e-07  # heading error at which a turn on the spot ends (wheel slip keeps a strict one dithering for long: generated worlds use 1e-3) [rad]
  scan_topic: /scan  # LaserScan topic
  odom_topic: /odom  # Odometry topic
  joint_topic: /joint_states  # JointState topic
  imu_topic: /imu  # Imu topic
  ground_truth_topic: /ground_truth  # PoseStamped topic of the true pose
  points_topic: /points  # PointCloud2 topic (3D worlds)
