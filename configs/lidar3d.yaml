# `loctool build-map --lidar 3d`: kiss-icp odometry, loop closure, SE(3) pose graph.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
lidar3d:
  kiss:  # kiss-icp odometry
    max_range: 100.0  # points farther than this are dropped [m]
    min_range: 0.0  # ... and nearer than this [m]
    voxel_size: 0.0  # the local map's voxel (0: kiss-icp's rule, max_range / 100) [m]
    max_points_per_voxel: 20  # points kept per voxel of the local map
    deskew: true  # motion-compensate each sweep with its per-point times (field t, time or timestamp) when the cloud has them
    initial_threshold: 2.0  # adaptive threshold's start [m]
    min_motion_th: 0.1  # adaptive threshold: motions smaller than this are not used to adapt it [m]
    threads: 0  # kiss-icp's and open3d's worker threads (0: every core); 1 makes the result repeatable to the last digit
  keyframe_distance: 1.0  # a keyframe after this much travel [m]
  keyframe_voxel: 0.1  # keyframe clouds (loop closure, map) thinned to this voxel [m]
  odometry_sigma: [0.01, 0.001]  # odometry edge std floor per metre travelled (translation, rotation), plus a tenth of it per edge [m/m, rad/m]
  point_sigma: 0.05  # point noise for the odometry edges' information [m]
  point_pairing: 0.3  # ... computed from the pairs closer than this [m]
  map_voxel: 0.1  # map.ply's voxel [m]
  grid_resolution: 0.1  # the 2D projection's cell size [m]
  obstacle_band: [0.2, 2.0]  # points at these heights above the ground (base_link z = 0) are obstacles in the 2D projection [m]
  loop:  # loop closure
    min_separation: 15.0  # candidates must be this far back along the path [m]
    search_radius: 3.0  # candidates within this of the estimate ... [m]
    drift: 0.02  # ... plus 3 × this × the path travelled since the candidate (the odometry's accumulated uncertainty)
    rings: 20  # scan-context descriptor: rings
    sectors: 60  # ... and sectors
    descriptor_range: 30.0  # ... out to this range [m]
    max_descriptor_distance: 0.25  # a place-descriptor candidate needs a distance below this (0..1)
    submap: 5  # the candidate's submap: keyframes on each side
    min_fitness: 0.8  # GICP fitness (share of points paired at the last level) at least
    max_rmse: 0.3  # GICP inlier RMSE at most (point to point: a sparse LiDAR's rings make it a few decimetres even when right) [m]
    voxels: [0.5, 0.25, 0.1]  # GICP levels' voxel sizes [m]
    max_correspondence: [1.5, 0.6, 0.3]  # ... and pairing distances [m]
    sigma: [0.02, 0.005]  # loop edge std (translation, rotation) [m, rad]
  backend:  # the SE(3) pose graph
    max_iterations: 100  # Levenberg–Marquardt iterations at most
    lambda_initial: 1.0e-05  # initial damping (GTSAM's default)
    lambda_factor: 10.0  # damping multiplier on a rejected step
    relative_tolerance: 1.0e-05  # stop when the error falls by less than this share
    absolute_tolerance: 1.0e-05  # ... or by less than this
    robust: cauchy  # robust kernel on every edge
    robust_width: 3.0  # the kernel's width in Mahalanobis units
    initialization: file  # 2D graphs: solve the rotations first (chordal relaxation) and the translations for them, then optimise (escapes the local minimum GTSAM stops in on MIT); or start from the file's poses
