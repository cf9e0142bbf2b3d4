"""`loctool evaluate` against evo itself (installed as a test dependency): the same files,
association and alignment give the same APE/RPE statistics to 1e-6 relative."""

from __future__ import annotations

import json

import numpy as np
import pytest

from loctool.pipeline.evaluate import associate_nearest

CASES = {
    "kitti_orb": ("KITTI_00_ORB.txt", "KITTI_00_gt.txt", "kitti"),
    "kitti_sptam": ("KITTI_00_SPTAM.txt", "KITTI_00_gt.txt", "kitti"),
    "tum_fr1_xyz": ("freiburg1_xyz-rgbdslam.txt", "freiburg1_xyz-groundtruth.txt", "tum"),
    "euroc_v102": ("V102.txt", "V102_groundtruth.csv", "euroc"),
}


def _evo(est_path, ref_path, kind, align, delta):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    if kind == "kitti":
        est = file_interface.read_kitti_poses_file(str(est_path))
        ref = file_interface.read_kitti_poses_file(str(ref_path))
    else:
        est = file_interface.read_tum_trajectory_file(str(est_path))
        ref = (file_interface.read_euroc_csv_trajectory(str(ref_path)) if kind == "euroc"
               else file_interface.read_tum_trajectory_file(str(ref_path)))
        ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    if align in ("se3", "sim3"):
        est.align(ref, correct_scale=align == "sim3")
    out = {}
    for name, metric, rel in (
            ("ape_translation_m", metrics.APE, metrics.PoseRelation.translation_part),
            ("rpe_translation_m", metrics.RPE, metrics.PoseRelation.translation_part),
            ("rpe_rotation_deg", metrics.RPE, metrics.PoseRelation.rotation_angle_deg)):
        m = metric(rel, delta=delta, delta_unit=metrics.Unit.frames) if metric is metrics.RPE \
            else metric(rel)
        m.process_data((ref, est))
        out[name] = m.get_all_statistics()
    return out


@pytest.mark.parametrize("align", ["se3", "none"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_equals_evo(loctool, tmp_path, shared_data, case, align):
    est, ref, kind = CASES[case]
    d = shared_data / "trajectories"
    delta = 10 if kind == "kitti" else 1
    r = loctool("evaluate", d / est, "--ref", d / ref, "--align", align, "--delta", delta,
                "-o", tmp_path / "ev")
    assert r.code == 0, r
    ours = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    theirs = _evo(d / est, d / ref, kind, align, delta)
    for name, stats in theirs.items():
        for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
            assert ours[name][key] == pytest.approx(stats[key], rel=1e-6, abs=1e-12), \
                (name, key)


def test_association_equals_evos_on_random_stamps():
    from evo.core.sync import matching_time_indices

    rng = np.random.default_rng(5)
    for _ in range(20):
        a = np.sort(rng.uniform(0, 10, rng.integers(5, 200)))
        b = np.sort(rng.uniform(-1, 11, rng.integers(5, 200)))
        i, j = associate_nearest(a, b, 0.05)
        ei, ej = matching_time_indices(a, b, 0.05)
        assert i.tolist() == list(ei) and j.tolist() == list(ej)


def test_few_matches_say_why(loctool, tmp_path):
    """Stamps in ms against seconds, and clocks that do not overlap: one line naming it."""
    t = np.arange(100) * 0.1
    rows = np.column_stack([t, t, np.zeros((100, 5)), np.ones(100)])
    np.savetxt(tmp_path / "ref.tum", rows)
    np.savetxt(tmp_path / "ms.tum", np.column_stack([t * 1000 + 5000, rows[:, 1:]]))
    np.savetxt(tmp_path / "late.tum", np.column_stack([t + 500, rows[:, 1:]]))
    r = loctool("evaluate", tmp_path / "ms.tum", "--ref", tmp_path / "ref.tum", "-o",
                tmp_path / "a")
    assert r.code == 1 and "ms?" in r.err
    r = loctool("evaluate", tmp_path / "late.tum", "--ref", tmp_path / "ref.tum", "-o",
                tmp_path / "b")
    assert r.code == 1 and "do not overlap" in r.err and "--offset" in r.err
    r = loctool("evaluate", tmp_path / "late.tum", "--ref", tmp_path / "ref.tum",
                "--offset", "-500", "-o", tmp_path / "c")
    assert r.code == 0, r
    m = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert m["associated"] == 100 and m["ate_rmse_m"] < 1e-9
    assert not (tmp_path / "a").exists()
