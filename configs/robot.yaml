# Robot profile: wheel geometry, odometry error constants, sensor mountings.
# Calibration (`loctool calibrate`) writes a fragment of this file; apply it with --config.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
robot:
  wheel_diameter_left: 0.15  # left wheel diameter D_L [m]
  wheel_diameter_right: 0.15  # right wheel diameter D_R [m]
  wheelbase: 0.34  # distance b between the wheel contact points [m]
  encoder_ticks_per_rev: 4096  # encoder resolution [ticks/rev]
  odometry_wheel_diameter: null  # the wheel diameter the log's odometry poses or twists were computed with (the robot's own value; calibrate odometry --reference writes it): they are rescaled to wheel_diameter_left/right; null: taken as they are [m]
  odometry_wheelbase: null  # the wheelbase the log's odometry was computed with: its turns are rescaled to wheelbase; null: taken as they are [m]
  k_r: 1.0e-05  # non-systematic error constant of the right wheel: var(ds_r) = k_r*|ds_r| [m]
  k_l: 1.0e-05  # non-systematic error constant of the left wheel: var(ds_l) = k_l*|ds_l| [m]
  left_wheel_joint: wheel_left_joint  # JointState name of the left wheel
  right_wheel_joint: wheel_right_joint  # JointState name of the right wheel
  base_frame: base_link  # frame id of the robot body
  laser:  # laser mounting, used when the log has no /tf_static for it
    frame_id: laser  # frame id of the sensor
    x: 0.1  # position along base_link x [m]
    y: 0.0  # position along base_link y [m]
    z: 0.2  # position along base_link z [m]
    roll: 0.0  # rotation about x (applied last) [rad]
    pitch: 0.0  # rotation about y [rad]
    yaw: 0.0  # rotation about z (applied first) [rad]
  imu:  # IMU mounting, used when the log has no /tf_static for it
    frame_id: imu_link  # frame id of the sensor
    x: 0.0  # position along base_link x [m]
    y: 0.0  # position along base_link y [m]
    z: 0.0  # position along base_link z [m]
    roll: 0.0  # rotation about x (applied last) [rad]
    pitch: 0.0  # rotation about y [rad]
    yaw: 0.0  # rotation about z (applied first) [rad]
