format_version: 1
label: loop
controller: truth
direction: null
start_pose:
- 1.5
- 1.5
- 0.0
start_stamp_ns: 1700000000000000000
duration_s: 203.595
distance_m: 73.6032768254571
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
- 18.499516143078413
- 6.00000402627148
- 1.570702621612238
final_odometry_pose:
- 17.251625472784944
- 6.8801068818222415
- 1.6886647035111464
return_error:
- -0.2521093297065313
- -2.3801028555507617
return_error_measured:
- -0.24534116720538598
- -2.3803839483395155
scenario: office
run: 0
seed:
- 0
- 0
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
