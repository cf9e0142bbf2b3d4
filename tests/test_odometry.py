"""Odometry and its error model against ground truth (chapter's formulas, Bar-Shalom NEES)."""

from __future__ import annotations

import json

import numpy as np
from loctool.formats import load_dataset
from loctool.pipeline.metrics import chi2_interval, consistency, nees
from loctool.pipeline.odometry import integrate, wheel_increments
from loctool.pipeline.robot import RobotProfile
from loctool.pipeline.simulate import LaserSim, SimulateConfig, TrueErrors, simulate_run
from loctool.pipeline.worlds import RunPlan, World

from .logs_helpers import simulate


def test_jacobian_is_the_chapters():
    """F_u M equals the chapter's F_Δrl for the midpoint model."""
    from loctool.pipeline.odometry import _from_wheels

    robot = RobotProfile()
    b = robot.wheelbase
    ds_r, ds_l, th = 0.11, 0.07, 0.4
    ds, dth = (ds_r + ds_l) / 2, (ds_r - ds_l) / b
    m = th + dth / 2
    chapter = np.array([
        [0.5 * np.cos(m) - ds / (2 * b) * np.sin(m), 0.5 * np.cos(m) + ds / (2 * b) * np.sin(m)],
        [0.5 * np.sin(m) + ds / (2 * b) * np.cos(m), 0.5 * np.sin(m) - ds / (2 * b) * np.cos(m)],
        [1 / b, -1 / b]])
    Fu = np.array([[np.cos(m), -ds / 2 * np.sin(m)], [np.sin(m), ds / 2 * np.cos(m)], [0, 1]])
    M = np.array([[0.5, 0.5], [1 / b, -1 / b]])
    np.testing.assert_allclose(Fu @ M, chapter)
    # and Σ_u = M Σ_Δ Mᵀ as _from_wheels builds it
    inc = _from_wheels(np.array([0, 1]), np.array([ds_r]), np.array([ds_l]), robot, "t")
    S = np.diag([robot.k_r * ds_r, robot.k_l * ds_l])
    np.testing.assert_allclose(inc.cov[0], M @ S @ M.T)


def test_straight_line_uncertainty_grows_fastest_across_the_motion():
    robot = RobotProfile(k_r=1e-4, k_l=1e-4)
    n = 5000
    angles = np.cumsum(np.full((n, 2), 0.02), axis=0)  # both wheels forward, 7.5 m
    inc = wheel_increments(np.arange(n) * 10**7, angles, robot)
    P = integrate(inc).covariances[-1]
    assert P[1, 1] > 10 * P[0, 0]  # the chapter: errors perpendicular to motion grow faster


def _short_run(seed: int):
    world = World(np.array([[-50, -50, 50, -50.0]]))
    plan = RunPlan((0.0, 0.0, 0.0), ((6.0, 0.0), (6.0, 3.0), (2.0, 5.0)))
    cfg = SimulateConfig(errors=TrueErrors(k_r=1e-5, k_l=1e-5), laser=LaserSim(beams=2),
                         physics_rate_hz=100.0)
    return simulate_run(world, plan, cfg, RobotProfile(), np.random.default_rng(seed))


def test_covariance_is_consistent_over_100_seeded_runs():
    """Bar-Shalom: the run-averaged NEES lies inside [chi2_{3N}(.025)/N, chi2_{3N}(.975)/N]."""
    robot = RobotProfile()  # k_r = k_l = 1e-5 as the simulated robot's true slip
    step = 2  # odometry at 50 Hz from the 100 Hz encoder samples
    runs = []
    for seed in range(100):
        run = _short_run(seed)
        idx = np.arange(0, len(run.t_ns), step)
        inc = wheel_increments(run.t_ns[idx], run.wheel_angle[idx], robot)
        dr = integrate(inc)
        truth = run.true_pose[idx]
        err = dr.poses - truth
        err[:, 2] = np.arctan2(np.sin(err[:, 2]), np.cos(err[:, 2]))
        sel = np.arange(25, len(idx), 25)  # every 0.5 s, past the first steps
        runs.append(nees(err[sel], dr.covariances[sel]))
    t = min(len(r) for r in runs)
    c = consistency(np.array([r[:t] for r in runs]), dim=3)
    lo, hi = chi2_interval(3, 100)
    assert lo <= c["nees_mean"] <= hi, c
    assert c["nees_share_inside"] >= 0.8, c


