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

# V102.txt has 4 stamps with two different poses each: loctool refuses that by default,
# evo keeps both poses (so does loctool with the flag)
_KEEP = {"euroc_v102": ("--keep-duplicate-stamps",)}


def _evo(est_path, ref_path, kind, align, delta, unit="frames"):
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
        u = metrics.Unit.meters if unit == "m" else metrics.Unit.frames
        m = metric(rel, delta=delta, delta_unit=u) if metric is metrics.RPE else metric(rel)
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
                *_KEEP.get(case, ()), "-o", tmp_path / "ev")
    assert r.code == 0, r
    ours = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    theirs = _evo(d / est, d / ref, kind, align, delta)
    for name, stats in theirs.items():
        for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
            assert ours[name][key] == pytest.approx(stats[key], rel=1e-6, abs=1e-12), \
                (name, key)


@pytest.mark.parametrize("case, delta", [("kitti_orb", 100.0), ("euroc_v102", 0.5)])
def test_rpe_by_path_distance_equals_evo(loctool, tmp_path, shared_data, case, delta):
    est, ref, kind = CASES[case]
    d = shared_data / "trajectories"
    r = loctool("evaluate", d / est, "--ref", d / ref, "--align", "se3", "--delta", delta,
                "--delta-unit", "m", *_KEEP.get(case, ()), "-o", tmp_path / "ev")
    assert r.code == 0, r
    ours = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    theirs = _evo(d / est, d / ref, kind, "se3", delta, "m")
    for name in ("rpe_translation_m", "rpe_rotation_deg"):
        for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
            assert ours[name][key] == pytest.approx(theirs[name][key], rel=1e-6), (name, key)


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


def _se3(R, p):
    """(N, 4, 4) from (N, 3, 3) rotations and (N, 3) positions."""
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, p
    return T


@pytest.mark.parametrize("order", ["expected_first", "expected_last"])
def test_relations_metric(loctool, tmp_path, order):
    """Relations between poses of a 3D trajectory (yaw, pitch and roll all moving) with a
    known error D added: the metric gives D's translation norm and rotation angle back,
    every relation; relations of the truth itself give zero. Expected relations are
    written x y z roll pitch yaw with R = Rz(yaw) Ry(pitch) Rx(roll) (Cartographer's
    RollPitchYaw), by scipy and numpy alone."""
    from scipy.spatial.transform import Rotation

    t = np.arange(200) * 0.1
    pos = np.column_stack([np.cos(t / 3) * 5, np.sin(t / 3) * 5, 0.3 * np.sin(t / 2)])
    rot = Rotation.from_euler("ZYX", np.column_stack(
        [t / 3 + np.pi / 2, 0.4 * np.sin(t / 2), 0.3 * np.cos(t / 4)]))
    np.savetxt(tmp_path / "est.tum", np.column_stack([t, pos, rot.as_quat()]), fmt="%.12f")
    T = _se3(rot.as_matrix(), pos)
    i1 = np.arange(0, 170, 7)                       # t1, t2 exactly on the samples
    i2 = i1 + 23
    A = np.linalg.inv(T[i1]) @ T[i2]
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec([0.01, 0.02, 0.03]).as_matrix()
    D[:3, 3] = 0.1 * np.array([1.0, -2.0, 2.0]) / 3.0            # 0.1 m
    want_r = np.degrees(np.linalg.norm([0.01, 0.02, 0.03]))
    for name, err in (("zero", np.eye(4)), ("known", D)):
        # the expected relation that makes the metric's error err
        E = A @ np.linalg.inv(err) if order == "expected_first" else np.linalg.inv(err) @ A
        ypr = Rotation.from_matrix(E[:, :3, :3]).as_euler("ZYX")
        np.savetxt(tmp_path / f"{name}.rel", np.column_stack([t[i1], t[i2], E[:, :3, 3],
                                                              ypr[:, ::-1]]), fmt="%.15g")
        out = tmp_path / f"out_{name}"
        r = loctool("evaluate", tmp_path / "est.tum", "--relations", tmp_path / f"{name}.rel",
                    "--set", f"evaluate.relations_order={order}", "-o", out)
        assert r.code == 0, r
        m = json.loads((out / "metrics.json").read_text())["relations"]
        assert m["relations"] == len(i1) and m["stamps_outside_trajectory"] == 0
        want_t, want = (0.0, 0.0) if name == "zero" else (0.1, want_r)
        assert m["translation_m"]["mean"] == pytest.approx(want_t, abs=1e-8)
        assert m["rotation_deg"]["mean"] == pytest.approx(want, abs=1e-6)
        assert m["translation_m"]["std"] < 1e-8 and m["rotation_deg"]["std"] < 1e-6


