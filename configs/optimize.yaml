# `loctool optimize` and build-map's back end: sparse pose-graph optimisation.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
optimize:
  max_iterations: 100  # Levenberg–Marquardt iterations at most
  lambda_initial: 1.0e-05  # initial damping (GTSAM's default)
  lambda_factor: 10.0  # damping multiplier on a rejected step
  relative_tolerance: 1.0e-05  # stop when the error falls by less than this share
  absolute_tolerance: 1.0e-05  # ... or by less than this
  robust: none  # robust kernel on every edge
  robust_width: 3.0  # the kernel's width in Mahalanobis units
  initialization: rotations  # 2D graphs: solve the rotations first (chordal relaxation) and the translations for them, then optimise (escapes the local minimum GTSAM stops in on MIT); or start from the file's poses
