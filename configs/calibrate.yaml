# `loctool calibrate square-path|odometry`.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
calibrate:
  square_side: 4.0  # square-path side L when the input is logs [m]
  window_m: 1.0  # calibrate odometry: residual window length (travel, with turns counted as wheel travel) [m]
  max_diff_s: 0.05  # largest stamp difference for associating ground truth [s]
  source: auto  # calibrate odometry --reference: the motion fitted (wheels, pose or twist; auto: the one every stage takes)
  umbmark_refine: true  # square-path: solve the square's geometry exactly, starting from Borenstein's first-order formulas (false: the mean of the x- and y-based formula values)
