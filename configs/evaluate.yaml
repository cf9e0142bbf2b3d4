# `loctool evaluate`: association, alignment, APE and RPE as evo computes them.
# Units in brackets. `loctool config show STAGE` prints the same with every section.
evaluate:
  max_diff: 0.01  # stamps further apart than this are not associated [s]
  offset: 0.0  # added to the estimate's stamps before associating [s]
  align: none  # none, se2 (Umeyama on x, y: a yaw and a planar shift), se3 / sim3 (Umeyama on positions, sim3 with scale), or origin (the first poses made equal)
  align_n: -1  # align on the first n poses only (-1: all)
  rpe_delta: 1  # RPE between poses this far apart (frames or metres)
  rpe_delta_unit: frames  # frames, or metres of the estimate's path (evo's pairs)
  rpe_all_pairs: false  # RPE from every pose, not every delta-th
  relations_order: expected_first  # relations metric error: expected⁻¹·(p₁⁻¹·p₂), or (p₁⁻¹·p₂)·expected⁻¹ as Cartographer's current source composes it