def test_interpolate_se3_is_linear_and_slerped():
    """Between two samples: positions linear; at the midpoint of two yaws the mean yaw; a
    general rotation halfway is R₀·exp(½·log(R₀ᵀR₁)) (scipy's Slerp agrees); clamped to
    the end poses outside."""
    from scipy.spatial.transform import Rotation, Slerp

    from loctool.pipeline.evaluate import interpolate_se3

    st = np.array([0.0, 1.0, 3.0])
    p = np.array([[0.0, 0, 0], [2.0, -1, 4], [3.0, 5, 1]])
    yaw = np.array([0.2, 1.4, -0.5])
    T = _se3(Rotation.from_euler("z", yaw[:, None]).as_matrix(), p)
    mid = interpolate_se3(st, T, np.array([0.5, 2.0]))
    np.testing.assert_allclose(mid[:, :3, 3], [(p[0] + p[1]) / 2, (p[1] + p[2]) / 2],
                               atol=1e-12)
    got = np.arctan2(mid[:, 1, 0], mid[:, 0, 0])
    np.testing.assert_allclose(got, [(yaw[0] + yaw[1]) / 2, (yaw[1] + yaw[2]) / 2],
                               atol=1e-12)
    np.testing.assert_allclose(mid[:, 2, :3], [[0, 0, 1]] * 2, atol=1e-12)
    # three axes: a quarter of the way along the geodesic from R0 to R1
    R = Rotation.from_euler("ZYX", [[0.3, -0.4, 0.5], [1.2, 0.6, -0.7], [0.0, 0.1, 0.2]])
    T = _se3(R.as_matrix(), p)
    q = interpolate_se3(st, T, np.array([0.25, -1.0, 9.0]))
    geo = R[0] * Rotation.from_rotvec(0.25 * (R[0].inv() * R[1]).as_rotvec())
    np.testing.assert_allclose(q[0, :3, :3], geo.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(q[0, :3, :3], Slerp(st, R)([0.25]).as_matrix()[0], atol=1e-12)
    np.testing.assert_allclose(q[0, :3, 3], 0.75 * p[0] + 0.25 * p[1], atol=1e-12)
    np.testing.assert_allclose(q[1], T[0], atol=1e-12)           # before the first stamp
    np.testing.assert_allclose(q[2], T[2], atol=1e-12)           # after the last


def test_relations_file_errors(loctool, tmp_path):
    np.savetxt(tmp_path / "est.tum", np.column_stack([np.arange(5.0), np.zeros((5, 6)),
                                                      np.ones(5)]))
    (tmp_path / "bad.rel").write_text("0 1 0 0 0 0 0\n")
    r = loctool("evaluate", tmp_path / "est.tum", "--relations", tmp_path / "bad.rel", "-o",
                tmp_path / "o")
    assert r.code == 1 and "8 numbers" in r.err
    r = loctool("evaluate", tmp_path / "est.tum", "-o", tmp_path / "o")
    assert r.code == 2 and "--relations" in r.err


def test_kitti_drift(loctool, tmp_path, shared_data):
    """A 1 % scale error on a straight 1 km path is 1 % drift (the devkit ends a segment
    at the first frame beyond its length and divides by the length: 1 m frames make
    it 1 % · (L + 1) / L); ORB-SLAM2 on KITTI 00 gives its published 0.70 % and
    0.25°/100 m."""
    from loctool.pipeline.evaluate import kitti_drift

    n = 1001
    ref = np.tile(np.eye(4), (n, 1, 1))
    ref[:, 0, 3] = np.arange(n) * 1.0
    est = ref.copy()
    est[:, 0, 3] *= 1.01
    d = kitti_drift(est, ref)
    for L, v in d["per_length"].items():
        assert v["translation_pct"] == pytest.approx((float(L) + 1) / float(L), rel=1e-9)
    assert d["rotation_deg_per_m"] == 0.0
    assert kitti_drift(est[:50], ref[:50]) is None          # shorter than 100 m
    t = shared_data / "trajectories"
    r = loctool("evaluate", t / "KITTI_00_ORB.txt", "--ref", t / "KITTI_00_gt.txt", "-o",
                tmp_path / "k")
    assert r.code == 0, r
    m = json.loads((tmp_path / "k" / "metrics.json").read_text())["kitti_drift"]
    assert m["translation_pct"] == pytest.approx(0.70, abs=0.01)
    assert 100 * m["rotation_deg_per_m"] == pytest.approx(0.25, abs=0.01)


def _log_poses(log, topic):
    """(stamps s, (N, 7) x y z qx qy qz qw) of a PoseStamped or Odometry topic, read with the
    mcap packages alone (no loctool code)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rows = []
    with open(log, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, msg in reader.iter_decoded_messages(topics=[topic]):
            p = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
            o = p.orientation
            rows.append([msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9,
                         p.position.x, p.position.y, p.position.z, o.x, o.y, o.z, o.w])
    a = np.array(rows)
    return a[:, 0], a[:, 1:]


def _evo_trajectory(stamps, xyzq):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(positions_xyz=xyzq[:, :3],
                            orientations_quat_wxyz=xyzq[:, [6, 3, 4, 5]], timestamps=stamps)


@pytest.mark.slow
def test_trajectories_from_a_log(loctool, tmp_path):
    """Topics and tf of a simulated log: ground truth against itself is zero; the
    odometry topic's APE after SE(3) alignment is evo's on the same messages (read by the
    mcap packages); tf odom -> base_link and the odometry topic are the same trajectory."""
    from pathlib import Path

    from evo.core import metrics, sync

    log = Path(__file__).resolve().parents[2] / "samples/office/run_000/log.mcap"
    r = loctool("evaluate", log, "--topic", "/ground_truth", "--ref", log, "--ref-topic",
                "/ground_truth", "-o", tmp_path / "a")
    assert r.code == 0, r
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["ate_rmse_m"] < 1e-9
    r = loctool("evaluate", log, "--topic", "/odom", "--ref", log, "--ref-topic",
                "/ground_truth", "--align", "se3", "-o", tmp_path / "b")
    assert r.code == 0, r
    odo = json.loads((tmp_path / "b" / "metrics.json").read_text())
    ref = _evo_trajectory(*_log_poses(log, "/ground_truth"))
    est = _evo_trajectory(*_log_poses(log, "/odom"))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    est.align(ref)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert odo["associated"] == ref.num_poses
    for key, v in ape.get_all_statistics().items():
        assert odo["ape_translation_m"][key] == pytest.approx(v, rel=1e-6), key
    assert odo["ate_rmse_m"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse),
                                              rel=1e-6)
    r = loctool("evaluate", log, "--tf", "odom", "base_link", "--ref", log, "--ref-topic",
                "/odom", "-o", tmp_path / "c")
    assert r.code == 0, r
    assert json.loads((tmp_path / "c" / "metrics.json").read_text())["ate_rmse_m"] < 1e-6
    r = loctool("evaluate", log, "--topic", "/nope", "--ref", log, "-o", tmp_path / "d")
    assert r.code == 1 and "/ground_truth" in r.err


@pytest.mark.slow
def test_nees_from_the_run_folders_covariances(loctool, tmp_path):
    """evaluate finds covariances.npy beside an EKF's trajectory: its NEES mean and share
    inside the χ²₃ 95 % interval are those computed here with numpy and scipy from the run
    folder's files and the log's ground truth (read by the mcap packages, paired by evo)."""
    from pathlib import Path

    from evo.core.sync import matching_time_indices
    from scipy.spatial.transform import Rotation
    from scipy.stats import chi2

    repo = Path(__file__).resolve().parents[2]
    assert loctool("build-map", repo / "samples/office/run_000/log.mcap", "--type", "lines",
                   "-o", tmp_path / "map").code == 0
    log1 = repo / "samples/office/run_001/log.mcap"
    assert loctool("localize", log1, "--method", "ekf", "--map",
                   tmp_path / "map" / "map_lines.yaml", "-o", tmp_path / "loc").code == 0
    r = loctool("evaluate", tmp_path / "loc" / "trajectory.tum", "--ref", log1,
                "--ref-topic", "/ground_truth", "--max-diff", "0.02", "-o", tmp_path / "ev")
    assert r.code == 0, r
    ev = json.loads((tmp_path / "ev" / "metrics.json").read_text())["consistency"]

    est = np.loadtxt(tmp_path / "loc" / "trajectory.tum")
    cov = np.load(tmp_path / "loc" / "covariances.npy")
    ref_t, ref = _log_poses(log1, "/ground_truth")
    assert len(est) < len(ref)
    i, j = matching_time_indices(est[:, 0], ref_t, max_diff=0.02)
    i, j = np.asarray(i), np.asarray(j)
    assert len(i) == len(est)
    yaw_e = Rotation.from_quat(est[i, 4:8]).as_euler("ZYX")[:, 0]
    yaw_r = Rotation.from_quat(ref[j, 3:7]).as_euler("ZYX")[:, 0]
    e = np.column_stack([est[i, 1] - ref[j, 0], est[i, 2] - ref[j, 1],
                         (yaw_e - yaw_r + np.pi) % (2 * np.pi) - np.pi])
    assert np.abs(e[:, 2]).max() < 0.1            # the wrap matters: headings near ±π
    assert np.linalg.eigvalsh(cov[i]).min() > 0
    v = np.array([ek @ np.linalg.inv(P) @ ek for ek, P in zip(e, cov[i])])
    lo, hi = chi2.ppf(0.025, 3), chi2.ppf(0.975, 3)
    assert ev["poses"] == len(i) and ev["singular_covariances"] == 0
    assert ev["nees_mean"] == pytest.approx(v.mean(), rel=1e-6)
    assert ev["nees_share_inside"] == pytest.approx(np.mean((v >= lo) & (v <= hi)), abs=1e-12)
    assert (ev["nees_bound_low"], ev["nees_bound_high"]) == pytest.approx((lo, hi), rel=1e-12)
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((3, 3, 3)))
    r = loctool("evaluate", tmp_path / "loc" / "trajectory.tum", "--ref", log1,
                "--ref-topic", "/ground_truth", "--covariances", bad, "-o", tmp_path / "x")
    assert r.code == 1 and "(n, 3, 3)" in r.err


@pytest.mark.parametrize("name, args", [
    ("orb_ape", ["KITTI_00_ORB.txt", "--align", "se3"]),
    ("sptam_ape", ["KITTI_00_SPTAM.txt", "--align", "se3"]),
])   # the saved RPE results (10 m) are not reproduced by today's evo either (0.2368 m
#       against the saved 0.2263 m for ORB): its path pairing has changed since
def test_evo_saved_results(loctool, tmp_path, shared_data, name, args):
    """evo's own saved APE results (evo_res_files/*.zip: stats.json) are reproduced."""
    import zipfile

    d = shared_data / "trajectories"
    with zipfile.ZipFile(d / "evo_res_files" / f"{name}.zip") as z:
        stats = json.loads(z.read("stats.json"))
    r = loctool("evaluate", d / args[0], "--ref", d / "KITTI_00_gt.txt", *args[1:], "-o",
                tmp_path / "ev")
    assert r.code == 0, r
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    ours = m["ape_translation_m" if name.endswith("ape") else "rpe_translation_m"]
    for key, v in stats.items():
        assert ours[key] == pytest.approx(v, rel=1e-6), key


def test_g2o_vertices_and_se2_alignment(loctool, tmp_path, shared_data):
    """A g2o graph's vertices as a trajectory (paired by id): intel's optimised graph
    against itself turned by 30° and shifted is zero after SE(2) alignment; without
    alignment each pose is off by |(R − I) p + t| (computed here) and by 30°."""
    from loctool.formats.graphio import read_graph, write_graph

    g = read_graph(shared_data / "g2o" / "intel.g2o")
    write_graph(tmp_path / "a.g2o", g)
    xy = g.poses[:, :2].copy()
    th = np.radians(30)
    c, s = np.cos(th), np.sin(th)
    shift = np.array([2.0, -1.0])
    g.poses = np.column_stack([c * xy[:, 0] - s * xy[:, 1] + shift[0],
                               s * xy[:, 0] + c * xy[:, 1] + shift[1],
                               g.poses[:, 2] + th])
    write_graph(tmp_path / "b.g2o", g)
    R = np.array([[c, -s], [s, c]])
    off = np.linalg.norm(xy @ (R - np.eye(2)).T + shift, axis=1)
    for align in ("se2", "none"):
        out = tmp_path / align
        r = loctool("evaluate", tmp_path / "b.g2o", "--ref", tmp_path / "a.g2o", "--align",
                    align, "--max-diff", "0.1", "-o", out)
        assert r.code == 0, r
        m = json.loads((out / "metrics.json").read_text())
        assert m["associated"] == g.n
        if align == "se2":
            assert m["ate_rmse_m"] < 1e-9 and m["ape_rotation_deg"]["max"] < 1e-6
            continue
        want = {"rmse": np.sqrt(np.mean(off ** 2)), "mean": off.mean(), "max": off.max(),
                "min": off.min(), "median": np.median(off)}
        for key, v in want.items():
            assert m["ape_translation_m"][key] == pytest.approx(v, rel=1e-6), key
        assert m["ate_rmse_m"] == pytest.approx(want["rmse"], rel=1e-6)
        for key in ("min", "max"):
            assert m["ape_rotation_deg"][key] == pytest.approx(30.0, abs=1e-4), key


def test_evaluate_stage_is_a_library_call():
    """`evaluate(est, ref, cfg)` on trajectories in memory: errors.csv as a table (the
    stamp to 9 decimals, the errors to 9 digits, nan where a pose starts no RPE pair), the
    figure as a description; relations alone give their summary without a reference."""
    from loctool.pipeline.evaluate import EvaluateConfig, PoseTrack, evaluate

    n = 50
    t = np.arange(n) * 0.1
    ref = np.tile(np.eye(4), (n, 1, 1))
    ref[:, 0, 3] = t
    est = ref.copy()
    est[:, 1, 3] = 0.01
    cfg = EvaluateConfig(rpe_delta=2)
    res = evaluate(PoseTrack("e.tum", "e.tum", t, est, "tum"),
                   PoseTrack("r.tum", "r.tum", t, ref, "tum"), cfg)
    assert res.metrics["associated"] == n
    assert res.metrics["ate_rmse_m"] == pytest.approx(0.01)
    table = res.tables["errors.csv"]
    assert list(table.columns) == ["stamp_s", "ape_translation_m", "ape_rotation_deg",
                                   "rpe_translation_m", "rpe_rotation_deg"]
    assert table.formats["stamp_s"] == "%.9f" and table.formats["rpe_rotation_deg"] == "%.9g"
    assert np.isnan(table.columns["rpe_translation_m"][1])      # pairs start every 2nd pose
    assert res.figures["evaluate.png"].args["title"] == "e.tum vs r.tum"
    rel = np.column_stack([t[:10], t[10:20], np.full(10, 1.0), np.zeros((10, 5))])
    only = evaluate(PoseTrack("e.tum", "e.tum", t, est, "tum"), None, cfg, relations=rel)
    assert only.summary.startswith("relations: ") and only.metrics["estimate"]["poses"] == n


# -- unit tests of the pieces against evo's own functions and hand-made cases -------------

def _random_path(seed, n=60):
    """A 3D trajectory (n, 4, 4) with uneven steps and rotations."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.cumsum(rng.uniform(0, 0.6, (n, 3)) * rng.integers(0, 2, (n, 1)), axis=0)
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, (n, 3))).as_matrix()
    return T


@pytest.mark.parametrize("all_pairs", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_rpe_pairs_are_evos(seed, all_pairs):
    """rpe_pairs and rpe_pairs_by_path give evo's filter_pairs_by_index and
    filter_pairs_by_path pairs (tolerance 0.1 · delta in the all-pairs case, as evo's RPE
    command line sets it), for frame deltas 1–7 and path deltas 0.3–2.5 m."""
    from evo.core.filters import filter_pairs_by_index, filter_pairs_by_path

    from loctool.pipeline.evaluate import rpe_pairs, rpe_pairs_by_path

    T = _random_path(seed)
    poses = list(T)
    for delta in (1, 2, 3, 7):
        i, j = rpe_pairs(len(T), delta, all_pairs)
        assert list(zip(i.tolist(), j.tolist())) == filter_pairs_by_index(poses, delta,
                                                                          all_pairs)
    for delta in (0.3, 1.0, 2.5):
        i, j = rpe_pairs_by_path(T, delta, all_pairs)
        want = filter_pairs_by_path(poses, delta, 0.1 * delta if all_pairs else 0.0,
                                    all_pairs)
        assert list(zip(i.tolist(), j.tolist())) == [tuple(p) for p in want], delta
        assert i.dtype == np.int64 and j.dtype == np.int64
    i, j = rpe_pairs_by_path(T, 1e6, all_pairs)          # longer than the path: no pair
    assert i.size == j.size == 0 and i.dtype == np.int64 and j.dtype == np.int64


def test_rpe_refuses_fractional_frames_and_no_pairs():
    from loctool.pipeline.errors import DataError
    from loctool.pipeline.evaluate import rpe

    T = _random_path(0, 5)
    for bad in (0.5, 1.5, 0):
        with pytest.raises(DataError, match="whole number of frames"):
            rpe(T, T, bad)
    with pytest.raises(DataError, match="no RPE pair is 9 frames apart among the 5"):
        rpe(T, T, 9)
    t, r, i = rpe(T, T, 1)
    np.testing.assert_allclose(t, 0.0, atol=1e-12)
    np.testing.assert_allclose(r, 0.0, atol=1e-7)
    assert i.tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("est, ref, want", [
    ([], [0.0, 1.0], "one of the trajectories is empty"),
    ([0.0, 1.0], [], "one of the trajectories is empty"),
    ([0.0, 100.0, 200.0], [0.0, 0.1, 0.2], "the estimate's stamps look 1000 times the "
     "reference's: stamps in ms?"),
    ([0.0, 0.1, 0.2], [0.0, 100.0, 200.0], "the reference's stamps look 1000 times the "
     "estimate's: stamps in ms?"),
    ([0.0, 1e5, 2e5], [0.0, 0.1, 0.2], "the estimate's stamps look 1e+06 times the "
     "reference's: stamps in µs?"),
    ([0.0, 1e-7, 2e-7], [0.0, 100.0, 200.0], "the reference's stamps look 1e+09 times the "
     "estimate's: stamps in ns?"),
    ([0.0, 0.1, 0.2], [5.0, 5.1, 5.2], "the time ranges do not overlap (estimate "
     "0.000..0.200 s, reference 5.000..5.200 s): a clock offset of about 5.000 s? (--offset)"),
    ([5.0, 5.1, 5.2], [0.0, 0.1, 0.2], "the time ranges do not overlap (estimate "
     "5.000..5.200 s, reference 0.000..0.200 s): a clock offset of about -5.000 s? "
     "(--offset)"),
    ([0.0, 0.1, 0.2, 0.3], [0.05, 0.15, 0.25], "the stamps are 0.1000 s and 0.1000 s apart, "
     "max difference 0.01 s: raise --max-diff, or look for an offset between the clocks "
     "(--offset)"),
    # one stamp each: no spacing to compare, the ranges overlap
    ([0.0], [0.0], "the stamps are 0.0000 s and 0.0000 s apart, max difference 0.01 s: raise "
     "--max-diff, or look for an offset between the clocks (--offset)"),
    # spacings 2.5 and 0.5 times 1000 apart are not taken for units
    ([0.0, 2500.0], [0.0, 1.0], "the stamps are 2500.0000 s and 1.0000 s apart, max "
     "difference 0.01 s: raise --max-diff, or look for an offset between the clocks "
     "(--offset)"),
])
def test_association_hint_names_the_cause(est, ref, want):
    from loctool.pipeline.evaluate import association_hint

    assert association_hint(np.array(est), np.array(ref), 0.01) == want


@pytest.mark.parametrize("est_step, ref_step, unit", [
    (500.0, 1.0, None), (2000.0, 1.0, None), (1.0, 500.0, None), (1.0, 2000.0, None),
    (1.0, 2500.0, None), (2_000_000_001.0, 1.0, None), (1_999_999_999.0, 1.0, "ns"),
    (501.0, 1.0, "ms"), (1.0, 1999.0, "ms"),
])
def test_association_hint_units_only_strictly_within_a_factor_of_two(est_step, ref_step,
                                                                      unit):
    """A spacing ratio is read as ms, µs or ns only strictly between half and twice 10³,
    10⁶, 10⁹ (either way round): 500 and 2,000 times are not, 501 and 1,999 are."""
    from loctool.pipeline.evaluate import association_hint

    hint = association_hint(np.array([0.0, est_step]), np.array([0.0, ref_step]), 0.01)
    assert (hint.endswith(f"stamps in {unit}?") if unit else "stamps in" not in hint), hint


def test_associate_takes_the_shorter_trajectorys_stamps():
    """associate pairs each stamp of the shorter trajectory with the nearest of the longer
    (evo's rule; the estimate's on a tie of lengths), after adding the offset; fewer than
    three matches is a DataError that carries the hint."""
    from evo.core.sync import matching_time_indices

    from loctool.pipeline.errors import DataError
    from loctool.pipeline.evaluate import associate

    rng = np.random.default_rng(3)
    for n_est, n_ref in ((40, 25), (25, 40), (30, 30)):
        te = np.sort(rng.uniform(0, 10, n_est))
        tr = np.sort(rng.uniform(0, 10, n_ref)) + 0.5
        est, ref = _random_path(1, n_est), _random_path(2, n_ref)
        pair = associate(te, est, tr, ref, max_diff=0.2, offset=0.5)
        if n_est <= n_ref:
            ie, ir = matching_time_indices(te + 0.5, tr, 0.2)
        else:
            ir, ie = matching_time_indices(tr, te + 0.5, 0.2)
        assert pair.est_index.tolist() == list(ie)
        np.testing.assert_array_equal(pair.est, est[ie])
        np.testing.assert_array_equal(pair.ref, ref[ir])
        np.testing.assert_array_equal(pair.stamps, tr[ir])
    t = np.arange(5.0)
    with pytest.raises(DataError, match="only 2 stamps matched within 0.01 s: "):
        associate(t[:2], _random_path(0, 2), t, _random_path(1, 5))
    three = associate(t[:3], _random_path(0, 3), t, _random_path(1, 5))
    assert len(three.stamps) == 3


def test_planar_nees_by_hand():
    """planar_nees: errors (0.1, −0.2, 0.05 rad) against diag(0.01, 0.04, 0.0025) give
    1 + 1 + 1 = 3 per pose; a heading error across ±π is wrapped (3.1 vs −3.1: 0.0832 rad);
    a singular covariance is left out and counted; the share inside χ²₃'s 95% interval
    (scipy) of the mean."""
    from scipy.stats import chi2

    from loctool.pipeline.evaluate import planar_nees

    def pose(x, y, th):
        T = np.eye(4)
        T[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
        T[0, 3], T[1, 3] = x, y
        return T

    ref = np.stack([pose(0, 0, 0.2), pose(1, 2, 3.1), pose(3, 3, 0.0)])
    est = np.stack([pose(0.1, -0.2, 0.25), pose(1.1, 1.8, 3.1 + 0.05 - 2 * np.pi),
                    pose(3, 3, 0.0)])
    cov = np.stack([np.diag([0.01, 0.04, 0.0025])] * 2 + [np.diag([1.0, 1.0, 0.0])])
    out = planar_nees(est, ref, cov)
    assert out["poses"] == 2 and out["singular_covariances"] == 1
    assert out["nees_mean"] == pytest.approx(3.0, rel=1e-9)
    assert out["nees_bound_low"] == pytest.approx(chi2.ppf(0.025, 3))
    assert out["nees_bound_high"] == pytest.approx(chi2.ppf(0.975, 3))
    assert out["nees_share_inside"] == 1.0
    lo = planar_nees(est, ref, cov * 1e4)        # NEES 3e-4 per pose: below the interval
    assert lo["nees_mean"] == pytest.approx(3e-4) and lo["nees_share_inside"] == 0.0
    assert planar_nees(est[2:], ref[2:], cov[2:]) == {"poses": 0, "singular_covariances": 1}
    # a covariance singular only relative to its scale (1e-13 of its largest entry)
    tiny = np.stack([np.diag([1e6, 1e6, 1e-7])])
    assert planar_nees(est[:1], ref[:1], tiny)["singular_covariances"] == 1


@pytest.mark.parametrize("order", ["expected_first", "expected_last"])
def test_relations_metric_by_hand(order):
    """Three poses on the x axis at 0, 1, 3 m (stamps 0, 1, 2 s) and three relations
    (t1, t2, x, y, z, roll, pitch, yaw): 0→1 s expecting 1 m (no error), 0→2 s expecting
    2.5 m and a 0.1 rad yaw (error 0.5 m and 0.1 rad, or, composed the other way, the
    translation (3 − 2.5 cos 0.1, 2.5 sin 0.1)), 1→2.5 s expecting 2 m (2.5 s lies past the
    last pose, which it is clamped to: no error, one stamp outside). Means and the n − 1
    standard deviations of [0, e, 0]: e/3 and e/√3."""
    from loctool.pipeline.errors import DataError
    from loctool.pipeline.evaluate import relations_metric

    stamps = np.array([0.0, 1.0, 2.0])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 3.0]
    rel = np.array([[0, 1, 1.0, 0, 0, 0, 0, 0], [0, 2, 2.5, 0, 0, 0, 0, 0.1],
                    [1, 2.5, 2.0, 0, 0, 0, 0, 0]])
    out = relations_metric(stamps, poses, rel, order)
    e_t = 0.5 if order == "expected_first" else np.sqrt(15.25 - 15 * np.cos(0.1))
    e_r = np.degrees(0.1)
    assert out["relations"] == 3 and out["stamps_outside_trajectory"] == 1
    assert out["order"] == order
    for key, e in (("translation_m", e_t), ("translation_squared_m2", e_t ** 2),
                   ("rotation_deg", e_r), ("rotation_squared_deg2", e_r ** 2)):
        assert out[key]["mean"] == pytest.approx(e / 3, rel=1e-9), key
        assert out[key]["std"] == pytest.approx(e / np.sqrt(3), rel=1e-9), key
    early = rel.copy()
    early[0, 0] = -1.0                  # before the first pose: clamped to it, and counted
    assert relations_metric(stamps, poses, early)["stamps_outside_trajectory"] == 2
    with pytest.raises(DataError, match="at least two relations"):
        relations_metric(stamps, poses, rel[:1])


def test_interpolate_se3_clamps_outside_and_slerps_inside():
    """interpolate_se3 at a quarter of the way between two poses (1 m apart, yaw 0 and
    0.8 rad): position a quarter of the way, yaw 0.2 rad; before the first and after the
    last stamp, the end poses themselves."""
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.evaluate import interpolate_se3

    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, :3, 3] = [1.0, 2.0, -1.0]
    poses[1, :3, :3] = Rotation.from_euler("z", 0.8).as_matrix()
    got = interpolate_se3(np.array([10.0, 14.0]), poses, np.array([11.0, 5.0, 20.0]))
    np.testing.assert_allclose(got[0, :3, 3], [0.25, 0.5, -0.25], rtol=1e-12)
    np.testing.assert_allclose(got[0, :3, :3], Rotation.from_euler("z", 0.2).as_matrix(),
                               atol=1e-12)
    np.testing.assert_allclose(got[1], poses[0], atol=1e-12)
    np.testing.assert_allclose(got[2], poses[1], atol=1e-12)
    np.testing.assert_array_equal(got[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)))


@pytest.mark.parametrize("mode", ["none", "origin", "se3", "sim3"])
@pytest.mark.parametrize("n", [-1, 0, 6, 1000])
def test_align_is_evos(mode, n):
    """align against evo's PoseTrajectory3D.align (Umeyama on the first n poses, with scale
    for sim3; n ≤ 0: all) and align_origin, on a trajectory that is the reference moved by a
    rigid transform and a scale 1.3 plus noise; the returned scale is evo's (1 unless sim3)."""
    from evo.core.trajectory import PoseTrajectory3D
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.evaluate import align

    rng = np.random.default_rng(7)
    ref = _random_path(3, 30)
    G = np.eye(4)
    G[:3, :3] = Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix()
    G[:3, 3] = [4.0, -2.0, 0.5]
    est = G @ ref
    est[:, :3, 3] = 1.3 * est[:, :3, 3] + rng.normal(0, 0.05, (30, 3))
    got, scale = align(est, ref, mode, n)
    t = np.arange(30.0)
    theirs = PoseTrajectory3D(poses_se3=list(est), timestamps=t)
    want_scale = 1.0
    if mode == "origin":
        theirs.align_origin(PoseTrajectory3D(poses_se3=list(ref), timestamps=t))
    elif mode != "none":
        _, _, s = theirs.align(PoseTrajectory3D(poses_se3=list(ref), timestamps=t),
                               correct_scale=mode == "sim3", n=n if n > 0 else -1)
        want_scale = s if mode == "sim3" else 1.0
    np.testing.assert_allclose(got, np.array(theirs.poses_se3), rtol=1e-9, atol=1e-9)
    assert scale == pytest.approx(want_scale, rel=1e-9)
    if mode == "none":
        assert got is not est


