loctool_version: 0.1.0
stage: simulate
command_line:
- loctool
- simulate
- office
- -o
- office
- --force
- --seed
- '0'
- --format
- mcap
- --set
- simulate.compression=zstd
- --set
- simulate.laser.beams=180
- --set
- simulate.laser.rate_hz=5
- --set
- simulate.odometry_rate_hz=20
- --set
- simulate.ground_truth_rate_hz=20
- --set
- simulate.imu.rate_hz=50
config:
  robot:
    wheel_diameter_left: 0.15
    wheel_diameter_right: 0.15
    wheelbase: 0.34
    encoder_ticks_per_rev: 4096
    k_r: 0.0001
    k_l: 0.0001
    left_wheel_joint: wheel_left_joint
    right_wheel_joint: wheel_right_joint
    base_frame: base_link
    laser:
      frame_id: laser
      x: 0.1
      y: 0.0
      z: 0.2
      roll: 0.0
      pitch: 0.0
      yaw: 0.0
    imu:
      frame_id: imu_link
      x: 0.0
      y: 0.0
      z: 0.0
      roll: 0.0
      pitch: 0.0
      yaw: 0.0
  simulate:
    runs: 0
    physics_rate_hz: 200.0
    odometry_rate_hz: 20.0
    ground_truth_rate_hz: 20.0
    start_time_s: 1700000000.0
    compression: zstd
    return_position_noise: 0.003
    errors:
      E_d: 1.0
      E_b: 1.0
      k_r: 1.0e-05
      k_l: 1.0e-05
    laser:
      beams: 180
      fov: 6.283185307179586
      rate_hz: 5.0
      range_max: 12.0
      range_min: 0.05
      sigma: 0.01
      dropout: 0.0
      wall_intensity: 100.0
      beacon_intensity: 1000.0
    lidar3d:
      rings: 16
      elevation_min: -0.2618
      elevation_max: 0.2618
      azimuth_steps: 360
      rate_hz: 10.0
      height: 0.8
      range_max: 40.0
      sigma: 0.02
      frame_id: lidar
    imu:
      rate_hz: 50.0
      gyro_noise: 0.002
      gyro_bias: 0.001
      accel_noise: 0.02
    motion:
      v_max: 0.4
      w_max: 0.8
      accel: 0.5
      ang_accel: 1.5
    scan_topic: /scan
    odom_topic: /odom
    joint_topic: /joint_states
    imu_topic: /imu
    ground_truth_topic: /ground_truth
    points_topic: /points
inputs: []
seed: 0
start_time: '2026-12-13T22:53:20+00:00'
wall_time_s: 3.769671
python_version: 3.11.7
numpy_version: 2.4.6
