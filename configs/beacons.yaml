# Beacon detection and `loctool localize --method triangulation`.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
beacons:
  intensity_threshold: 500.0  # a beam brighter than this hit a beacon
  radius: 0.05  # beacon radius added to the surface range [m]
  sigma_bearing: 0.005  # bearing noise of a detected beacon [rad]
  sigma_range: 0.06  # range noise of a detected beacon (where the beam hits the pole varies by up to a radius) [m]
  gate_bearing: 0.15  # largest bearing difference to a predicted beacon [rad]
  gate_range: 0.5  # largest range difference to a predicted beacon [m]
  max_jump: 0.5  # a fix further than this from the odometry prediction, made less than 5 s after the last fix, is rejected as a mis-association [m]