def test_association_on_ties_and_exact_bounds_equals_evos():
    """associate_nearest against evo's matching_time_indices where its rules decide: stamps
    on a 0.125 s grid (exact in binary) with max_diff 0.25 s, so differences of exactly
    max_diff, stamps halfway between two (ties), and stamps exactly max_diff outside the
    other's range all occur; and empty or one-stamp trajectories (int64 indices)."""
    from evo.core.sync import matching_time_indices

    rng = np.random.default_rng(11)
    for _ in range(200):
        a = np.unique(rng.integers(0, 40, rng.integers(1, 12)) * 0.125)
        b = np.unique(rng.integers(-4, 44, rng.integers(1, 12)) * 0.125)
        i, j = associate_nearest(a, b, 0.25)
        ei, ej = matching_time_indices(a, b, 0.25)
        assert (i.tolist(), j.tolist()) == (list(ei), list(ej)), (a, b)
        assert i.dtype == np.int64 and j.dtype == np.int64
    for a, b in (([], [1.0]), ([1.0], []), ([], [])):
        i, j = associate_nearest(np.array(a), np.array(b), 0.25)
        assert i.shape == j.shape == (0,) and i.dtype == j.dtype == np.int64
    i, j = associate_nearest(np.array([1.0]), np.array([1.25]), 0.25)
    assert (i.tolist(), j.tolist()) == ([0], [0])


