# `loctool localize --method mcl`: Monte Carlo localization (particle filter).
# Units in brackets. `loctool config show STAGE` prints the same with every section.
mcl:
  model: likelihood_field  # sensor model: likelihood field (fast, default) or beam model
  beams: 60  # beams used per scan (evenly spaced, AMCL's max_beams)
  particles_min: 500  # KLD-sampling's lower bound on the particle count
  particles_max: 100000  # KLD-sampling's upper bound (also the count of a global start)
  particles_fixed: 0  # a fixed particle count instead of KLD-sampling; 0: KLD
  kld_err: 0.05  # KLD-sampling's error bound epsilon
  kld_z: 0.99  # KLD-sampling's quantile (1 − delta)
  kld_bin: [0.5, 0.5, 0.1745]  # KLD histogram bin size (x, y, theta) [m, m, rad]
  alpha: [0.1, 0.1, 0.1, 0.1]  # motion noise α1–α4 (rot from rot, rot from trans, trans from trans, trans from rot)
  slip_share: 0.0  # this share of the particles moves with slip_scale times the translation noise (an odometry's heavy tail: wheels that spin while the robot stands)
  slip_scale: 4.0  # ... the noise's factor for them
  sigma_hit: 0.08  # likelihood field / beam model hit std [m]
  sigma_hit_global: 0.2  # likelihood field: the hit std until the filter has converged (a global start's particles seldom sit on the true pose's narrow peak, and would lose to poses the map half explains everywhere) [m]
  z_hit: 0.9  # weight of the hit component
  z_rand: 0.1  # weight of the uniform component
  z_short: 0.05  # beam model: weight of unexpected short readings
  z_max: 0.05  # beam model: weight of max-range readings
  lambda_short: 0.1  # beam model: rate of the short-reading exponential [1/m]
  likelihood_power: 0.2  # exponent on the scan likelihood (the product over beams overstates their independence)
  min_ess: 0.1  # adaptive tempering: the likelihood's exponent is lowered below likelihood_power where needed to keep the effective sample size at this share of the particles (0: off)
  update_min_d: 0.1  # translation between filter updates [m]
  update_min_a: 0.1  # rotation between filter updates [rad]
  alpha_slow: 0.01  # augmented MCL (convergence.recovery: augmented): slow average's rate (0: no recovery)
  alpha_fast: 0.1  # augmented MCL: fast average's rate
  recovery_ratio: 0.7  # augmented MCL's dead band: particles are injected, a share max(0, 1 − w_fast / (ratio · w_slow)), only once the fast average has fallen below this ratio of the slow one
  reset_share: 0.3  # an injection share this large restarts global localization (all particles drawn anew)
  initial_sigma: [0.2, 0.2, 0.1]  # spread around a given initial pose [m, m, rad]
  map_resolution: 0.05  # a world file or line map is rasterised at this cell size (a map_server map keeps its own) [m]
  converged_spread: 0.3  # converged when the heaviest cluster's position spread (sqrt of its covariance's trace) is below this [m]
  converged_heading: 0.15  # ... and its heading spread below this [rad]
  global_candidates: 1000000  # a global start (and a recovery) draws its particles from this many uniform candidates weighed by the scan at hand (sensor resetting; 0: uniform)
  global_beams: 12  # ... scored on this many of the scan's beams
  cluster_bin: [2.0, 2.0, 1.5708]  # until converged, particles are resampled within clusters of this cell size, each keeping its mass [m, m, rad]
  cluster_min_particles: 50  # ... every cluster not refuted keeps at least this many particles (0: plain resampling)
  cluster_drop: 0.0001  # ... a cluster lighter than this share of the heaviest one is dropped
  particles_unconverged: 20000  # until the filter has converged the particle count stays at least this (capped by particles_max): no commitment to a mode before the map fits it
  convergence:  # map fit, convergence and recovery (the same keys as grid's)
    fit_tolerance: 0.2  # a beam is explained when its end point lies this close to an occupied cell [m]
    converged_mass: 0.9  # converged: the heaviest mode holds this share of the posterior at least
    converged_fit: 0.5  # ... and the map explains this share of the scan's beams at the estimate
    recovery: evidence  # when to recover: evidence (the map stops explaining the scans), augmented (augmented MCL's w_slow / w_fast) or off
    recovery_drop: 0.2  # evidence: the fit's short running mean has fallen this far (a share of the beams) below the converged filter's average fit ...
    recovery_updates: 10  # ... for this many filter updates in a row
    rival_candidates: 500000  # converged also needs the mode to be the only pose that explains the recent scans: this many poses drawn over the free space look for another (0: no such check)
    rival_scans: 20  # ... the scans of the last this many updates, each at the pose the odometry since carries the candidate back to
    rival_margin: 0.05  # ... a pose whose mean fit over them comes within this of the mode's is a rival: not converged while one exists
    baseline_rate: 0.05  # rate at which the converged fit's running average rises (it falls ten times slower)
    localized_fit: 0.7  # metrics.json's localized: true needs the map to explain this share of the beams at the estimate (median over the updates from the first convergence; ekf: the share of the observed lines matched) ...
    localized_lost: 0.1  # ... and the filter lost (not converged for recovery_updates updates in a row or more; ekf: lost) for at most this share of the scans from its first convergence
