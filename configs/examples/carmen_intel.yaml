# Robot profile for the CARMEN log intel.clf.bz2: Intel Research Lab, Seattle (a SICK LMS of 180 beams).
# Fitted from the log itself (its robot's geometry is not published with it):
#   loctool build-map intel.clf.bz2 -o MAP        (default profile)
#   loctool calibrate odometry intel.clf.bz2 --reference MAP/trajectory.tum -o CAL
# The wheel geometry is relative to odometry_wheel_diameter / odometry_wheelbase, the
# profile's defaults the odometry poses were read with: only the ratios matter. laser.x,
# y place base_link where the robot turns about (what a differential drive's motion
# model needs), std 0.001 m / 0.001 m; 656 windows of 1 m.
# lines.wall_sigma: real walls are no straight lines to within the laser's noise (the
# EKF matched 59 % of the lines on laserazosSM3 without it, NIS 74 times its expectation).
# mcl.slip_share: a real odometry's heavy tail. On fr079 at 183 s the wheels turned 0.6 m
# while the robot stood still (by its SLAM trajectory); with Gaussian motion noise alone
# MCL slid 1 m off and needed a recovery. A tenth of the particles moving with four times
# the translation noise follows such a slip (fr079 5 -> 2 recoveries, fr-clinic 2 -> 0).
# Use: loctool localize LOG --config THIS.yaml ... (and build-map with it too).
robot:
  wheel_diameter_left: 0.1427
  wheel_diameter_right: 0.14567
  wheelbase: 0.33526
  k_r: 0.00108
  k_l: 0.00112
  odometry_wheel_diameter: 0.15
  odometry_wheelbase: 0.34
  laser:
    frame_id: laser
    x: 0.095
    y: 0.004
    z: 0.2
lines:
  wall_sigma: 0.02
mcl:
  slip_share: 0.1