# -- the survivors of `make mutate MODULE=evaluate`: defaults, bounds and the stage's output

def _devkit_drift(est, ref, lengths, step=10):
    """KITTI's devkit (evaluate_odometry.cpp) in plain loops: trajectoryDistances,
    lastFrameFromSegmentLength (first frame whose distance exceeds the start's + len),
    pose_error = (res_i⁻¹ res_j)⁻¹ (gt_i⁻¹ gt_j), rotationError = acos of the clamped
    ½(trace − 1), translationError = |t|; errors divided by len, all of them averaged."""
    dist = [0.0]
    for k in range(1, len(ref)):
        dist.append(dist[-1] + float(np.linalg.norm(ref[k, :3, 3] - ref[k - 1, :3, 3])))
    errors = []
    for first in range(0, len(ref), step):
        for length in lengths:
            last = next((k for k in range(first, len(ref)) if dist[k] > dist[first] + length),
                        -1)
            if last == -1:
                continue
            d_gt = np.linalg.inv(ref[first]) @ ref[last]
            d_res = np.linalg.inv(est[first]) @ est[last]
            err = np.linalg.inv(d_res) @ d_gt
            c = 0.5 * (err[0, 0] + err[1, 1] + err[2, 2] - 1.0)
            r = np.arccos(max(min(c, 1.0), -1.0))
            t = np.sqrt(err[0, 3] ** 2 + err[1, 3] ** 2 + err[2, 3] ** 2)
            errors.append((length, t / length, r / length))
    return errors


