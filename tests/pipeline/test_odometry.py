"""Odometry and its error model against ground truth (chapter's formulas, Bar-Shalom NEES)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from loctool.formats import load_dataset
from loctool.pipeline.metrics import chi2_interval, consistency, nees
from loctool.pipeline.odometry import integrate, wheel_increments
from loctool.pipeline.robot import RobotProfile
from loctool.pipeline.simulate import LaserSim, SimulateConfig, TrueErrors, simulate_run
from loctool.pipeline.worlds import RunPlan, World
from tests.logs_helpers import simulate
from tests.oracles import central


def test_one_step_is_the_chapters_midpoint_model():
    """One encoder step through wheel_increments and integrate, from a pose with a
    covariance: the pose is the chapter's midpoint model and Σ_p' = F_p Σ_p F_pᵀ +
    F_Δrl Σ_Δ F_Δrlᵀ with Σ_Δ = diag(k_r|Δs_r|, k_l|Δs_l|), F_p and F_Δrl the central
    differences of the pose integrate gives with respect to the start pose and the wheel
    travels (and Σ_u, the increments' covariance, the same with ∂u/∂(Δs_r, Δs_l))."""
    robot = RobotProfile(k_r=2e-4, k_l=1e-4)  # unequal, so that the wheels are told apart
    b = robot.wheelbase
    ds_r, ds_l, th = 0.11, 0.07, 0.4
    x0 = np.array([1.0, -2.0, th])
    P0 = np.array([[4e-4, 1e-4, 2e-4], [1e-4, 3e-4, -1e-4], [2e-4, -1e-4, 5e-4]])

    def step(wheels, start=x0, start_cov=None):
        """wheel_increments and integrate for wheel travels (Δs_r, Δs_l) in m."""
        r, left = wheels
        angles = np.array([[0.0, 0.0], [2 * left / robot.wheel_diameter_left,
                                        2 * r / robot.wheel_diameter_right]])
        inc = wheel_increments(np.array([0, 10**7]), angles, robot)
        return inc, integrate(inc, start=start, start_cov=start_cov)

    inc, dr = step((ds_r, ds_l), start_cov=P0)
    ds, dth = (ds_r + ds_l) / 2, (ds_r - ds_l) / b
    m = th + dth / 2
    np.testing.assert_allclose(dr.poses[1], [x0[0] + ds * np.cos(m), x0[1] + ds * np.sin(m),
                                             th + dth])
    Fp = central(lambda q: step((ds_r, ds_l), start=q)[1].poses[1], x0)
    Frl = central(lambda w: step(w)[1].poses[1], [ds_r, ds_l])
    S = np.diag([robot.k_r * ds_r, robot.k_l * ds_l])        # the chapter's error model
    np.testing.assert_allclose(dr.covariances[1], Fp @ P0 @ Fp.T + Frl @ S @ Frl.T,
                               rtol=1e-6, atol=1e-14)
    # and Σ_u = M Σ_Δ Mᵀ as the increments carry it, M = ∂(Δs, Δθ)/∂(Δs_r, Δs_l)
    M = central(lambda w: step(w)[0].u[0], [ds_r, ds_l])
    np.testing.assert_allclose(inc.cov[0], M @ S @ M.T, rtol=1e-6, atol=1e-14)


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


@pytest.mark.slow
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

    from tests.formats.test_logs import _mcap_with
    ts = get_typestore(Stores.ROS2_HUMBLE)
    hello = bytes(ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="x"),
                                   "std_msgs/msg/String"))
    log = _mcap_with(tmp_path, [("/chatter", "std_msgs/msg/String", hello)])
    r = loctool("odometry", log, "-o", tmp_path / "o")
    assert r.code == 1 and "no odometry stream (nor wheel encoders)" in r.err
    assert "/chatter" in r.err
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
    from loctool.pipeline.geometry import quat_to_yaw
    from loctool.pipeline.odometry import pose_increments

    ds = load_dataset(simulate(tmp_path, "mcap"))
    o = ds.require("odometry")
    yaw = quat_to_yaw(np.array(o["orientation"]))
    xy = np.array(o["position"])[:, :2]
    dr = integrate(pose_increments(np.array(o.stamps), xy, yaw, RobotProfile()),
                   start=np.array([xy[0, 0], xy[0, 1], yaw[0]]))
    np.testing.assert_allclose(dr.poses[:, :2], xy, atol=0.01)