def test_odometry_from_encoders_matches_the_robots_own(tmp_path):
    """Re-integrating the logged encoders gives the robot's published odometry."""
    log = simulate(tmp_path, "mcap")
    ds = load_dataset(log)
    w, o = ds.require("wheels"), ds.require("odometry")
    dr = integrate(wheel_increments(np.array(w.stamps), np.array(w["position"]), RobotProfile()))
    # the robot integrates at its 200 Hz control rate, the log has 20 Hz: centimetre agreement
    np.testing.assert_allclose(dr.poses[-1, :2], o["position"][-1, :2], atol=0.02)


def test_odometry_command_outputs(loctool, tmp_path):
    log = simulate(tmp_path, "ros1")
    out = tmp_path / "odo"
    r = loctool("odometry", log, "-o", out)
    assert r.code == 0, r
    rows = [line.split() for line in (out / "trajectory.tum").read_text().splitlines()]
    assert all(len(row) == 8 for row in rows)
    assert rows[0][0].count(".") == 1 and len(rows[0][0].split(".")[1]) == 9
    cov = np.load(out / "covariances.npy")
    assert cov.shape == (len(rows), 3, 3)
    m = json.loads((out / "metrics.json").read_text())
    for key in ("path_length_m", "final_position_error_m", "drift_percent", "nees_mean",
                "nees_share_inside_95", "ate_aligned_rmse_m"):
        assert key in m
    assert m["final_position_error_m"] < 0.2  # a 4.5 m route
    assert (out / "odometry.png").stat().st_size > 10_000


def test_odometry_without_motion_streams_names_the_topics(loctool, tmp_path):
    from rosbags.typesys import Stores, get_typestore

    from .test_logs import _mcap_with
    ts = get_typestore(Stores.ROS2_HUMBLE)
    hello = bytes(ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="x"),
                                   "std_msgs/msg/String"))
    log = _mcap_with(tmp_path, [("/chatter", "std_msgs/msg/String", hello)])
    r = loctool("odometry", log, "-o", tmp_path / "o")
    assert r.code == 1 and "no odometry stream (nor wheel encoders)" in r.err and "/chatter" in r.err
    assert not (tmp_path / "o").exists()


def test_husky_matches_robot_localization(loctool, shared_data, tmp_path):
    """robot_localization's test expects (-40.0454, -76.9988, -2.6974) within 1.0452 m."""
    target = np.array([-40.0454, -76.9988, -2.6974])
    bag = shared_data / "bags/ros1/husky_robot_localization_test1.bag"
    cfg = "configs/examples/husky_robot_localization_test1.yaml"
    out = tmp_path / "fused"
    r = loctool("odometry", bag, "--fuse", "imu", "--config", cfg, "-o", out)
    assert r.code == 0, r
    final = np.array(json.loads((out / "metrics.json").read_text())["final_position_m"])
    assert np.linalg.norm(final - target) < 1.0452
    assert json.loads((out / "metrics.json").read_text())["mode"] == "3d"
    assert np.load(out / "covariances.npy").shape[1:] == (6, 6)
    # without the IMU the planar twist alone ends far away (reported in the README)
    out2 = tmp_path / "plain"
    assert loctool("odometry", bag, "--config", cfg, "-o", out2).code == 0
    final2 = np.array(json.loads((out2 / "metrics.json").read_text())["final_position_m"])
    assert np.linalg.norm(final2 - target) > 10


def test_pose_increments_reproduce_the_poses(tmp_path):
    from loctool.pipeline.odometry import pose_increments
    from scipy.spatial.transform import Rotation

    ds = load_dataset(simulate(tmp_path, "mcap"))
    o = ds.require("odometry")
    yaw = Rotation.from_quat(np.array(o["orientation"])).as_euler("ZYX")[:, 0]
    xy = np.array(o["position"])[:, :2]
    dr = integrate(pose_increments(np.array(o.stamps), xy, yaw, RobotProfile()),
                   start=np.array([xy[0, 0], xy[0, 1], yaw[0]]))
    np.testing.assert_allclose(dr.poses[:, :2], xy, atol=0.01)