@pytest.mark.parametrize("step", [10, 3])
def test_kitti_drift_is_the_devkits_loops(step):
    """kitti_drift on a 3D path (uneven steps, all three rotation axes) and a noisy,
    drifting estimate of it, against the devkit's loops above: the means over all segments
    (translation %, rotation deg/m), the segment counts, and each length's own means; the
    lengths in any order (a length too long for the path is skipped, not the end)."""
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.evaluate import kitti_drift

    rng = np.random.default_rng(21)
    ref = _random_path(4, 80)
    est = ref.copy()
    est[:, :3, 3] += np.cumsum(rng.normal(0, 0.05, (80, 3)), axis=0)
    est[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, (80, 3))).as_matrix() @ ref[
        :, :3, :3]
    lengths = (1000.0, 9.0, 2.0, 5.0)                   # 1000 m: longer than the path
    want = _devkit_drift(est, ref, lengths, step)
    got = kitti_drift(est, ref, lengths) if step == 10 else kitti_drift(est, ref, lengths,
                                                                          step)
    assert got["segments"] == len(want) > 20
    t = np.array([w[1] for w in want])
    r = np.array([w[2] for w in want])
    assert got["translation_pct"] == pytest.approx(100 * t.mean(), rel=1e-12)
    assert got["rotation_deg_per_m"] == pytest.approx(np.degrees(r.mean()), rel=1e-10)
    assert sorted(got["per_length"]) == ["2", "5", "9"]
    for L in (2.0, 5.0, 9.0):
        mine = [w for w in want if w[0] == L]
        v = got["per_length"][f"{L:g}"]
        assert v["segments"] == len(mine) > 0
        assert v["translation_pct"] == pytest.approx(100 * np.mean([w[1] for w in mine]),
                                                     rel=1e-12)
        assert v["rotation_deg_per_m"] == pytest.approx(
            np.degrees(np.mean([w[2] for w in mine])), rel=1e-10)