def test_quat_to_yaw_is_the_one_definition():
    """geometry.quat_to_yaw is scipy's first ZYX angle, for one quaternion or many, and it
    normalises (the old closed form gave a scaled quaternion another yaw)."""
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.geometry import quat_to_yaw

    q = Rotation.random(50, random_state=3).as_quat()
    np.testing.assert_array_equal(quat_to_yaw(q), Rotation.from_quat(q).as_euler("ZYX")[:, 0])
    assert float(quat_to_yaw(q[7])) == Rotation.from_quat(q[7]).as_euler("ZYX")[0]
    np.testing.assert_allclose(quat_to_yaw(2.0 * q), quat_to_yaw(q), atol=1e-12)


def test_odometry_stage_is_a_library_call():
    """`odometry(ds, cfg, robot)` returns the whole stage as data: trajectory, covariances,
    the truth metrics and the figure; nothing is written."""
    from pathlib import Path

    from loctool.pipeline.odometry import OdometryConfig, odometry

    sample = Path(__file__).resolve().parents[2] / "samples/office/run_000/log.mcap"
    res = odometry(load_dataset(sample), OdometryConfig(), RobotProfile())
    n = len(res.trajectory.stamps)
    assert res.covariances.shape == (n, 3, 3) and res.trajectory.positions.shape == (n, 3)
    assert res.metrics["poses"] == n and "drift_percent" in res.metrics
    fig = res.figures["odometry.png"]
    assert fig.kind == "trajectory" and fig.args["truth_xy"].shape[1] == 2
    assert fig.args["est_xy"].shape == (n, 2) and fig.args["covs"].shape == (n, 2, 2)
    assert res.summary.startswith(f"odometry: {n} poses") and "final error" in res.summary
    assert res.notes and res.notes[0].startswith("motion from")


def test_interval_covariances_are_propagate_per_interval():
    """relative_motion and calibration propagate every interval at once; each covariance is
    bit for bit `propagate` over that interval alone (the per-scan loop they replaced),
    for sorted, repeated and unsorted query stamps alike."""
    from loctool.pipeline.odometry import propagate, propagate_segments, relative_motion

    rng = np.random.default_rng(2)
    n = 400
    angles = np.cumsum(rng.uniform(0.0, 0.05, (n, 2)), axis=0)
    inc = wheel_increments(np.arange(n) * 10**7, angles, RobotProfile(k_r=1e-4, k_l=2e-4))
    for q in (np.sort(rng.integers(0, n * 10**7, 60)), rng.integers(0, n * 10**7, 60)):
        _, covs = relative_motion(inc, q)
        step = np.searchsorted(inc.stamps, np.clip(q, inc.stamps[0], inc.stamps[-1]))
        for k in range(1, q.size):
            a, b = step[k - 1], step[k]
            want = np.zeros((3, 3))
            if b > a:
                rel = np.concatenate([[0.0], np.cumsum(inc.u[a:b, 1])])
                m = rel[:-1] + inc.u[a:b, 1] / 2
                want = propagate(inc.u[a:b, 0], np.cos(m), np.sin(m), inc.cov[a:b],
                                 np.zeros((3, 3)))[-1]
            np.testing.assert_array_equal(covs[k], want)
    ds, th = inc.u[:, 0], rng.uniform(-3, 3, n - 1)
    start = np.array([0, 5, 5, 40, 300])
    stop = np.array([5, 5, 40, 299, 399])
    got = propagate_segments(ds, np.cos(th), np.sin(th), inc.cov, start, stop)
    for g, a, b in zip(got, start, stop):
        want = propagate(ds[a:b], np.cos(th[a:b]), np.sin(th[a:b]), inc.cov[a:b],
                         np.zeros((3, 3)))[-1] if b > a else np.zeros((3, 3))
        np.testing.assert_array_equal(g, want)
