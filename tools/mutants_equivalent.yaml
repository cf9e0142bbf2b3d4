# Mutants of `make mutate` that change nothing a caller can observe, each with the reason
# (mutant name as `mutmut results` prints it: the function and the mutant's number).
# tools/mutate.py counts them apart from the survivors; at most 5% of a module's mutants.

# geometry
loctool.pipeline.geometry.x_wrap_angle__mutmut_7: "remainder(a − π, 2π) = remainder(a + π, 2π): the two differ by one period"
loctool.pipeline.geometry.x_quat_to_yaw__mutmut_2: "scipy's as_euler returns float64 whatever the dtype asked of asarray"
loctool.pipeline.geometry.x_quat_to_yaw__mutmut_4: "scipy's as_euler returns float64 whatever the dtype asked of asarray"
loctool.pipeline.geometry.x_quat_to_yaw__mutmut_8: "Rotation.from_quat converts its input to float64 itself"
loctool.pipeline.geometry.x_quat_to_yaw__mutmut_10: "Rotation.from_quat converts its input to float64 itself"
loctool.pipeline.geometry.x_pose_matrices__mutmut_7: "the positions are copied into a float64 array (T), which converts them"
loctool.pipeline.geometry.x_pose_matrices__mutmut_9: "the positions are copied into a float64 array (T), which converts them"
loctool.pipeline.geometry.x_pose_matrices__mutmut_11: "numpy's reshape takes any negative size as the unknown one: -2 is -1"
loctool.pipeline.geometry.x_pose_matrices__mutmut_31: "Rotation.from_quat converts its input to float64 itself"
loctool.pipeline.geometry.x_pose_matrices__mutmut_33: "Rotation.from_quat converts its input to float64 itself"
loctool.pipeline.geometry.x_pose_matrices__mutmut_35: "numpy's reshape takes any negative size as the unknown one: -2 is -1"
loctool.pipeline.geometry.x_compose2__mutmut_8: "a is float64 by then: numpy promotes b exactly in every product and sum with it"
loctool.pipeline.geometry.x_compose2__mutmut_10: "a is float64 by then: numpy promotes b exactly in every product and sum with it"

# triangulation
loctool.pipeline.triangulation.x_total__mutmut_29: "T12 + T23 of exactly 1e-300 is not a float any bearing difference gives: > and >= agree"
loctool.pipeline.triangulation.x_total__mutmut_68: "a determinant of exactly 1e-12 is a set of measure zero: < and <= agree"
loctool.pipeline.triangulation.x_total_with_covariance__mutmut_9: "a 4th column of J is never written: it stays 0 and J Jᵀ is unchanged"

# linemap (mutant numbers of the first run, before the new tests)
loctool.pipeline.linemap.x__add_scan_lines__mutmut_88: "a feature born in this scan is never counted again in it: j >= n_before skips the count whether matched[j] starts True or False"
loctool.pipeline.linemap.x__add_scan_lines__mutmut_115: "j = n_before is a feature born in this scan, already matched: the count is skipped by not matched[j]"
loctool.pipeline.linemap.x_scan_beams__mutmut_39: "astype(None) is astype(float64)"
loctool.pipeline.linemap.x__fuse__mutmut_9: "the angle only enters through wrap_angle(a − A[j]): a − π and a + π are one angle"
loctool.pipeline.linemap.x__best_match__mutmut_18: "aa only enters through wrap_angle(aa − A): a − π and a + π are one angle"
loctool.pipeline.linemap.x_to_map__mutmut_103: "wrapped: a − π and a + π are one angle"
loctool.pipeline.linemap.x__fuse__mutmut_7: "sign is ±1: sign < 1 and sign < 0 agree"
loctool.pipeline.linemap.x__fuse__mutmut_6: "sign is ±1: sign <= 0 and sign < 0 agree"
loctool.pipeline.linemap.x__best_match__mutmut_16: "sign is ±1: sign >= 0 and sign > 0 agree"
loctool.pipeline.linemap.x_to_map__mutmut_105: "x *= −1 and x /= −1 are the same"
loctool.pipeline.linemap.x_to_map__mutmut_111: "x *= −1 and x /= −1 are the same"
