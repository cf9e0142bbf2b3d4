# `loctool register`: two-cloud registration (coarse-to-fine GICP, open3d).
# Units in brackets. `loctool config show STAGE` prints the same with every section.
register:
  method: gicp  # generalized ICP (plane-to-plane) or point-to-plane ICP
  voxels: [0.5, 0.25, 0.1]  # voxel size of each level, coarse to fine [m]
  max_correspondence: [2.0, 1.0, 0.5]  # pairing distance of each level [m]
  max_iterations: 64  # iterations per level
  normal_radius_factor: 4.0  # point-to-plane: normals from neighbours within this many voxels
  threads: 0  # open3d's worker threads (0: every core); 1 makes the result repeatable to the last digit
