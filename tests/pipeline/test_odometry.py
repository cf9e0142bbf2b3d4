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
from loctool.pipeline.streams import Dataset, Stream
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
    from loctool.pipeline.odometry import (
        _interval_covariances,
        propagate,
        propagate_segments,
        relative_motion,
    )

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
    none = np.zeros(0, np.int64)
    assert propagate_segments(ds, np.cos(th), np.sin(th), inc.cov, none, none).shape == (0, 3, 3)
    assert _interval_covariances(inc, none, none).shape == (0, 3, 3)


# ----------------------------------------------------------------------------------------
# increments, fusion and dead reckoning against hand-computed numbers, central differences,
# scipy's rotations and integrals, and brute-force Gaussian conditioning


def _chapter_cov(ds_r, ds_l, robot):
    """Σ_u = M diag(k_r|Δs_r|, k_l|Δs_l|) Mᵀ with M = ∂(Δs, Δθ)/∂(Δs_r, Δs_l) as matrices."""
    b = robot.wheelbase
    M = np.array([[0.5, 0.5], [1 / b, -1 / b]])
    return np.array([M @ np.diag([robot.k_r * abs(r), robot.k_l * abs(left)]) @ M.T
                     for r, left in zip(ds_r, ds_l)])


def test_wheel_increments_hand_computed_with_unequal_wheels():
    """Two encoder steps of a robot with D_L = 0.2 m, D_R = 0.1 m, b = 0.5 m: the
    increments and Σ_u worked out by hand (the left wheel's angle goes backwards)."""
    from loctool.pipeline.errors import DataError

    robot = RobotProfile(wheel_diameter_left=0.2, wheel_diameter_right=0.1, wheelbase=0.5,
                         k_r=2e-3, k_l=1e-3)
    angles = np.array([[0.0, 0.0], [1.0, 4.0], [0.5, 4.0]])      # (left, right) rad
    inc = wheel_increments(np.array([5, 7, 20]), angles, robot)
    # step 0: Δs_l = 1·0.1 = 0.1, Δs_r = 4·0.05 = 0.2 → Δs = 0.15, Δθ = 0.1/0.5 = 0.2
    # step 1: Δs_l = −0.5·0.1 = −0.05, Δs_r = 0 → Δs = −0.025, Δθ = 0.05/0.5 = 0.1
    np.testing.assert_allclose(inc.u, [[0.15, 0.2], [-0.025, 0.1]], rtol=1e-12)
    # var_r = 2e-3·0.2 = 4e-4, var_l = 1e-3·0.1 = 1e-4: [[5e-4/4, 3e-4/1], [3e-4, 5e-4/0.25]]
    # then var_r = 0, var_l = 1e-3·0.05 = 5e-5: [[5e-5/4, −5e-5], [−5e-5, 5e-5/0.25]]
    np.testing.assert_allclose(inc.cov, [[[1.25e-4, 3e-4], [3e-4, 2e-3]],
                                         [[1.25e-5, -5e-5], [-5e-5, 2e-4]]], rtol=1e-12)
    assert inc.source == "wheels" and inc.stamps.dtype == np.int64
    np.testing.assert_array_equal(inc.stamps, [5, 7, 20])
    with pytest.raises(DataError, match="two wheel encoder"):
        wheel_increments(np.array([0]), np.zeros((1, 2)), robot)
    assert wheel_increments(np.array([0, 1]), np.zeros((2, 2)), robot).u.shape == (1, 2)


def test_twist_increments_are_trapezoid_integrals_with_the_wheel_error_model():
    """Forward speed and yaw rate at uneven stamps: Δs and Δθ are numpy's trapezoid
    integrals over each interval, Σ_u the chapter's model for the wheel travels they imply
    (Δs_r,l = Δs ± b Δθ / 2)."""
    from loctool.pipeline.odometry import twist_increments

    robot = RobotProfile(wheelbase=0.4, k_r=3e-4, k_l=1e-4)
    t = np.array([0, 100_000_000, 350_000_000, 400_000_000, 1_400_000_000])
    v = np.array([0.5, 0.7, -0.2, 0.1, 0.3])
    w = np.array([0.1, -0.4, 0.9, 0.2, 0.0])
    inc = twist_increments(t, v, w, robot)
    ts = t * 1e-9
    ds = [np.trapezoid(v[k:k + 2], ts[k:k + 2]) for k in range(4)]
    dth = [np.trapezoid(w[k:k + 2], ts[k:k + 2]) for k in range(4)]
    np.testing.assert_allclose(inc.u, np.column_stack([ds, dth]), rtol=1e-12)
    b = robot.wheelbase
    ds_r = np.add(ds, np.multiply(dth, b / 2))
    ds_l = np.subtract(ds, np.multiply(dth, b / 2))
    np.testing.assert_allclose(inc.cov, _chapter_cov(ds_r, ds_l, robot), rtol=1e-12)
    assert inc.source == "twist"
    np.testing.assert_array_equal(inc.stamps, t)


def test_pose_increments_recover_motion_along_the_mid_heading():
    """Poses built by complex arithmetic from known (Δs, Δθ), the displacement along the
    mid heading θ + Δθ/2 and the heading crossing ±π: pose_increments gives those (Δs, Δθ)
    back, the chapter's Σ_u for them, and integrate rebuilds the poses."""
    from loctool.pipeline.odometry import pose_increments
    from tests.oracles import wrap

    robot = RobotProfile(wheelbase=0.3, k_r=2e-4, k_l=5e-5)
    rng = np.random.default_rng(7)
    n = 30
    ds = rng.uniform(-0.2, 0.5, n)
    dth = rng.uniform(-0.3, 0.6, n)
    theta = 2.8 + np.concatenate([[0.0], np.cumsum(dth)])           # runs through π
    z = 1.0 - 2.0j + np.concatenate([[0], np.cumsum(ds * np.exp(1j * (theta[:-1] + dth / 2)))])
    xy, yaw = np.column_stack([z.real, z.imag]), wrap(theta)
    stamps = np.arange(n + 1, dtype=np.int64) * 20_000_000
    inc = pose_increments(stamps, xy, yaw, robot)
    np.testing.assert_allclose(inc.u, np.column_stack([ds, dth]), rtol=1e-9, atol=1e-12)
    b = robot.wheelbase
    np.testing.assert_allclose(inc.cov, _chapter_cov(ds + dth * b / 2, ds - dth * b / 2, robot),
                               rtol=1e-9, atol=1e-18)
    assert inc.source == "pose"
    dr = integrate(inc, start=np.array([1.0, -2.0, yaw[0]]))
    np.testing.assert_allclose(dr.poses[:, :2], xy, atol=1e-12)
    np.testing.assert_allclose(wrap(dr.poses[:, 2] - yaw), 0.0, atol=1e-12)


