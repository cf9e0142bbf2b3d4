format_version: 1
label: reverse
controller: truth
direction: null
start_pose:
- 18.5
- 10.5
- 3.141592653589793
start_stamp_ns: 1700000000000000000
duration_s: 169.38500000000002
distance_m: 61.08297767489288
errors:
  E_d: 1.0
  E_b: 1.0
  k_r: 1.0e-05
  k_l: 1.0e-05
true_robot:
  wheel_diameter_left: 0.15
  wheel_diameter_right: 0.15
  wheelbase: 0.34
laser:
  sigma: 0.01
  beams: 180
  range_max: 12.0
  dropout: 0.0
imu:
  gyro_bias: 0.001
  gyro_noise: 0.002
events: []
final_true_pose:
- 9.499996941937045
- 10.501784912848061
- -3.1358790161446555
final_odometry_pose:
- 8.349628740550017
- 0.23208088534731355
- -0.04383124515971115
return_error:
- 0.650374317512938
- -0.23386579819537337
return_error_measured:
- 0.6518009137468663
- -0.23754857971100998
scenario: office
run: 1
seed:
- 0
- 1
format: mcap
log: log.mcap
nominal_robot:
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
