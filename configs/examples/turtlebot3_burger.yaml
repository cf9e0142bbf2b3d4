# Robot profile for a TurtleBot3 Burger (ROBOTIS) with its LDS-01 laser, from the published
# specifications (not fitted; calibrate it with `loctool calibrate odometry` once you have logs):
# - wheels: radius 0.033 m, separation 0.160 m (ROBOTIS-GIT/turtlebot3,
#   turtlebot3_node/param/burger.yaml); Dynamixel XL430 encoders, 4096 ticks per turn;
# - laser: base_link -> base_scan at (-0.032, 0, 0.172) m (turtlebot3_description,
#   urdf/turtlebot3_burger.urdf); a log with /tf_static for it uses that instead;
# - LDS-01 range accuracy ±15 mm up to 0.5 m, ±5 % to 3.5 m (ROBOTIS e-Manual, LDS-01
#   specifications): sigma_range 0.015 m near walls; k_r, k_l stay the defaults (unpublished).
robot:
  wheel_diameter_left: 0.066
  wheel_diameter_right: 0.066
  wheelbase: 0.160
  encoder_ticks_per_rev: 4096
  base_frame: base_link
  laser:
    frame_id: base_scan
    x: -0.032
    y: 0.0
    z: 0.172
lines:
  sigma_range: 0.015
