# `loctool build-map --type lines`: fusing scan lines into a line map with credibility.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
linemap:
  match_chi2: 0.999  # gate: a line matches a feature inside this chi2(2) quantile of their (alpha, r) difference
  overlap_margin: 0.5  # largest gap along the line between a new line and the feature it extends [m]
  pose_sigma_xy: 0.01  # position uncertainty of the given poses [m]
  pose_sigma_theta: 0.005  # heading uncertainty of the given poses [rad]
  credibility_a: 2.0  # a in c = 1 - exp(-(n_s/a - n_u/b))
  credibility_b: 2.0  # b in c = 1 - exp(-(n_s/a - n_u/b))
  min_credibility: 0.5  # features below this credibility are dropped
  predict_max_range: 8.0  # a feature further than this is not predicted visible [m]
  predict_max_incidence: 1.2  # nor one seen at a grazing angle beyond this [rad]
  predict_min_beams: 8  # nor one that fewer beams than this would fall on
