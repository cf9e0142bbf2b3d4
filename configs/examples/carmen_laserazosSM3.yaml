# Robot profile for the CARMEN log laserazosSM3.log: the MbICP experiment's log (a SICK, 361 beams over 180 deg).
# Fitted from the log itself (its robot's geometry is not published with it):
#   loctool build-map laserazosSM3.log -o MAP        (default profile)
#   loctool calibrate odometry laserazosSM3.log --reference MAP/trajectory.tum -o CAL
# The wheel geometry is relative to odometry_wheel_diameter / odometry_wheelbase, the
# profile's defaults the odometry poses were read with: only the ratios matter. laser.x,
# y place base_link where the robot turns about (what a differential drive's motion
# model needs), std 0.011 m / 0.013 m; 73 windows of 1 m.
# lines.wall_sigma: real walls are no straight lines to within the laser's noise (the
# EKF matched 59 % of the lines on laserazosSM3 without it, NIS 74 times its expectation).
# mcl.slip_share: a real odometry's heavy tail. On fr079 at 183 s the wheels turned 0.6 m
# while the robot stood still (by its SLAM trajectory); with Gaussian motion noise alone
# MCL slid 1 m off and needed a recovery. A tenth of the particles moving with four times
# the translation noise follows such a slip (fr079 5 -> 2 recoveries, fr-clinic 2 -> 0).
# Use: loctool localize LOG --config THIS.yaml ... (and build-map with it too).
robot:
  wheel_diameter_left: 0.13542
  wheel_diameter_right: 0.13516
  wheelbase: 0.33218
  k_r: 0.00145
  k_l: 0.03381
  odometry_wheel_diameter: 0.15
  odometry_wheelbase: 0.34
  laser:
    frame_id: laser
    x: 0.711
    y: -0.011
    z: 0.2
lines:
  wall_sigma: 0.02
mcl:
  slip_share: 0.1
