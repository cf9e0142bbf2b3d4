# `loctool lines`: line features (alpha, r) with covariance from laser scans.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
lines:
  extractor: split_and_merge  # line extractor
  sigma_range: 0.01  # range noise sigma_rho of the laser [m]
  wall_sigma: 0.0  # the walls' own deviation from a straight line (real walls bow and carry skirting, pillars, clutter; it does not average out over a line's points): added to each line's r variance, and as a tilt over the line's length to its alpha variance; 0: walls as straight as the simulator's [m]
  sigma_bearing: 0.0  # bearing noise sigma_theta (0: bearings exact) [rad]
  split_distance: 0.04  # split-and-merge: split where a point is further than this from the chord [m]
  discontinuity: 0.15  # a range jump larger than this (plus 5% of the range) between neighbouring beams starts a new segment [m]
  min_points: 8  # fewest points of a line
  min_length: 0.3  # shortest line [m]
  max_range: 0.0  # ignore beams further than this (0: the scan's range_max) [m]
  merge_chi2: 0.99  # merge neighbours whose (alpha, r) difference is inside this chi2(2) quantile
  merge_gap: 0.3  # ... and whose facing end points are closer than this (a door or an alcove between two collinear walls stays a gap) [m]
  incremental_rms: 0.02  # incremental: largest RMS distance of the points to the growing line [m]
  ransac_iterations: 60  # RANSAC: samples per line
  ransac_inlier: 0.03  # RANSAC: inlier distance [m]
