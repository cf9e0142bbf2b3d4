# `loctool build-map` (--type grid): offline 2D laser SLAM.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
slam:
  anchor: first_scan  # the map frame: the first scan's pose, or the log's ground-truth frame (the first pose placed where the truth has it; needs ground truth)
  keyframe_distance: 0.3  # a new keyframe after this much travel [m]
  keyframe_angle: 0.25  # ... or this much rotation [rad]
  submap_keyframes: 10  # the front end matches against this many previous keyframes
  front_min_inliers: 0.5  # a front-end match needs this share of inliers, else the odometry is used
  voxel: 0.05  # scan points are thinned to one per cell of this size [m]
  range_min: 0.1  # shorter ranges are dropped [m]
  range_max: 30.0  # longer ranges are dropped (mapping and matching) [m]
  odometry_sigma: [0.05, 0.05, 0.03]  # odometry std per keyframe step when matching fails [m, m, rad]
  resolution: 0.05  # occupancy grid cell size [m]
  log_odds_hit: 1.2  # log-odds added per hit
  log_odds_miss: -0.15  # log-odds added per pass-through (a wall seen at a grazing angle is passed through often: keep it small)
  occupied_threshold: 0.7  # occupied above this probability
  free_threshold: 0.3  # free below this probability
  icp:  # scan matching
    max_iterations: 30  # iterations at most
    max_correspondence: 0.5  # nearest neighbours farther than this are not paired (first iterations) [m]
    final_correspondence: 0.15  # ... and in the last iterations [m]
    huber: 0.05  # Huber width on the point-to-line distance [m]
    normal_neighbours: 6  # neighbours for the target's normals
    point_sigma: 0.02  # floor on the range noise used for the covariance [m]
  loop:  # loop closure
    min_separation: 8.0  # candidates must be this far apart along the path [m]
    search_radius: 3.0  # candidates within this of the current estimate, widened by the pose uncertainty's gate [m]
    max_search_radius: 12.0  # ... but never beyond this [m]
    gate_sigma: 3.0  # candidates, search windows and corrections within this many standard deviations (Mahalanobis) of the relative pose uncertainty
    drift: [0.01, 0.003, 0.01]  # the front end's drift, added to each scan match's own covariance for the uncertainty: position per √m, heading per √m, heading per √rad [m/√m, rad/√m, rad/√rad]
    match_sigma: [0.05, 0.1]  # scan matches are trusted to this at best (position, heading): added to the loop closures' covariance in the uncertainty and to the gate [m, rad]
    front_scale: 1.0  # the front end's scan-match covariances are overconfident: scaled by this squared for the uncertainty (keeps their shape: a corridor drifts along, not across)
    calibration_jump: 1.5  # the closures that correct their estimate by less than this calibrate the uncertainty each round: it is scaled until their median Mahalanobis distance is the χ² median (real front ends drift more than any fixed model says) [m]
    every: 3  # search from every n-th keyframe
    max_candidates: 3  # nearest candidates matched per keyframe
    starts: 3  # initial offsets per axis for the multi-start match (1: the estimate only)
    start_step: [0.4, 0.2]  # spacing of the starts (xy, θ) [m, rad]
    wide_window: [4.0, 0.6]  # the wide branch-and-bound search (when the gate is wider than the starts) covers at most this half-width (xy, θ) [m, rad]
    min_inliers: 0.7  # share of points within final_correspondence after the match
    wide_min_inliers: 0.9  # ... for a match the wide search found (far from the estimate, a fit must be better to be believed)
    max_rmse: 0.05  # RMS point-to-line distance of the inliers [m]
    min_points: 60  # both scans must have this many points
    max_degeneracy: 20.0  # a match whose position is this many times less certain along one axis than the other (a plain corridor lets the scan slide) is rejected
    rounds: 3  # search, verify, optimise: this many rounds
    submap: 5  # the candidate's submap: keyframes on each side
  backend:  # the pose graph (Cauchy kernel against false loops)
    max_iterations: 100  # Levenberg–Marquardt iterations at most
    lambda_initial: 1.0e-05  # initial damping (GTSAM's default)
    lambda_factor: 10.0  # damping multiplier on a rejected step
    relative_tolerance: 1.0e-05  # stop when the error falls by less than this share
    absolute_tolerance: 1.0e-05  # ... or by less than this
    robust: cauchy  # robust kernel on every edge
    robust_width: 3.0  # the kernel's width in Mahalanobis units
    initialization: file  # 2D graphs: solve the rotations first (chordal relaxation) and the translations for them, then optimise (escapes the local minimum GTSAM stops in on MIT); or start from the file's poses