def test_integrate_chain_poses_and_covariance_by_central_differences():
    """Twelve increments from a start pose with covariance P0 (the heading crosses π): the
    poses are the midpoint chain summed with complex numbers, wrapped to (−π, π]; every
    Σ_k is J_p P0 J_pᵀ + Σ_i J_i Σ_u,i J_iᵀ with J the central differences of pose k with
    respect to the start pose and to each increment."""
    from loctool.pipeline.odometry import Increments
    from tests.oracles import wrap

    rng = np.random.default_rng(11)
    n = 12
    u = np.column_stack([rng.uniform(-0.3, 1.0, n), rng.uniform(-0.5, 0.8, n)])
    A = rng.normal(size=(n, 2, 2)) * 0.01
    cov = A @ np.transpose(A, (0, 2, 1)) + 1e-5 * np.eye(2)
    x0 = np.array([0.5, -1.5, 2.9])
    B = rng.normal(size=(3, 3)) * 0.02
    P0 = B @ B.T
    stamps = np.arange(n + 1, dtype=np.int64) * 10**8
    dr = integrate(Increments(stamps, u, cov, "x"), start=x0, start_cov=P0)
    theta = x0[2] + np.concatenate([[0.0], np.cumsum(u[:, 1])])
    z = (x0[0] + 1j * x0[1]) + np.concatenate(
        [[0], np.cumsum(u[:, 0] * np.exp(1j * (theta[:-1] + u[:, 1] / 2)))])
    np.testing.assert_allclose(dr.poses[:, 0], z.real, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dr.poses[:, 1], z.imag, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dr.poses[:, 2], wrap(theta), rtol=1e-12)
    assert np.all(np.abs(dr.poses[:, 2]) <= np.pi) and dr.stamps is stamps

    def poses(flat):
        return integrate(Increments(stamps, flat.reshape(n, 2), cov, "x"), start=x0).poses

    def from_start(p):
        return integrate(Increments(stamps, u, cov, "x"), start=p).poses

    Ju = central(poses, u.ravel(), angle=2)           # (n+1, 3, 2n)
    Jp = central(from_start, x0, angle=2)             # (n+1, 3, 3)
    Su = np.zeros((2 * n, 2 * n))
    for i in range(n):
        Su[2 * i:2 * i + 2, 2 * i:2 * i + 2] = cov[i]
    want = Jp @ P0 @ np.transpose(Jp, (0, 2, 1)) + Ju @ Su @ np.transpose(Ju, (0, 2, 1))
    np.testing.assert_allclose(dr.covariances, want, rtol=1e-6, atol=1e-13)
    # no start covariance given: zero at the start
    np.testing.assert_array_equal(integrate(Increments(stamps, u, cov, "x")).covariances[0], 0)


def _gyro_case():
    """Increments at stamps 0 … 1.9 s (SPD Σ_u) and a 100 Hz gyro from 0.2 s to 1.8 s whose
    yaw rate is linear in time (ω = 0.3 + 0.5 t), so that its trapezoid integral is exact."""
    from loctool.pipeline.odometry import Increments

    ms = np.array([0, 100, 200, 350, 500, 800, 1000, 1300, 1800, 1900])
    stamps = ms.astype(np.int64) * 1_000_000
    n = ms.size - 1
    rng = np.random.default_rng(5)
    u = np.column_stack([rng.uniform(0.1, 0.4, n), rng.uniform(-0.1, 0.3, n)])
    A = rng.normal(size=(n, 2, 2)) * 0.02
    cov = A @ np.transpose(A, (0, 2, 1)) + 1e-4 * np.eye(2)
    gs = np.arange(200, 1801, 10, dtype=np.int64) * 1_000_000
    tg = (gs - gs[0]) * 1e-9
    rate = 0.3 + 0.5 * tg
    return Increments(stamps, u, cov, "wheels"), gs, rate


def _gyro_brute_force(inc, gs, rate_var, hz, sigma0, walk):
    """fuse_gyro's answer without its recursion: the bias b_k is a random walk (prior
    Cov(b_i, b_j) = σ0² + walk² Σ_{l ≤ min(i,j)} T_l), each covered step measures
    y = z − Δθ_wheels = T b + noise (var r + Σ_u[1,1]); b_k is conditioned on the earlier
    y by Gaussian conditioning (one solve), z corrected by it, and the corrected z fused
    with u in information form (Σ'⁻¹ = Σ⁻¹ + hhᵀ/r_c)."""
    q = (inc.stamps - gs[0]) * 1e-9
    t_end = (gs[-1] - gs[0]) * 1e-9
    T = np.diff(q)
    z = 0.3 * T + 0.25 * (q[1:] ** 2 - q[:-1] ** 2)               # ∫ (0.3 + 0.5 t) dt
    covered = (q[:-1] >= 0) & (q[1:] <= t_end)
    r = np.broadcast_to(rate_var, T.shape) * T / hz
    C = np.cumsum(T)
    prior = sigma0 ** 2 + walk ** 2 * C[np.minimum.outer(np.arange(T.size), np.arange(T.size))]
    meas = np.nonzero(covered & (T > 0))[0]
    y = z[meas] - inc.u[meas, 1]
    u, cov = inc.u.copy(), inc.cov.copy()
    h = np.array([0.0, 1.0])
    for k in np.nonzero(covered)[0]:
        j = meas[meas < k]
        Syy = T[j, None] * T[None, j] * prior[np.ix_(j, j)] + np.diag(
            r[j] + inc.cov[j, 1, 1])
        Sby = T[j] * prior[k, j]
        m = Sby @ np.linalg.solve(Syy, y[:j.size]) if j.size else 0.0
        V = prior[k, k] - (Sby @ np.linalg.solve(Syy, Sby) if j.size else 0.0)
        zc, rc = z[k] - m * T[k], r[k] + T[k] ** 2 * V
        info = np.linalg.inv(inc.cov[k]) + np.outer(h, h) / rc
        cov[k] = np.linalg.inv(info)
        u[k] = cov[k] @ (np.linalg.solve(inc.cov[k], inc.u[k]) + h * zc / rc)
    return u, cov, covered