def test_kitti_drift_half_turn_and_no_error_are_clamped():
    """Round-off pushes ½(trace − 1) past ±1 and the devkit clamps it: an estimate that
    turns by π (about (9, 1, 1)/√83, where scipy's matrix gives ½(trace − 1) < −1) halfway
    along a straight 12 m path gives each 5 m segment (6 frames) the rotation error π / 5
    rad/m = 36 °/m and no translation error; an estimate equal to a reference turning
    about all axes gives a finite drift of zero (½(trace − 1) > 1 there by round-off)."""
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.evaluate import kitti_drift

    ref = np.tile(np.eye(4), (12, 1, 1))
    ref[:, 0, 3] = np.arange(12.0)
    est = ref.copy()
    half = Rotation.from_rotvec(np.pi * np.array([9.0, 1.0, 1.0]) / np.sqrt(83.0))
    est[6:, :3, :3] = half.as_matrix()
    assert 0.5 * (np.trace(half.as_matrix()) - 1.0) < -1.0    # the case the clamp is for
    got = kitti_drift(est, ref, (5.0,), step=1)
    assert got["segments"] == 6                              # from frames 0..5 to 6..11
    assert got["rotation_deg_per_m"] == pytest.approx(36.0, rel=1e-12)
    assert got["translation_pct"] == pytest.approx(0.0, abs=1e-12)
    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (40, 1, 1))
    T[:, 0, 3] = np.arange(40.0)
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1.0, (40, 3))).as_matrix()
    same = kitti_drift(T, T.copy(), (5.0,))
    assert np.isfinite(same["rotation_deg_per_m"]) and same["rotation_deg_per_m"] < 1e-6
    assert same["translation_pct"] < 1e-12 and same["segments"] == 4


def test_path_pairs_on_exact_distances_are_evos():
    """rpe_pairs_by_path where evo's comparisons decide, on positions whose path lengths are
    exact in binary: 0.5 m steps reach delta = 1 m exactly (a pair, as evo's >=), 11 m
    steps are exactly the tolerance 0.1 · 10 m from delta = 10 m (a pair, as evo's
    <=), delta 0 pairs every pose with the next; ties are broken as evo's; consecutive
    pairs by default."""
    from evo.core.filters import filter_pairs_by_path

    from loctool.pipeline.evaluate import rpe_pairs_by_path

    def line(step, n):
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, 0, 3] = np.arange(n) * step
        return T

    def pairs(i, j):
        return list(zip(i.tolist(), j.tolist()))

    half = line(0.5, 9)
    assert pairs(*rpe_pairs_by_path(half, 1.0)) == [(0, 2), (2, 4), (4, 6), (6, 8)]
    assert pairs(*rpe_pairs_by_path(half, 1.0)) == filter_pairs_by_path(list(half), 1.0)
    for T in (half, _random_path(2, 20)):
        assert pairs(*rpe_pairs_by_path(T, 0.0)) == filter_pairs_by_path(list(T), 0.0) \
            == [(k, k + 1) for k in range(len(T) - 1)]
    eleven = line(11.0, 4)
    got = pairs(*rpe_pairs_by_path(eleven, 10.0, True))
    assert got == [(0, 1), (1, 2), (2, 3)]
    assert got == [tuple(p) for p in filter_pairs_by_path(list(eleven), 10.0, 1.0, True)]
    # 0.1 m steps and delta 0.25 m: two candidates tie (0.2 and 0.3 m), the rounding of the
    # path distances, summed from 0 as evo sums them, decides (tolerance 0.5 · delta)
    tenth = line(0.1, 40)
    got = pairs(*rpe_pairs_by_path(tenth, 0.25, True, rel_tol=0.5))
    assert got == [tuple(p) for p in filter_pairs_by_path(list(tenth), 0.25, 0.125, True)]
    assert {j - i for i, j in got} == {2, 3}


def test_rpe_defaults_and_all_pairs_are_evos():
    """rpe's defaults are one frame and consecutive pairs, rpe_pairs' consecutive pairs;
    with all_pairs (frames and metres) rpe gives evo's RPE (all_pairs=True, relative
    tolerance 0.1) translation and rotation errors, pair for pair."""
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    from loctool.pipeline.evaluate import rpe, rpe_pairs

    ref = _random_path(5, 30)
    est = _random_path(6, 30)
    t, r, i = rpe(est, ref)
    assert i.tolist() == list(range(29))
    t1, r1, _ = rpe(est, ref, 1, False)
    np.testing.assert_array_equal(t, t1)
    np.testing.assert_array_equal(r, r1)
    assert [a.tolist() for a in rpe_pairs(7, 2)] == [[0, 2, 4], [2, 4, 6]]
    assert rpe(est, ref, 2)[2].tolist() == list(range(0, 28, 2))
    paths = (PosePath3D(poses_se3=list(ref)), PosePath3D(poses_se3=list(est)))
    for delta, unit, u in ((3, "frames", metrics.Unit.frames), (1.5, "m", metrics.Unit.meters)):
        tr, rr, i = rpe(est, ref, delta, True, unit)
        assert len(i) > len(rpe(est, ref, delta, False, unit)[2])       # more than consecutive
        for rel, mine in ((metrics.PoseRelation.translation_part, tr),
                          (metrics.PoseRelation.rotation_angle_rad, rr)):
            m = metrics.RPE(rel, delta=delta, delta_unit=u, rel_delta_tol=0.1, all_pairs=True)
            m.process_data(paths)
            assert len(mine) == len(m.error), unit
            np.testing.assert_allclose(mine, m.error, rtol=1e-9, atol=1e-12)


