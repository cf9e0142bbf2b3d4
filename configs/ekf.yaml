# `loctool localize --method ekf`: Kalman filter localization on a line map.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
ekf:
  gate_chi2: 0.99  # matching gate g^2 as a chi2(2) quantile
  association: nearest  # one-to-many conflicts: nearest neighbour, or joint compatibility branch and bound (Neira & Tardos 2001)
  initial_sigma: [0.1, 0.1, 0.05]  # initial pose standard deviations (x, y, theta) [m, m, rad]
  initial_pose: null  # initial pose (x, y, theta) in the map frame; null: --initial-pose or the first ground-truth pose [m, m, rad]
  overlap_margin: 0.5  # an observed segment must come this close to the map segment along the line [m]
  max_range: 12.0  # map lines further than this are not predicted [m]
  lost_no_match_s: 1.5  # lost when observations have kept arriving and none has matched for this long [s]
  lost_nis_window_s: 2.0  # ... or when most updates in this window had a NIS above its 99.9% bound [s]
  lost_reject_share: 0.3  # ... or when more than this share of the lines observed in that window matched no map line
  min_credibility: 0.0  # map lines below this credibility are ignored
  convergence:  # the map fit of the scans at the estimate (fit_tolerance, converged_fit); the same keys as mcl's and grid's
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