@pytest.mark.parametrize("bias", [None, (1e-3, 0.05)])
def test_fuse_gyro_is_gaussian_conditioning_of_bias_and_heading(bias):
    """fuse_gyro against the brute-force Gaussian answer (_gyro_brute_force), with its
    default bias prior and walk and with a strong walk; steps outside the gyro's time
    range (before 0.2 s, after 1.8 s) keep the wheels' u and Σ_u, the boundaries count as
    covered, and a per-step rate variance broadcasts."""
    from loctool.pipeline.odometry import fuse_gyro

    inc, gs, rate = _gyro_case()
    rate_var = np.linspace(1e-3, 4e-3, inc.u.shape[0])
    hz = 100.0
    if bias is None:
        out = fuse_gyro(inc, gs, rate, rate_var, hz)
        sigma0, walk = 0.01, 1e-5
    else:
        sigma0, walk = bias
        out = fuse_gyro(inc, gs, rate, rate_var, hz, bias_sigma0=sigma0, bias_walk=walk)
    u, cov, covered = _gyro_brute_force(inc, gs, rate_var, hz, sigma0, walk)
    assert covered.tolist() == [False, False] + [True] * 6 + [False]
    np.testing.assert_allclose(out.u, u, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(out.cov, cov, rtol=1e-8, atol=1e-16)
    np.testing.assert_array_equal(out.cov, np.transpose(out.cov, (0, 2, 1)))
    np.testing.assert_array_equal(out.u[~covered], inc.u[~covered])
    np.testing.assert_array_equal(out.cov[~covered], inc.cov[~covered])
    assert out.source == "wheels+gyro" and out.stamps is inc.stamps


def test_fuse_gyro_without_bias_is_the_information_form_update():
    """With no bias (σ0 = 0, no walk) and a scalar rate variance each covered step is the
    information-form fusion of u with z = ∫ω dt = 0.3 T + 0.25 (t₁² − t₀²), variance
    σ² T / f; the fused Δθ variance is 1/(1/Σ₁₁ + f/(σ² T))."""
    from loctool.pipeline.odometry import fuse_gyro

    inc, gs, rate = _gyro_case()
    out = fuse_gyro(inc, gs, rate, 2e-3, 50.0, bias_sigma0=0.0, bias_walk=0.0)
    u, cov, covered = _gyro_brute_force(inc, gs, 2e-3, 50.0, 0.0, 0.0)
    np.testing.assert_allclose(out.u, u, rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(out.cov, cov, rtol=1e-9, atol=1e-16)
    T = np.diff(inc.stamps) * 1e-9
    np.testing.assert_allclose(out.cov[covered, 1, 1],
                               1 / (1 / inc.cov[covered, 1, 1] + 50.0 / (2e-3 * T[covered])),
                               rtol=1e-10)


def test_integrate_3d_positions_and_covariance_against_scipy():
    """Random orientations and body velocities at uneven stamps: positions are scipy's
    cumulative trapezoid of R v; each step adds G Σ Gᵀ to the position covariance, G the
    central differences of Exp(δ) R_k (v_k + e) dt_k (scipy rotations, δ about the world
    axes) with respect to (e, δ) and Σ = diag(Σ_v,k, Σ_rpy,k); the orientation block is the
    IMU's own covariance."""
    from scipy.integrate import cumulative_trapezoid
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.odometry import integrate_3d

    rng = np.random.default_rng(3)
    n = 7
    t = np.cumsum(rng.integers(50, 400, n)) * 1_000_000
    R = Rotation.random(n, random_state=4)
    v = rng.normal(size=(n, 3))
    v_var = rng.uniform(1e-4, 1e-2, (n, 3))
    A = rng.normal(size=(n, 3, 3)) * 0.03
    rot_cov = A @ np.transpose(A, (0, 2, 1))
    dr = integrate_3d(t, v, R, v_var, rot_cov)
    np.testing.assert_allclose(dr.positions, cumulative_trapezoid(R.apply(v), t * 1e-9,
                                                                  axis=0, initial=0),
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(dr.orientations, R.as_quat())
    np.testing.assert_array_equal(dr.stamps, t)
    dt = np.diff(t) * 1e-9
    want = np.zeros((n, 3, 3))
    for k in range(n - 1):
        def g(p, k=k):
            return (Rotation.from_rotvec(p[3:]) * R[k]).apply(v[k] + p[:3]) * dt[k]
        G = central(g, np.zeros(6))
        S = np.zeros((6, 6))
        S[:3, :3], S[3:, 3:] = np.diag(v_var[k]), rot_cov[k]
        want[k + 1] = want[k] + G @ S @ G.T
    np.testing.assert_allclose(dr.covariances[:, :3, :3], want, rtol=1e-7, atol=1e-15)
    np.testing.assert_array_equal(dr.covariances[:, 3:, 3:], rot_cov)
    np.testing.assert_array_equal(dr.covariances[:, :3, 3:], 0)
    np.testing.assert_array_equal(dr.covariances[:, 3:, :3], 0)


def test_relative_motion_is_the_se2_motion_between_interpolated_poses():
    """Queries on the increments' stamps, repeated, before the first stamp (clamped to it)
    and midway between two poses whose heading crosses π: each row is inv(T_a) T_b of SE(2)
    matrices of the integrated poses, the midway pose interpolated linearly in x, y and
    in the unwrapped heading (2.8 → 3.15 gives 2.975, not the mean of the wrapped angles)."""
    from loctool.pipeline.odometry import Increments, relative_motion
    from tests.oracles import wrap

    n = 10
    u = np.column_stack([np.linspace(0.2, 0.5, n), np.full(n, 0.35)])
    cov = np.tile(np.diag([1e-4, 4e-4]), (n, 1, 1))
    t = np.arange(n + 1, dtype=np.int64) * 10**8
    inc = Increments(t, u, cov, "x")
    p = integrate(inc).poses
    mid = np.r_[(p[8, :2] + p[9, :2]) / 2, 2.975]
    q = np.array([-5, t[2], t[2], t[5], (t[8] + t[9]) // 2, t[10]])
    at = [p[0], p[2], p[2], p[5], mid, p[10]]

    def se2(x):
        c, s = np.cos(x[2]), np.sin(x[2])
        return np.array([[c, -s, x[0]], [s, c, x[1]], [0, 0, 1]])

    def want_between(a, b):
        m = np.linalg.solve(se2(a), se2(b))
        return np.array([m[0, 2], m[1, 2], np.arctan2(m[1, 0], m[0, 0])])

    deltas, covs = relative_motion(inc, q)
    want = [np.zeros(3)] + [want_between(a, b) for a, b in zip(at[:-1], at[1:])]
    np.testing.assert_allclose(deltas[:, :2], np.array(want)[:, :2], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(wrap(deltas[:, 2] - np.array(want)[:, 2]), 0, atol=1e-12)
    assert np.all(np.abs(deltas[:, 2]) <= np.pi)
    assert covs.shape == (6, 3, 3)
    np.testing.assert_array_equal(covs[[0, 2]], 0)            # row 0 and the repeated query
    assert np.all(np.linalg.eigvalsh(covs[[1, 3, 4, 5]]) > 0)
    d2, c2 = relative_motion(inc, np.array([t[3], t[10] + 5]))    # past the end: clamped
    np.testing.assert_allclose(d2[1], want_between(p[3], p[10]), atol=1e-12)
    np.testing.assert_array_equal(c2[1], relative_motion(inc, np.array([t[3], t[10]]))[1][1])
    assert np.all(np.linalg.eigvalsh(c2[1]) > 0)
    d1, c1 = relative_motion(inc, q[:1])                      # one query: one zero row
    np.testing.assert_array_equal(d1, np.zeros((1, 3)))
    np.testing.assert_array_equal(c1, np.zeros((1, 3, 3)))


def test_truth_in_odometry_frame_hand_computed():
    """Truth starting at (10, 0, 0) heading +y, odometry at (1, 2, 0) heading +x: a truth
    point 3 m ahead, 1 m left and 1 m up of its start is (4, 3, 1) for the odometry."""
    from loctool.pipeline.geometry import yaw_to_quat
    from loctool.pipeline.odometry import OdometryResult, truth_in_odometry_frame

    res = OdometryResult(np.array([0, 1]), np.array([[1.0, 2.0, 0.0], [5.0, 5.0, 0.0]]),
                         yaw_to_quat(np.array([0.0, 1.0])), np.zeros((2, 3, 3)), "2d", "x")
    gt_pos = np.array([[10.0, 0.0, 0.0], [10.0, 3.0, 0.0], [9.0, 3.0, 1.0]])
    gt_quat = yaw_to_quat(np.array([np.pi / 2, 0.3, -2.0]))
    np.testing.assert_allclose(truth_in_odometry_frame(res, gt_pos, gt_quat),
                               [[1, 2, 0], [4, 2, 0], [4, 3, 1]], atol=1e-12)
    res2 = OdometryResult(res.stamps, res.positions, yaw_to_quat(np.array([np.pi, 0.0])),
                          res.covariances, "2d", "x")
    np.testing.assert_allclose(truth_in_odometry_frame(res2, gt_pos, gt_quat),
                               [[1, 2, 0], [-2, 2, 0], [-2, 1, 1]], atol=1e-12)


def _ate_by_search(est, ref):
    """RMSE after the best rigid 2D alignment, found by a bounded scalar search over the
    angle (the translation is then the difference of the centroids)."""
    from scipy.optimize import minimize_scalar

    de, dr = est - est.mean(0), ref - ref.mean(0)

    def cost(a):
        c, s = np.cos(a), np.sin(a)
        return np.mean(np.sum((de @ np.array([[c, s], [-s, c]]) - dr) ** 2, axis=1))

    best = minimize_scalar(cost, bounds=(-1, 1), method="bounded", options={"xatol": 1e-12})
    return float(np.sqrt(best.fun))


def test_compare_with_truth_2d_hand_computed():
    """A 4 m straight truth (starting at (−2, 1) heading −x, stamps 10 ms off the
    odometry's, one extra truth pose far from any odometry stamp, its heading wandering by
    g) against odometry starting at (3, −1) heading 0.7 with lateral errors 0.1 m and 0.3 m
    and heading errors 0.05 and 0.1 rad: final error 0.3, drift 7.5 %, start-aligned ATE
    √(0.1/5), the aligned ATE of a brute-force search, and the NEES eᵀP⁻¹e = (0, 2, 0, 13)
    by hand (the zero covariance at the start left out; P isotropic in x, y)."""
    from scipy.stats import chi2

    from loctool.pipeline.errors import DataError
    from loctool.pipeline.geometry import yaw_to_quat
    from loctool.pipeline.odometry import OdometryResult, compare_with_truth

    s = np.arange(5, dtype=np.int64) * 10**9
    local = np.array([[0, 0], [1, 0], [2, 0.1], [3, 0], [4, 0.3]])
    c, sn = np.cos(0.7), np.sin(0.7)
    pos = np.column_stack([[3, -1] + local @ np.array([[c, sn], [-sn, c]]), np.zeros(5)])
    g = np.array([0, 0.1, 0.2, 0.1, -0.1])                       # the truth's heading
    yaw = 0.7 + g + [0, 0, 0.05, 0, 0.1]
    P = np.array([np.zeros((3, 3))] + [np.diag([0.01, 0.01, 0.0025])] * 4)
    res = OdometryResult(s, pos, yaw_to_quat(yaw), P, "2d", "wheels")
    gt_s = np.concatenate([[-10**9], s + 10_000_000])
    gt_local = np.array([[9, 9, 0]] + [[k, 0, 0] for k in range(5)], float)
    gt_pos = np.array([-2.0, 1.0, 0.0]) + gt_local * [-1, -1, 1]     # heading π: x → −x
    gt_quat = yaw_to_quat(np.pi + np.r_[0.3, g])
    m = compare_with_truth(res, gt_s, gt_pos, gt_quat)
    assert m["matched_poses"] == 5
    np.testing.assert_allclose(m["ground_truth_length_m"], 4.0, rtol=1e-12)
    np.testing.assert_allclose(m["final_position_error_m"], 0.3, rtol=1e-12)
    np.testing.assert_allclose(m["drift_percent"], 7.5, rtol=1e-12)
    np.testing.assert_allclose(m["ate_start_aligned_rmse_m"], np.sqrt(0.1 / 5), rtol=1e-12)
    np.testing.assert_allclose(m["ate_aligned_rmse_m"], _ate_by_search(local, gt_local[1:, :2]),
                               rtol=1e-6)
    lo, hi = chi2.ppf(0.025, 3), chi2.ppf(0.975, 3)
    np.testing.assert_allclose(m["nees_bounds_95"], [lo, hi], rtol=1e-12)
    np.testing.assert_allclose(m["nees_mean"], 15 / 4, rtol=1e-12)   # (0 + 2 + 0 + 13) / 4
    assert m["nees_share_inside_95"] == 0.25                         # only the 2 is inside
    # a tighter association window leaves no pair
    with pytest.raises(DataError, match="fewer than two"):
        compare_with_truth(res, gt_s, gt_pos, gt_quat, max_diff_ns=9_999_999)
    assert compare_with_truth(res, gt_s, gt_pos, gt_quat, max_diff_ns=10**7)[
        "matched_poses"] == 5
    two = compare_with_truth(res, gt_s[:3], gt_pos[:3], gt_quat[:3])    # two pairs suffice
    assert two["matched_poses"] == 2 and two["final_position_error_m"] < 1e-12
    assert two["ground_truth_length_m"] == 1.0 and two["drift_percent"] < 1e-10
    # the default window is 50 ms: 50 ms off still pairs, 50 ms + 1 ns does not
    late = np.r_[gt_s[0], gt_s[1:] + 40_000_000]
    assert compare_with_truth(res, late, gt_pos, gt_quat)["matched_poses"] == 5
    with pytest.raises(DataError, match="fewer than two"):
        compare_with_truth(res, late + 1, gt_pos, gt_quat)


def test_compare_with_truth_3d_and_late_start():
    """3D mode compares x, y and z, both trajectories taken in their start frames (scipy
    rotations); the odometry starting before the truth leaves the NEES out, as does a
    truth that does not move (drift NaN)."""
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.odometry import OdometryResult, compare_with_truth

    rng = np.random.default_rng(9)
    local = np.cumsum(rng.normal(size=(6, 3)), axis=0)
    local -= local[0]
    err = np.zeros((6, 3))
    err[3], err[5] = [0.1, -0.2, 0.2], [0.0, 0.3, 0.4]
    e0, g0 = Rotation.random(random_state=1), Rotation.random(random_state=2)
    est_pos = np.array([7.0, -1.0, 2.0]) + e0.apply(local + err)
    gt_pos = np.array([-3.0, 4.0, 0.5]) + g0.apply(local)
    s = np.arange(6, dtype=np.int64) * 10**8
    rots = Rotation.random(6, random_state=5)
    res = OdometryResult(s, est_pos, (e0 * rots).as_quat(), np.tile(np.eye(6), (6, 1, 1)),
                         "3d", "x")
    m = compare_with_truth(res, s, gt_pos, (g0 * rots).as_quat())
    np.testing.assert_allclose(m["final_position_error_m"], 0.5, rtol=1e-12)
    length = np.linalg.norm(np.diff(local, axis=0), axis=1).sum()
    np.testing.assert_allclose(m["ground_truth_length_m"], length, rtol=1e-12)
    np.testing.assert_allclose(m["drift_percent"], 50 / length, rtol=1e-12)
    np.testing.assert_allclose(m["ate_start_aligned_rmse_m"], np.sqrt((0.09 + 0.25) / 6),
                               rtol=1e-12)
    assert "nees_mean" not in m
    # 2D odometry whose first pose has no truth: no NEES (its start is not the truth's)
    from loctool.pipeline.geometry import yaw_to_quat
    pos2 = np.column_stack([np.arange(6.0), np.zeros(6), np.zeros(6)])
    res2 = OdometryResult(s, pos2, yaw_to_quat(np.zeros(6)),
                          np.tile(np.eye(3), (6, 1, 1)), "2d", "x")
    m2 = compare_with_truth(res2, s[1:], pos2[1:] + [0, 0.1, 0], yaw_to_quat(np.zeros(5)))
    assert m2["matched_poses"] == 5 and "nees_mean" not in m2
    np.testing.assert_allclose(m2["final_position_error_m"], 0.0, atol=1e-12)
    m3 = compare_with_truth(res2, s, np.zeros((6, 3)), yaw_to_quat(np.zeros(6)))
    assert np.isnan(m3["drift_percent"]) and m3["ground_truth_length_m"] == 0.0
    np.testing.assert_allclose(m3["final_position_error_m"], 5.0, rtol=1e-12)
    assert m3["nees_mean"] > 0


# ----------------------------------------------------------------------------------------
# the stage on hand-made Datasets (columns as pipeline/streams.py lays them out)

def _stream(kind, topic, stamps, **cols):
    return Stream(kind, topic, "", "odom", "base_link", np.asarray(stamps, np.int64), cols)


def _odo(stamps, xy, yaw, v=None, w=None, twist_cov=None):
    """An Odometry stream: poses (x, y, yaw) at z = 0.5 and twists (v, w) with nonzero
    components the stage must not read (lateral speed, roll and pitch rates)."""
    from loctool.pipeline.geometry import yaw_to_quat

    n = len(stamps)
    v = np.zeros(n) if v is None else np.asarray(v, float)
    w = np.zeros(n) if w is None else np.asarray(w, float)
    return _stream("odometry", "/odom", stamps,
                   position=np.column_stack([np.asarray(xy, float), np.full(n, 0.5)]),
                   orientation=yaw_to_quat(np.asarray(yaw, float)),
                   linear=np.column_stack([v, np.full(n, 0.3), np.full(n, -0.2)]),
                   angular=np.column_stack([np.full(n, 0.7), np.full(n, -0.4), w]),
                   pose_covariance=np.zeros((n, 6, 6)),
                   twist_covariance=np.zeros((n, 6, 6)) if twist_cov is None else twist_cov)


def _wheels(stamps, angles):
    n = len(stamps)
    return _stream("wheels", "/joint_states", stamps, position=np.asarray(angles, float),
                   velocity=np.full((n, 2), np.nan))


def _imu(stamps, gyro, quat=None, ori_cov=None, gyro_cov=None):
    n = len(stamps)
    return _stream("imu", "/imu", stamps,
                   orientation=np.full((n, 4), np.nan) if quat is None else quat,
                   angular_velocity=np.asarray(gyro, float), linear_acceleration=np.zeros((n, 3)),
                   orientation_covariance=np.zeros((n, 3, 3)) if ori_cov is None else ori_cov,
                   angular_velocity_covariance=np.zeros((n, 3, 3)) if gyro_cov is None
                   else gyro_cov, linear_acceleration_covariance=np.zeros((n, 3, 3)))


def _ds(*streams):
    return Dataset("hand.mcap", {s.topic: s for s in streams}, {s.kind: s.topic for s in streams})


def _arc():
    """A 0.5 m/s, 0.2 rad/s arc sampled at 0, 0.5 and 1 s: the wheel angles, poses and
    twists of it for a robot with b = 0.4 m and 0.1 m wheels (R = v/w = 2.5 m)."""
    robot = RobotProfile(wheel_diameter_left=0.1, wheel_diameter_right=0.1, wheelbase=0.4)
    t = np.array([0, 500_000_000, 1_000_000_000])
    k = np.arange(3)
    # per step Δs = 0.25, Δθ = 0.1: Δs_r = 0.25 + 0.02 = 0.27, Δs_l = 0.23, angle = Δs/0.05
    angles = np.column_stack([k * 0.23 / 0.05, k * 0.27 / 0.05])
    yaw = 0.1 * k
    xy = 2.5 * np.column_stack([np.sin(yaw), 1 - np.cos(yaw)])       # the circle
    return robot, t, angles, xy, yaw


def test_motion_source_rules_on_hand_made_datasets():
    """auto: wheels when there are two readings, else the Odometry poses when they move
    more than 1 µm, else its twist; an explicit source needs its stream; with neither
    motion stream, or one Odometry message, a DataError names what is missing."""
    from loctool.pipeline.errors import DataError
    from loctool.pipeline.odometry import motion_source, poses_move

    robot, t, angles, xy, yaw = _arc()
    odo = _odo(t, xy, yaw)
    assert motion_source(_ds(_wheels(t[:2], angles[:2]), odo)) == "wheels"
    assert motion_source(_ds(_wheels(t[:1], angles[:1]), odo)) == "pose"
    assert motion_source(_ds(_odo(t[:2], xy[:2], yaw[:2]))) == "pose"
    still = np.array([[1.0, 2.0], [1.0 + 5e-7, 2.0], [1.0, 2.0 - 5e-7]])
    assert motion_source(_ds(_odo(t, still, yaw))) == "twist"
    assert not poses_move(_odo(t, still, yaw)) and not poses_move(_odo(t[:1], xy[:1], yaw[:1]))
    assert not poses_move(_odo(t, [[0, 0], [1e-6, 0], [0, 0]], yaw))    # not more than 1 µm
    up = _odo(t, still, yaw)                                             # climbing only
    up.columns["position"][:, 2] = [0.0, 1.0, 2.0]
    assert not poses_move(up)
    assert poses_move(_odo(t, [[0, 0], [1.5e-6, 0], [0, 0]], yaw))
    assert poses_move(_odo(t, [[0, 0], [0, 0], [0, 2e-6]], yaw))
    assert motion_source(_ds(_wheels(t, angles), odo), "pose") == "pose"
    assert motion_source(_ds(_wheels(t, angles)), "wheels") == "wheels"
    with pytest.raises(DataError, match=r"no odometry stream \(odometry.source is twist\)"):
        motion_source(_ds(_wheels(t, angles)), "twist")
    with pytest.raises(DataError, match=r"no wheels stream \(odometry.source is wheels\)"):
        motion_source(_ds(odo), "wheels")
    with pytest.raises(DataError, match="/odom has 1 message"):
        motion_source(_ds(_odo(t[:1], xy[:1], yaw[:1])))
    with pytest.raises(DataError, match=r"no odometry stream \(nor wheel encoders\)"):
        motion_source(_ds(_wheels(t[:1], angles[:1])))


def test_motion_increments_of_an_arc_from_each_source():
    """The same arc from the wheels (Δs = 0.25, Δθ = 0.1 per step), from the twist (the
    trapezoid of a constant 0.5 m/s and 0.2 rad/s over 0.5 s) and from the poses (the
    chord 2R sin(Δθ/2) = 5 sin 0.05 along the mid heading)."""
    from loctool.pipeline.odometry import motion_increments

    robot, t, angles, xy, yaw = _arc()
    ds = _ds(_wheels(t, angles), _odo(t, xy, yaw, np.full(3, 0.5), np.full(3, 0.2)))
    for source, ds_step in (("wheels", 0.25), ("twist", 0.25), ("pose", 5 * np.sin(0.05))):
        inc = motion_increments(ds, robot, source)
        np.testing.assert_allclose(inc.u, [[ds_step, 0.1]] * 2, rtol=1e-12)
        assert inc.source == source
        np.testing.assert_array_equal(inc.stamps, t)


def test_dead_reckon_2d_start_covariance_gaps_and_poses():
    """Wheels only: the arc's poses (the midpoint chain of 0.25 m, 0.1 rad steps) at z = 0
    with yaw quaternions, Σ_0 = diag(σ²) of
    initial_sigma, and a note for each gap longer than max_gap_s (strictly)."""
    from loctool.pipeline.geometry import quat_to_yaw
    from loctool.pipeline.odometry import OdometryConfig, dead_reckon

    robot, t, angles, xy, yaw = _arc()
    cfg = OdometryConfig(initial_sigma=(0.1, 0.2, 0.03))
    res = dead_reckon(_ds(_wheels(t, angles)), cfg, robot)
    # 0.25 m chords at the mid headings 0.05 and 0.15
    want = np.cumsum([[0, 0], [0.25 * np.cos(0.05), 0.25 * np.sin(0.05)],
                      [0.25 * np.cos(0.15), 0.25 * np.sin(0.15)]], axis=0)
    np.testing.assert_allclose(res.positions, np.column_stack([want, np.zeros(3)]), atol=1e-15)
    np.testing.assert_allclose(quat_to_yaw(res.orientations), yaw, atol=1e-12)
    np.testing.assert_allclose(res.yaw, yaw, atol=1e-12)
    np.testing.assert_allclose(res.covariances[0], np.diag([0.01, 0.04, 0.0009]), rtol=1e-12)
    assert res.mode == "2d" and res.source == "wheels" and res.notes == ("motion from wheels",)
    odo = _odo(t, xy, yaw, np.full(3, 0.5), np.full(3, 0.2))
    pose = dead_reckon(_ds(_wheels(t, angles), odo), OdometryConfig(source="pose"), robot)
    assert pose.source == "pose" and pose.notes == ("motion from pose",)
    np.testing.assert_allclose(pose.positions[:, :2], xy, atol=1e-12)     # the arc's poses
    np.testing.assert_array_equal(res.stamps, t)
    gap_t = np.array([0, 1_000_000_000, 2_500_000_000])        # 1 s (not > 1 s), then 1.5 s
    res = dead_reckon(_ds(_wheels(gap_t, angles)), cfg, robot)
    assert res.notes == ("motion from wheels", "1 gap(s) longer than 1.0 s in the wheels input")
    res = dead_reckon(_ds(_wheels(gap_t + [0, 0, 1], angles)), cfg, robot)
    assert res.notes[1].startswith("1 gap(s)")
    res = dead_reckon(_ds(_wheels(gap_t + [0, 1, 1], angles)), cfg, robot)
    assert res.notes[1].startswith("2 gap(s)")                 # 1 s + 1 ns is longer
    res = dead_reckon(_ds(_wheels(gap_t, angles)), OdometryConfig(max_gap_s=0.9), robot)
    assert res.notes[1].startswith("2 gap(s) longer than 0.9 s")


def _gyro_dataset(mount_axis="z", gyro_cov_zz=(0.0,) * 11, quat=None, ori_cov=None):
    """The arc's wheels (stretched to 2 s, from 3 s) and an 11-sample, 5 Hz gyro turning at
    0.12 rad/s about the IMU's z axis, or about its y axis (to be mounted turned 90° about
    x)."""
    robot, t, angles, xy, yaw = _arc()
    t = t * 2 + 3_000_000_000                               # both start at 3 s
    gt = np.arange(11, dtype=np.int64) * 200_000_000 + 3_000_000_000
    rate = np.zeros((11, 3))
    rate[:, 0] = 0.05                                       # roll rate, never the yaw
    rate[:, 1 if mount_axis == "y" else 2] = 0.12
    if mount_axis == "y":
        rate[:, 2] = 0.3                                    # becomes the base's −y rate
    cov = np.zeros((11, 3, 3))
    cov[:, 2, 2] = gyro_cov_zz
    return robot, _ds(_wheels(t, angles), _imu(gt, rate, quat, ori_cov, cov)), t, gt, rate


def test_dead_reckon_fuses_the_gyro_yaw_rate():
    """--fuse imu without an orientation: integrate(fuse_gyro(...)) of the wheel increments
    with the yaw rate in base_link, its variance the mean over the samples but the last
    (the message's zz where > 0, else gyro_noise²) and the rate (11 − 1)/2 s = 5 Hz; a
    mount turned 90° about x reads the base's yaw rate on the IMU's y axis."""
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.odometry import OdometryConfig, dead_reckon, fuse_gyro, wheel_increments

    zz = (2e-6,) * 5 + (0.0,) * 5 + (1.0,)      # the last sample's variance is not used
    robot, ds, t, gt, rate = _gyro_dataset(gyro_cov_zz=zz)
    cfg = OdometryConfig(fuse="imu", gyro_noise=0.003, initial_sigma=(0.0, 0.0, 0.01))
    res = dead_reckon(ds, cfg, robot)
    var = (5 * 2e-6 + 5 * 9e-6) / 10
    inc = fuse_gyro(wheel_increments(t, ds.require("wheels")["position"], robot), gt,
                    np.full(11, 0.12), var, 5.0)
    dr = integrate(inc, start_cov=np.diag([0.0, 0.0, 1e-4]))
    np.testing.assert_allclose(res.positions[:, :2], dr.poses[:, :2], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res.covariances, dr.covariances, rtol=1e-12, atol=1e-18)
    assert res.source == "wheels+gyro" and res.mode == "2d"
    assert res.notes == ("motion from wheels", "fused the gyro's yaw rate (2D Kalman filter)")
    # the fused heading increments are not the wheels' 0.1 rad: the gyro said 0.12 rad/s
    assert np.all(np.abs(res.yaw - [0, 0.1, 0.2])[1:] > 1e-3)
    np.testing.assert_allclose(res.yaw, dr.poses[:, 2], rtol=1e-12)
    # wheels every 0.3 s and a gyro of two samples 0.6 s apart: 1/0.6 Hz, the first
    # sample's variance for both steps
    t2 = np.array([0, 300_000_000, 600_000_000]) + 3_000_000_000
    wheels2 = _wheels(t2, ds.require("wheels")["position"])
    imu2 = _imu(t2[[0, 2]], rate[[0, 10]], gyro_cov=np.array([3e-6, 7e-6])[:, None, None]
                * np.ones((2, 3, 3)))
    res2 = dead_reckon(_ds(wheels2, imu2), cfg, robot)
    inc2 = fuse_gyro(wheel_increments(t2, wheels2["position"], robot), t2[[0, 2]],
                     np.full(2, 0.12), 3e-6, 1 / 0.6)
    dr2 = integrate(inc2, start_cov=np.diag([0.0, 0.0, 1e-4]))
    np.testing.assert_allclose(res2.covariances, dr2.covariances, rtol=1e-12, atol=1e-18)
    # the same base motion seen by an IMU turned 90° about x (its y axis is the base's z)
    robot, ds_y, *_ = _gyro_dataset("y", gyro_cov_zz=zz)
    mount = Rotation.from_euler("x", 90, degrees=True).as_quat()
    res_y = dead_reckon(ds_y, cfg, robot, imu_mount_rotation=mount)
    np.testing.assert_allclose(res_y.positions, res.positions, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res_y.covariances, res.covariances, rtol=1e-12, atol=1e-18)


def test_dead_reckon_imu_mode_choice_and_its_errors():
    """auto takes the orientation only when every quaternion is finite, of norm 1 within
    1e-3 and its covariance not flagged (−1); asking for an orientation the IMU lacks, or
    for --fuse imu without an IMU, is a DataError naming the cure."""
    from loctool.pipeline.errors import DataError
    from loctool.pipeline.geometry import yaw_to_quat
    from loctool.pipeline.odometry import OdometryConfig, dead_reckon

    good = yaw_to_quat(np.linspace(0, 0.2, 11))
    flagged = np.zeros((11, 3, 3))
    flagged[4, 0, 0] = -1.0
    cfg = OdometryConfig(fuse="imu")
    for quat, cov, mode in ((good, None, "3d"), (good * 1.0009, None, "3d"),
                            (good * 1.0011, None, "2d"), (good * 0.9989, None, "2d"),
                            (good, flagged, "2d")):
        robot, ds, *_ = _gyro_dataset(quat=quat, ori_cov=cov)
        assert dead_reckon(ds, cfg, robot).mode == mode
    robot, ds, *_ = _gyro_dataset()
    assert dead_reckon(ds, OdometryConfig(fuse="imu", imu_mode="yaw_rate"), robot).mode == "2d"
    with pytest.raises(DataError, match="/imu has no orientation; use odometry.imu_mode"):
        dead_reckon(ds, OdometryConfig(fuse="imu", imu_mode="orientation"), robot)
    robot, ds, *_ = _gyro_dataset(quat=good)
    assert dead_reckon(ds, OdometryConfig(fuse="imu", imu_mode="yaw_rate"), robot).mode == "2d"
    assert dead_reckon(ds, OdometryConfig(), robot).source == "wheels"     # not fused
    with pytest.raises(DataError, match=r"no imu stream \(needed by --fuse imu\)"):
        dead_reckon(_ds(ds.require("wheels")), cfg, robot)


def test_dead_reckon_3d_from_wheels_through_the_imu_orientation():
    """--fuse imu with an orientation: the wheels' forward speed Δs/Δt (0 at the first
    stamp) projected through the IMU orientation, slerped by scipy to the wheel stamps
    (12.5 ms after 25 ms samples: a quarter of the way) and taken back through the mount,
    against integrate_3d; the velocity variance velocity_noise²/median Δt, the orientation
    covariance that of the next IMU sample; the wheel stamp before the first sample is a
    note."""
    from scipy.spatial.transform import Rotation, Slerp

    from loctool.pipeline.odometry import OdometryConfig, dead_reckon, integrate_3d

    robot, t, angles, xy, yaw = _arc()
    t = t + 12_500_000                        # the first wheel stamp before the first sample
    gt = np.arange(0, 1_100_000_000, 50_000_000, dtype=np.int64) + 25_000_000
    n = gt.size
    rots = Rotation.from_euler("ZYX", np.column_stack([np.linspace(0, 0.6, n),
                                                       np.linspace(0, 0.2, n),
                                                       np.linspace(0.1, -0.1, n)]))
    ori_cov = np.einsum("k,ij->kij", np.linspace(1, 3, n), np.diag([1e-4, 2e-4, 3e-4]))
    ori_cov[:, 0, 1] = ori_cov[:, 1, 0] = -5e-5        # a negative correlation: kept
    ds = _ds(_wheels(t, angles), _imu(gt, np.zeros((n, 3)), rots.as_quat(), ori_cov))
    mount = Rotation.from_euler("z", 0.3)
    cfg = OdometryConfig(fuse="imu", velocity_noise=0.02)
    res = dead_reckon(ds, cfg, robot, imu_mount_rotation=mount.as_quat())
    at = Slerp(gt * 1e-9, rots)(np.clip(t, gt[0], gt[-1]) * 1e-9) * mount.inv()
    v = np.zeros((3, 3))
    v[1:, 0] = 0.25 / 0.5                                  # Δs = 0.25 m in 0.5 s
    idx = np.searchsorted(gt, t)                           # the next sample: 0, 10, 20
    want = integrate_3d(t, v, at, np.full((3, 3), 0.02 ** 2 / 0.5), ori_cov[idx])
    np.testing.assert_allclose(res.positions, want.positions, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res.orientations, want.orientations, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res.covariances, want.covariances, rtol=1e-12, atol=1e-18)
    assert res.mode == "3d" and res.source == "wheels+imu orientation"
    assert res.notes == ("motion from wheels", "1 step(s) outside the IMU's time range or "
                         "across its gaps used the nearest orientation",
                         "3D: body velocity projected through the IMU's full orientation")


def test_dead_reckon_3d_from_the_twist_and_its_covariance():
    """3D from the Odometry twist: the body velocity (v, 0.3, −0.2) as logged, its variance
    the twist covariance's diagonal, or velocity_noise²/median Δt when that is all zero;
    an unmounted IMU with constant orientation at the same stamps (no note), and an axis
    whose orientation variance is negative (unknown) read as zero, its correlations too."""
    from scipy.integrate import cumulative_trapezoid
    from scipy.spatial.transform import Rotation

    from loctool.pipeline.odometry import OdometryConfig, dead_reckon, integrate_3d

    t = np.array([0, 200_000_000, 400_000_000, 1_000_000_000])
    v = np.array([0.2, 0.4, 0.6, 0.8])
    tc = np.zeros((4, 6, 6))
    tc[:, 0, 0], tc[:, 1, 1], tc[:, 2, 2] = 1e-3, 2e-3, 3e-3
    tc[:, 3, 3] = 9.0
    q = Rotation.from_euler("ZYX", [0.5, 0.1, 0.0])
    oc = np.diag([1e-4, -1.0, 2e-4]) * np.array([1.0, 2.0, 3.0, 4.0])[:, None, None]
    oc[:, 0, 1] = oc[:, 1, 0] = 3e-5          # with the unknown axis: dropped with it
    imu = _imu(t, np.zeros((4, 3)), np.tile(q.as_quat(), (4, 1)), oc)
    odo = _odo(t, np.zeros((4, 2)), np.zeros(4), v, np.zeros(4), tc)
    cfg = OdometryConfig(fuse="imu", source="twist", velocity_noise=0.05)
    res = dead_reckon(_ds(odo, imu), cfg, RobotProfile())
    body = np.column_stack([v, np.full(4, 0.3), np.full(4, -0.2)])
    np.testing.assert_allclose(res.positions, cumulative_trapezoid(q.apply(body), t * 1e-9,
                                                                   axis=0, initial=0),
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res.covariances[:, 3:, 3:], np.diag([1e-4, 0.0, 2e-4])[None]
                               * np.array([1.0, 2.0, 3.0, 4.0])[:, None, None], rtol=1e-12)
    rq = Rotation.from_quat(np.tile(q.as_quat(), (4, 1)))
    known = np.diag([1e-4, 0.0, 2e-4]) * np.array([1.0, 2.0, 3.0, 4.0])[:, None, None]
    want = integrate_3d(t, body, rq, np.tile([1e-3, 2e-3, 3e-3], (4, 1)), known)
    np.testing.assert_allclose(res.covariances, want.covariances, rtol=1e-12, atol=1e-18)
    assert res.source == "twist+imu orientation" and res.notes[0] == "motion from twist"
    assert len(res.notes) == 2
    res0 = dead_reckon(_ds(_odo(t, np.zeros((4, 2)), np.zeros(4), v, np.zeros(4)), imu), cfg,
                       RobotProfile())
    # IMU samples 1 s + 1 ns apart: the step between them is across a gap (max_gap_s = 1)
    t2 = np.array([0, 500_000_000, 1_000_000_001])
    imu2 = _imu(t2[[0, 2]], np.zeros((2, 3)), np.tile(q.as_quat(), (2, 1)), oc[:2])
    odo2 = _odo(t2, np.zeros((3, 2)), np.zeros(3), v[:3], np.zeros(3), tc[:3])
    assert dead_reckon(_ds(odo2, imu2), cfg, RobotProfile()).notes[1].startswith(
        "1 step(s) outside the IMU's time range or across its gaps")
    # median Δt = 0.2 s: variance 0.05²/0.2 per axis
    want = integrate_3d(t, body, rq, np.full((4, 3), 0.0125), known)
    np.testing.assert_allclose(res0.covariances, want.covariances, rtol=1e-12, atol=1e-18)


def test_odometry_stage_metrics_figure_and_summary_by_hand():
    """The stage on hand-made streams: wheels driving 1 m straight twice (2 m path, final
    position (2, 0, 0)), a truth heading +y that ends 0.1 m to the right (final error 0.1 m,
    drift 0.1 m over its 1 + √1.01 m), the truth drawn in the odometry's frame, the
    figure's arguments and the summary line; without a truth (or with one pose) no
    comparison."""
    from loctool.pipeline.geometry import yaw_to_quat
    from loctool.pipeline.odometry import OdometryConfig, odometry

    robot = RobotProfile(wheel_diameter_left=0.2, wheel_diameter_right=0.2)
    t = np.array([0, 10**9, 2 * 10**9])
    angles = np.column_stack([[0, 10, 20], [0, 10, 20]])          # 10 rad · 0.1 m = 1 m
    gt_pos = np.array([[5.0, 5.0, 0.0], [5.0, 6.0, 0.0], [4.9, 7.0, 0.0]])   # heading +y
    gt = _stream("ground_truth", "/truth", t, position=gt_pos,
                 orientation=yaw_to_quat(np.full(3, np.pi / 2)),
                 covariance=np.full((3, 6, 6), np.nan))
    cfg = OdometryConfig(ellipse_every_m=0.7)
    res = odometry(_ds(_wheels(t, angles), gt), cfg, robot)
    m = res.metrics
    assert m["mode"] == "2d" and m["source"] == "wheels" and m["poses"] == 3
    np.testing.assert_allclose(m["path_length_m"], 2.0, rtol=1e-12)
    np.testing.assert_allclose(m["final_position_m"], [2.0, 0.0, 0.0], atol=1e-15)
    length = 1 + np.hypot(0.1, 1.0)
    np.testing.assert_allclose(m["ground_truth_length_m"], length, rtol=1e-12)
    np.testing.assert_allclose(m["final_position_error_m"], 0.1, rtol=1e-9)
    np.testing.assert_allclose(m["drift_percent"], 10 / length, rtol=1e-9)
    fig = res.figures["odometry.png"]
    np.testing.assert_allclose(fig.args["truth_xy"], [[0, 0], [1, 0], [2, 0.1]], atol=1e-12)
    np.testing.assert_allclose(fig.args["est_xy"], [[0, 0], [1, 0], [2, 0]], atol=1e-15)
    np.testing.assert_array_equal(fig.args["covs"], res.covariances[:, :2, :2])
    assert fig.args["every_m"] == 0.7 and fig.args["title"] == "odometry (wheels, 2d)"
    assert res.summary == (f"odometry: 3 poses, 2.00 m, final error 0.100 m "
                           f"({10 / length:.2f}% of distance)")
    assert res.notes == ["motion from wheels"]
    np.testing.assert_array_equal(res.trajectory.stamps, t)
    np.testing.assert_allclose(res.trajectory.positions, [[0, 0, 0], [1, 0, 0], [2, 0, 0]],
                               atol=1e-15)
    np.testing.assert_allclose(res.trajectory.quaternions, yaw_to_quat(np.zeros(3)), atol=0)
    assert res.covariances.shape == (3, 3, 3)
    two = _stream("ground_truth", "/truth", t[1:], position=gt_pos[1:],
                  orientation=gt.columns["orientation"][1:], covariance=np.zeros((2, 6, 6)))
    m2 = odometry(_ds(_wheels(t, angles), two), cfg, robot).metrics     # two poses suffice
    assert m2["matched_poses"] == 2
    np.testing.assert_allclose(m2["final_position_error_m"], 0.1, rtol=1e-9)
    for ds in (_ds(_wheels(t, angles)), _ds(_wheels(t, angles), _stream(
            "ground_truth", "/truth", t[:1], position=gt_pos[:1],
            orientation=yaw_to_quat(np.zeros(1)), covariance=np.zeros((1, 6, 6))))):
        res = odometry(ds, cfg, robot)
        assert res.summary == "odometry: 3 poses, 2.00 m"
        assert res.figures["odometry.png"].args["truth_xy"] is None
        assert "final_position_error_m" not in res.metrics


def test_a_real_log_on_the_built_in_profile_gets_one_warning(loctool, tmp_path):
    """A log loctool did not simulate, run on the built-in robot profile: one warning line
    naming the defaults applied; none with a profile of its own, none for a simulated run."""
    from tests.logs_helpers import write_carmen

    log = tmp_path / "real.clf"
    write_carmen(log, n=30)
    r = loctool("odometry", log, "-o", tmp_path / "a")
    assert r.code == 0, r
    warn = [x for x in r.err.splitlines() if "runs on the built-in defaults" in x]
    assert len(warn) == 1 and "k_r = k_l = 1e-05 m" in warn[0] and "wheelbase 0.34 m" in warn[0]
    assert "calibrate odometry LOG --reference" in warn[0]
    prof = tmp_path / "robot.yaml"
    prof.write_text("robot:\n  wheelbase: 0.4\n  k_r: 1.0e-3\n  k_l: 1.0e-3\n")
    r = loctool("odometry", log, "--config", prof, "-o", tmp_path / "b")
    assert r.code == 0 and "built-in defaults" not in r.err, r
    sim = simulate(tmp_path, "mcap")
    r = loctool("odometry", sim, "-o", tmp_path / "c")
    assert r.code == 0 and "built-in defaults" not in r.err, r