def test_associate_defaults_precision_and_duplicate_stamps():
    """associate without an offset pairs equal stamps as they are; integer stamps give float
    stamps (F64); float32 estimate stamps are shifted in double precision (an offset of
    0.3 s on 1000, 1001, … s meets the reference's 1000.3, 1001.3, … s within 1 µs, where
    float32 would be 12 µs off); a duplicated stamp of the longer trajectory is paired as
    evo pairs it (its last copy)."""
    from evo.core.sync import matching_time_indices

    from loctool.pipeline.evaluate import associate

    est, ref = _random_path(1, 6), _random_path(2, 6)
    t = np.arange(6)
    pair = associate(t, est, t, ref)
    assert pair.est_index.tolist() == list(range(6))
    np.testing.assert_array_equal(pair.stamps, t)
    assert pair.stamps.dtype == np.float64
    e32 = (1000.0 + np.arange(6)).astype(np.float32)
    pair = associate(e32, est, 1000.3 + np.arange(6), ref, max_diff=1e-6, offset=0.3)
    assert pair.est_index.tolist() == list(range(6))
    np.testing.assert_array_equal(pair.ref, ref)
    short = np.array([0.0, 1.0, 2.0, 3.0])
    long = np.array([0.0, 1.0, 1.0, 2.0, 2.0, 2.0, 3.0, 4.0])
    i, j = associate_nearest(short, long, 0.01)
    ei, ej = matching_time_indices(short, long, 0.01)
    assert (i.tolist(), j.tolist()) == (list(ei), list(ej)) == ([0, 1, 2, 3], [0, 2, 5, 6])


def test_align_se2_keeps_height_and_one_pose_shifts():
    """se2 alignment on a 3D path: the estimate is the reference turned by 0.7 rad about z,
    shifted by (3, −1) in the plane and lifted by 0.4 m: aligned, x, y and the rotations are
    the reference's again, the height stays 0.4 m off (se2 does not touch z), the scale 1.
    se3 on n = 1 pose (evo refuses one: degenerate): one point fixes no rotation, the
    estimate is only shifted to put the first positions together."""
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.evaluate import align

    ref = _random_path(8, 25)
    G = np.eye(4)
    G[:3, :3] = Rotation.from_euler("z", 0.7).as_matrix()
    G[:3, 3] = [3.0, -1.0, 0.4]
    est = G @ ref
    got, scale = align(est, ref, "se2")
    assert scale == 1.0
    np.testing.assert_allclose(got[:, :2, 3], ref[:, :2, 3], atol=1e-12)
    np.testing.assert_allclose(got[:, 2, 3], ref[:, 2, 3] + 0.4, atol=1e-12)
    np.testing.assert_allclose(got[:, :3, :3], ref[:, :3, :3], atol=1e-12)
    got, scale = align(est, ref, "se3", 1)
    assert scale == 1.0
    np.testing.assert_allclose(got[:, :3, :3], est[:, :3, :3], atol=1e-15)
    np.testing.assert_allclose(got[:, :3, 3], est[:, :3, 3] + (ref[0, :3, 3] - est[0, :3, 3]),
                               atol=1e-12)


def test_statistics_in_double_precision_and_angle_of_one_matrix():
    """statistics of a float32 vector are those of its values in double precision (Python's
    statistics module: fmean, median, pstdev; sums by math.fsum); rotation_angle of a single
    3 × 3 matrix is its angle (Rz(0.3): 0.3 rad)."""
    import math
    import statistics as st

    from scipy.spatial.transform import Rotation

    from loctool.pipeline.evaluate import rotation_angle, statistics

    e = np.random.default_rng(4).uniform(0, 1, 101).astype(np.float32)
    v = [float(x) for x in e]
    got = statistics(e)
    sse = math.fsum(x * x for x in v)
    want = {"rmse": math.sqrt(sse / len(v)), "mean": st.fmean(v), "median": st.median(v),
            "std": st.pstdev(v), "min": min(v), "max": max(v), "sse": sse}
    for key, w in want.items():
        assert got[key] == pytest.approx(w, rel=1e-12), key
    assert rotation_angle(Rotation.from_euler("z", 0.3).as_matrix()) == pytest.approx(
        0.3, rel=1e-12)


