# `loctool localize --method grid`: Markov localization on an (x, y, θ) grid.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
grid:
  resolution: 0.15  # cell size in x and y [m]
  angular_resolution: 1.0  # cell size in θ [deg]
  beams: 60  # beams used per scan
  sigma_hit: 0.1  # likelihood-field std (about a cell) [m]
  sigma_hit_global: 0.2  # the likelihood field's std until the belief has converged (the true pose seldom lies at a cell's centre; a narrow field favours poses the map half explains everywhere) [m]
  z_hit: 0.9  # weight of the hit component
  z_rand: 0.1  # weight of the uniform component
  likelihood_power: 0.3  # exponent on the scan likelihood (the product over beams overstates their independence)
  alpha: [0.05, 0.01, 0.05, 0.01]  # motion noise α1–α4 (as AMCL's; the θ blur's cost grows with α2)
  min_blur: 0.4  # least blur of the action update's taps [cells]
  update_min_d: 0.2  # translation between updates [m]
  update_min_a: 0.15  # rotation between updates [rad]
  prune: 1.0e-05  # cells below this share of the most likely cell's probability are dropped from the window
  coarse_beams: 12  # beams of the coarse pass (0: no coarse-to-fine)
  coarse_min_cells: 200000  # the coarse pass runs while the window holds more cells than this
  coarse_margin: 12.0  # cells whose coarse log score is this far below the best are discarded
  pyramid_above_cells: 10000000  # a map whose full-resolution belief has more (x, y, θ) cells than this is localized on a pyramid: a coarse belief while the mass is spread, full resolution once it fits a small window (0: always)
  pyramid_factor: 4  # the pyramid's coarse cell in x and y, in fine cells
  pyramid_angular_factor: 4  # ... and in θ, in fine bins (the largest divisor of the fine bins' count not above this)
  pyramid_refine_cells: 2000000  # the coarse belief goes to full resolution once its window covers at most this many fine cells; a fine window of more than 4 × this goes back to coarse
  alpha_slow: 0.01  # convergence.recovery: augmented: slow average's rate (0: no recovery)
  alpha_fast: 0.1  # recovery: fast average's rate
  recovery_ratio: 0.7  # uniform belief is mixed in, a share max(0, 1 − w_fast / (ratio · w_slow)), once the fast average falls below this ratio of the slow one
  initial_sigma: [0.2, 0.2, 0.1]  # std of the Gaussian prior around a given initial pose [m, m, rad]
  converged_spread: 0.3  # converged when the belief's position spread is below this [m]
  converged_heading: 0.15  # ... and its heading spread below this [rad]
  recovery_share: 0.5  # a recovery on evidence mixes this share of uniform belief in
  convergence:  # map fit, convergence and recovery (the same keys as mcl's)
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