def _planar(x, y, th):
    """(N, 4, 4) planar poses from arrays of x, y and heading."""
    x, y, th = np.broadcast_arrays(*(np.asarray(v, float) for v in (x, y, th)))
    T = np.tile(np.eye(4), (x.size, 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = np.cos(th), -np.sin(th), np.sin(th), \
        np.cos(th)
    T[:, 0, 3], T[:, 1, 3] = x, y
    return T


def test_planar_nees_singularity_is_relative_to_each_covariance():
    """planar_nees judges each covariance by its own scale: a tiny but well-conditioned one
    (1e-14 m², errors 1e-7 m: NEES 1 + 1 + 1 = 3) counts, as does a 1e-7 one beside a 1e6
    one (per pose, not over all); a smallest eigenvalue exactly 1e-12 of the largest is
    singular (strictly above is required); the interval follows level (0.9: scipy's
    χ²₃ 5 % and 95 % points)."""
    from scipy.stats import chi2

    from loctool.pipeline.evaluate import planar_nees

    ref = _planar([0.0, 1.0], [0.0, 2.0], [0.1, -3.0])
    est = _planar([1e-7, 1.0 + 2e-7], [-2e-7, 2.0 - 1e-7], [0.1 + 1e-7, -3.0 - 3e-7])
    tiny = np.stack([np.diag([1e-14, 4e-14, 1e-14]), np.diag([4e-14, 1e-14, 9e-14])])
    out = planar_nees(est, ref, tiny)
    assert out["poses"] == 2 and out["singular_covariances"] == 0
    assert out["nees_mean"] == pytest.approx(3.0, rel=1e-6)
    mixed = np.stack([np.diag([1e6, 1e6, 1e6]), np.diag([1e-7, 1e-7, 1e-7])])
    out = planar_nees(est, ref, mixed)
    assert out["poses"] == 2        # NEES (1 + 4 + 1)·1e-14 / 1e6 and (4 + 1 + 9)·1e-14 / 1e-7
    assert out["nees_mean"] == pytest.approx((6e-14 / 1e6 + 14e-14 / 1e-7) / 2, rel=1e-6)
    edge = np.stack([np.diag([1.0, 1.0, 1e-12]), np.diag([1.0, 1.0, 1.0])])
    assert np.linalg.eigvalsh(edge[0]).min() == 1e-12 * 1.0
    out = planar_nees(est, ref, edge)
    assert out["poses"] == 1 and out["singular_covariances"] == 1
    out = planar_nees(est, ref, tiny, level=0.9)
    assert (out["nees_bound_low"], out["nees_bound_high"]) == pytest.approx(
        (chi2.ppf(0.05, 3), chi2.ppf(0.95, 3)), rel=1e-12)


def test_relations_metric_default_order_and_two_relations():
    """relations_metric's default order is expected_first (error 0.5 m on the by-hand case
    of test_relations_metric_by_hand); two relations are enough: the errors 0 and 0.5 m
    have mean 0.25 and n − 1 standard deviation 0.5/√2."""
    from loctool.pipeline.evaluate import relations_metric

    stamps = np.array([0.0, 1.0, 2.0])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 3.0]
    rel = np.array([[0, 1, 1.0, 0, 0, 0, 0, 0], [0, 2, 2.5, 0, 0, 0, 0, 0.1]])
    out = relations_metric(stamps, poses, rel)
    assert out["order"] == "expected_first" and out["relations"] == 2
    assert out["translation_m"]["mean"] == pytest.approx(0.25, rel=1e-12)
    assert out["translation_m"]["std"] == pytest.approx(0.5 / np.sqrt(2), rel=1e-12)


def test_association_hint_two_million_is_not_microseconds():
    """A spacing ratio of exactly 2·10⁶ lies outside µs's open interval (5·10⁵, 2·10⁶)."""
    from loctool.pipeline.evaluate import association_hint

    hint = association_hint(np.array([0.0, 2e6]), np.array([0.0, 1.0]), 0.01)
    assert "stamps in" not in hint and hint.startswith("the stamps are 2000000.0000 s")


def _line_tracks(n=20, stretch=1.1, est_stamps=None):
    """A reference along x at 1 m per 0.1 s frame and an estimate stretched by `stretch`
    (pose k at x = stretch · k), as PoseTracks e.tum and r.tum."""
    from loctool.pipeline.evaluate import PoseTrack

    t = np.arange(n) * 0.1
    ref = np.tile(np.eye(4), (n, 1, 1))
    ref[:, 0, 3] = np.arange(n)
    est = ref.copy()
    est[:, 0, 3] *= stretch
    return (PoseTrack("e.tum", "e", t if est_stamps is None else est_stamps, est, "tum"),
            PoseTrack("r.tum", "r", t, ref, "kitti"))


def test_evaluate_stage_metrics_summary_table_and_figure_by_hand():
    """evaluate on a 10 % stretched straight estimate (20 poses): APE of pose k 0.1 k m (RMSE
    0.1·√(Σk²/20) = 0.1·√123.5), RPE over 2 frames 0.2 m each; the metrics name the tracks
    (path, format, poses), the alignment, scale and RPE delta; the summary says so in one
    line; errors.csv holds the 0.2 m where each pair starts (every 2nd pose, or every pose
    with rpe_all_pairs); the figure gets the positions; no warning."""
    from loctool.pipeline.evaluate import EvaluateConfig, evaluate

    est, ref = _line_tracks()
    res = evaluate(est, ref, EvaluateConfig(rpe_delta=2))
    m = res.metrics
    assert m["estimate"] == {"path": "e.tum", "format": "tum", "poses": 20}
    assert m["reference"] == {"path": "r.tum", "format": "kitti", "poses": 20}
    assert (m["associated"], m["align"], m["scale"]) == (20, "none", 1.0)
    assert (m["rpe_delta"], m["rpe_delta_unit"]) == (2, "frames")
    rmse = 0.1 * np.sqrt(123.5)
    assert m["ate_rmse_m"] == pytest.approx(rmse, rel=1e-12)
    assert m["rpe_translation_m"]["rmse"] == pytest.approx(0.2, rel=1e-12)
    assert res.summary == (f"20 poses associated; APE RMSE {rmse:.6g} m, RPE RMSE 0.2 m / 2 "
                           "frames")
    assert res.warnings == []
    rpe_t = res.tables["errors.csv"].columns["rpe_translation_m"]
    starts = np.arange(0, 17, 2)                                 # pairs (0, 2) … (16, 18)
    np.testing.assert_allclose(rpe_t[starts], 0.2, rtol=1e-12)
    assert np.isnan(np.delete(rpe_t, starts)).all()
    args = res.figures["evaluate.png"].args
    np.testing.assert_array_equal(args["est_xyz"], est.poses[:, :3, 3])
    np.testing.assert_array_equal(args["ref_xyz"], ref.poses[:, :3, 3])
    every = evaluate(est, ref, EvaluateConfig(rpe_delta=2, rpe_all_pairs=True))
    rpe_t = every.tables["errors.csv"].columns["rpe_translation_m"]
    np.testing.assert_allclose(rpe_t[:18], 0.2, rtol=1e-12)   # pairs (0, 2) … (17, 19)
    assert np.isnan(rpe_t[18:]).all()


def test_evaluate_aligns_on_the_first_n_poses():
    """align_n: an estimate equal to a 3D reference for its first 5 poses and 1 m off in x
    after them, aligned (se3) on those 5, stays put: APE 0 m five times and 1 m fifteen
    times (RMSE √0.75, mean 0.75, median 1)."""
    from loctool.pipeline.evaluate import EvaluateConfig, PoseTrack, evaluate

    k = np.arange(20.0)
    t = 0.1 * k
    ref = np.tile(np.eye(4), (20, 1, 1))
    ref[:, :3, 3] = np.column_stack([k, np.sin(k), 0.1 * k ** 2])
    est = ref.copy()
    est[5:, 0, 3] += 1.0
    res = evaluate(PoseTrack("e", "e", t, est, "tum"), PoseTrack("r", "r", t, ref, "tum"),
                   EvaluateConfig(align="se3", align_n=5))
    ape = res.metrics["ape_translation_m"]
    assert ape["rmse"] == pytest.approx(np.sqrt(0.75), rel=1e-9)
    assert ape["mean"] == pytest.approx(0.75, rel=1e-9)
    assert ape["median"] == pytest.approx(1.0, rel=1e-9)
    assert ape["min"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("matched, warned", [(10, False), (9, True)])
def test_evaluate_warns_when_under_half_the_poses_match(matched, warned):
    """Of 20 estimate stamps only the first `matched` are within 0.01 s of the reference's
    (the rest lie halfway between two): fewer than half (9 of 20) is a warning, half (10)
    is not; a relation stamp outside the estimate's time range is a warning too, listed
    first, and with a reference the summary is the relations line, "; ", then the rest."""
    from loctool.pipeline.evaluate import EvaluateConfig, evaluate

    t = np.arange(20) * 0.1
    est, ref = _line_tracks(est_stamps=np.where(np.arange(20) < matched, t, t + 0.05))
    cfg = EvaluateConfig()
    res = evaluate(est, ref, cfg)
    assert res.metrics["associated"] == matched
    want = [f"only {matched} of 20 poses associated within 0.01 s"] if warned else []
    assert res.warnings == want
    rel = np.array([[0.0, 0.5, 5.5, 0, 0, 0, 0, 0], [0.1, 9.0, 2.0, 0, 0, 0, 0, 0]])
    alone = evaluate(est, None, cfg, relations=rel)
    outside = ("1 relation stamps lie outside e.tum's time range (the nearest end pose is "
               "used)")
    assert alone.warnings == [outside]
    both = evaluate(est, ref, cfg, relations=rel)
    assert both.warnings == [outside, *want]
    assert both.summary == f"{alone.summary}; {res.summary}"
    assert both.metrics["relations"] == alone.metrics["relations"]


def test_evaluate_passes_the_associated_poses_covariances():
    """With covariances (one per estimate pose) evaluate's NEES uses those of the associated
    poses: an estimate at twice the reference's rate whose poses at the reference's stamps
    are off by (0.1, −0.2) m and 0.05 rad, covariance diag(0.01, 0.04, 0.0025) there: NEES
    1 + 1 + 1 = 3 each; the poses between (far off, covariance 1e-6) are not associated."""
    from loctool.pipeline.evaluate import EvaluateConfig, PoseTrack, evaluate

    t = np.arange(20) * 0.1
    te = np.arange(40) * 0.05
    yaw = 0.1 * np.arange(20)
    ref = _planar(np.arange(20.0), np.ones(20), yaw)
    est = _planar(np.arange(0, 20, 0.5) + 5.0, np.zeros(40), np.zeros(40))
    est[::2] = _planar(np.arange(20.0) + 0.1, np.ones(20) - 0.2, yaw + 0.05)
    cov = np.tile(np.eye(3) * 1e-6, (40, 1, 1))
    cov[::2] = np.diag([0.01, 0.04, 0.0025])
    res = evaluate(PoseTrack("e", "e", te, est, "tum"), PoseTrack("r", "r", t, ref, "tum"),
                   EvaluateConfig(), covariances=cov)
    c = res.metrics["consistency"]
    assert (c["poses"], c["singular_covariances"]) == (20, 0)
    assert c["nees_mean"] == pytest.approx(3.0, rel=1e-9)
