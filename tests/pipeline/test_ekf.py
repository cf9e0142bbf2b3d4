"""EKF localization on a line map: accuracy, consistency, lost-track detection."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from tests.oracles import central

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "samples/office"


@pytest.fixture(scope="module")
def line_map(tmp_path_factory):
    from loctool.cli.main import run

    out = tmp_path_factory.mktemp("map") / "map"
    assert run(["-q", "build-map", str(SAMPLE / "run_000/log.mcap"), "--type", "lines",
                "-o", str(out)]) == 0
    return out / "map_lines.yaml"


@pytest.mark.slow
def test_office_accuracy_and_consistency(loctool, line_map, tmp_path):
    """The second run localized in the map of the first: ATE < 5 cm, NEES and NIS inside
    their 95% bounds."""
    from scipy.stats import chi2

    out = tmp_path / "loc"
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map", line_map,
                "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["ate_rmse_m"] < 0.05
    assert chi2.ppf(0.025, 3) < m["nees_mean"] < chi2.ppf(0.975, 3)
    assert 0.8 < m["nis_mean_normalised"] < 1.2 and m["nis_share_inside_95"] > 0.9
    assert m["lost_intervals_ns"] == []
    assert m["match_rate"] > 0.9
    assert m["map_fit_median"] > 0.9 and m["map_fit_low_share"] < 0.02
    assert "ekf: the map explains only" not in r.err
    cov = np.load(out / "covariances.npy")
    assert np.all(np.linalg.eigvalsh(cov) > 0)  # Joseph form: symmetric positive definite
    rows = (out / "trajectory.tum").read_text().splitlines()
    assert len(rows) == m["scans"] and all(len(x.split()) == 8 for x in rows)


@pytest.mark.slow
def test_kidnapping_is_reported_within_2_s(loctool, line_map, tmp_path):
    sim = tmp_path / "kidnap"
    assert loctool("-q", "simulate", "kidnap", "-o", sim, "--set", "simulate.laser.beams=180",
                   "--set", "simulate.laser.rate_hz=5", "--set",
                   "simulate.odometry_rate_hz=20").code == 0
    out = tmp_path / "loc"
    assert loctool("localize", sim / "run_000/log.mcap", "--method", "ekf", "--map", line_map,
                   "-o", out).code == 0
    m = json.loads((out / "metrics.json").read_text())
    kidnap = yaml.safe_load((sim / "run_000/truth.yaml").read_text())["events"][0]["stamp_ns"]
    starts = [a for a, _ in m["lost_intervals_ns"]]
    assert starts and all(a > kidnap for a in starts)
    assert (starts[0] - kidnap) * 1e-9 <= 2.0


@pytest.mark.slow
def test_a_wrong_start_is_reported_by_the_map_fit(loctool, line_map, tmp_path):
    """Started 4.5 m south of the truth, facing north (the run starts at 18.5, 10.5 facing
    west): whatever the filter's own bookkeeping says, the map explains few beams at its
    poses, and one warning line says so (exit 0). (From 1.5, 1.5, 0, the office's 180°
    image of the true start, it tracks the mirrored run and the map fits: 0.88.)"""
    out = tmp_path / "loc"
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map", line_map,
                "--initial-pose", "18.5,6.0,1.5708", "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["map_fit_median"] < 0.5
    assert m["localized"] is False and "lost for" in m["localized_reason"]
    warnings = [x for x in r.err.splitlines() if "WARNING" in x or "warning" in x]
    assert len(warnings) == 1 and "ekf did not localize: lost for" in warnings[0], r.err


@pytest.mark.slow
def test_never_lost_on_the_office_runs(loctool, line_map, tmp_path):
    out = tmp_path / "loc"
    assert loctool("localize", SAMPLE / "run_000/log.mcap", "--method", "ekf", "--map",
                   line_map, "-o", out).code == 0
    assert json.loads((out / "metrics.json").read_text())["lost_intervals_ns"] == []


def _sensor(x, mount):
    """The sensor pose (x_s, y_s, θ_s) of robot pose x, composed here from the mounting."""
    c, s = np.cos(x[2]), np.sin(x[2])
    return x[0] + c * mount[0] - s * mount[1], x[1] + s * mount[0] + c * mount[1], \
        x[2] + mount[2]


def _line_h(x, A, R, mount):
    """ekf.line_measurement's (α̂, r̂) as a function of the pose (the line fixed) and of the
    map line (the pose fixed), each (1, 2): what central differentiates."""
    from loctool.pipeline.ekf import line_measurement

    def of_pose(q):
        a, r, _, _ = line_measurement(q, A, R, mount)
        return np.stack([a, r], axis=1)

    def of_line(m):
        a, r, _, _ = line_measurement(x, m[:1], m[1:], mount)
        return np.stack([a, r], axis=1)

    return of_pose, of_line


_LEVER = st.tuples(st.floats(0.05, 0.5) | st.floats(-0.5, -0.05),
                   st.floats(0.05, 0.5) | st.floats(-0.5, -0.05), st.floats(-3.1, 3.1))
_MOUNT = st.just((0.0, 0.0, 0.0)) | _LEVER
_POSE = st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-3.1, 3.1))


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(_POSE, _MOUNT, st.floats(-3.1, 3.1), st.floats(0.2, 5.0), st.booleans())
@example((1.0, -0.5, 0.7), (0.1, 0.05, 0.2), 2.0, 1.5, True)     # flipped, lever arm
@example((1.0, -0.5, 0.7), (0.1, 0.05, 0.2), 0.3, 1.5, False)    # not flipped, lever arm
@example((3.0, 2.0, -2.0), (0.0, 0.0, 0.0), -2.5, 0.8, True)     # flipped, no lever arm
def test_line_measurement_and_its_jacobians(pose, mount, alpha, dist, flipped):
    """ekf.line_measurement on one map line: (α̂, r̂) is the line as the sensor sees it (the
    foot of its perpendicular, in the sensor frame), and ∇h, G are the central differences
    of that prediction — for lines flipped (r̂ < 0 before the flip) and not, with a lever
    arm (mount x, y ≠ 0) and without."""
    from loctool.pipeline.ekf import line_measurement
    from loctool.pipeline.geometry import wrap_angle

    x = np.array(pose)
    xs, ys, ths = _sensor(x, mount)
    # the map line at ``dist`` from the sensor, on the side of its normal or behind it
    along = xs * np.cos(alpha) + ys * np.sin(alpha)
    r_w = along - dist if flipped else along + dist
    assume(r_w >= 0.0)              # map lines are stored canonical, r ≥ 0
    A, R = np.array([alpha]), np.array([r_w])
    a_hat, r_hat, H, G = line_measurement(x, A, R, mount)
    # two points of the map line, moved into the sensor frame; the foot of the
    # perpendicular from the sensor to the line through them
    c, s = np.cos(ths), np.sin(ths)
    pts = r_w * np.array([np.cos(alpha), np.sin(alpha)]) + np.outer(
        [-1.0, 2.0], [-np.sin(alpha), np.cos(alpha)]) - [xs, ys]
    q = pts @ np.array([[c, -s], [s, c]])
    u = (q[1] - q[0]) / np.linalg.norm(q[1] - q[0])
    fx, fy = q[0] - (q[0] @ u) * u
    assert r_hat[0] == pytest.approx(np.hypot(fx, fy), abs=1e-9)
    assert r_hat[0] == pytest.approx(dist, abs=1e-9)
    assert abs(wrap_angle(a_hat[0] - np.arctan2(fy, fx))) < 1e-9

    h_of_pose, h_of_line = _line_h(x, A, R, mount)

    np.testing.assert_allclose(H, central(h_of_pose, x, angle=0), atol=1e-6)
    np.testing.assert_allclose(G, central(h_of_line, np.array([alpha, r_w]), angle=0), atol=1e-6)


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(_POSE, _MOUNT, st.floats(0.3, 15.0), st.floats(-3.1, 3.1))
@example((1.0, -0.5, 0.7), (0.1, 0.05, 0.2), 3.0, 1.0)
def test_beacon_measurement_and_its_jacobian(pose, mount, rho, bearing):
    """ekf.beacon_measurement: (ρ, φ) is the beacon in the sensor frame, ∇h the central
    differences of that prediction, with a lever arm and without."""
    from loctool.pipeline.ekf import beacon_measurement
    from loctool.pipeline.geometry import wrap_angle

    x = np.array(pose)
    xs, ys, ths = _sensor(x, mount)
    b = np.array([[xs + rho * np.cos(ths + bearing), ys + rho * np.sin(ths + bearing)]])
    got_rho, got_phi, H = beacon_measurement(x, b, mount)
    assert got_rho[0] == pytest.approx(rho, abs=1e-9)
    assert abs(wrap_angle(got_phi[0] - bearing)) < 1e-9

    def h(q):
        r, p, _ = beacon_measurement(q, b, mount)
        return np.stack([r, p], axis=1)

    num = central(h, x, angle=1)
    np.testing.assert_allclose(H, num, atol=1e-6)


@pytest.mark.parametrize("flipped", [True, False])
def test_one_observation_moves_run_ekf_as_the_linearised_update_predicts(flipped):
    """One line observed once through run_ekf, with a lever arm: the pose and covariance
    after the update are the information-form update of a numerically linearised h (∇h
    and G by central differences of line_measurement), flipped line and not."""
    from loctool.pipeline.ekf import EkfConfig, line_measurement, run_ekf
    from loctool.pipeline.geometry import wrap_angle
    from loctool.pipeline.linemap import LineMap
    from loctool.pipeline.lines import Lines

    mount = (0.25, -0.12, 0.3)
    x0 = np.array([2.0, 1.0, 0.4])
    P0 = np.array([[0.010, 0.002, 0.001], [0.002, 0.008, -0.001], [0.001, -0.001, 0.004]])
    xs, ys, _ = _sensor(x0, mount)
    alpha = 1.1
    along = xs * np.cos(alpha) + ys * np.sin(alpha)
    r_w = along - 1.2 if flipped else along + 1.2
    A, R = np.array([alpha]), np.array([r_w])
    MC = np.array([[2e-4, 1e-5], [1e-5, 3e-4]])
    nan2 = np.full((1, 2), np.nan)              # no end points: no overlap test
    m = LineMap(A, R, MC[None], nan2, nan2, np.array([5]), np.array([0]))
    # what the sensor sees from a pose 4 cm and 0.03 rad away, as the observation
    a_true, r_true, _, _ = line_measurement(x0 + [0.03, -0.025, 0.03], A, R, mount)
    assert (r_w - along < 0) == flipped
    Rz = np.array([[4e-4, 0.0], [0.0, 1e-4]])
    obs = Lines(np.array([0]), a_true, r_true, Rz[None], np.zeros((1, 2)), np.ones((1, 2)),
                np.array([30]))
    res = run_ekf(np.array([0]), np.zeros((1, 3)), np.zeros((1, 3, 3)), obs, m, np.ones(1),
                  mount, x0, P0, EkfConfig())
    assert res.matched[0] == 1

    h_of_pose, h_of_line = _line_h(x0, A, R, mount)

    Hn = central(h_of_pose, x0, angle=0)[0]
    Gn = central(h_of_line, np.array([alpha, r_w]), angle=0)[0]
    z_hat = h_of_pose(x0)[0]
    v = np.array([wrap_angle(a_true[0] - z_hat[0]), r_true[0] - z_hat[1]])
    # the oracle is the information form, not the gain form: information adds,
    # P1⁻¹ = P0⁻¹ + Hᵀ N⁻¹ H, and x1 = x0 + P1 Hᵀ N⁻¹ v, with N = R + G M Gᵀ
    Ni = np.linalg.inv(Rz + Gn @ MC @ Gn.T)
    P1 = np.linalg.inv(np.linalg.inv(P0) + Hn.T @ Ni @ Hn)
    x1 = x0 + P1 @ Hn.T @ Ni @ v
    np.testing.assert_allclose(res.poses[0], x1, atol=1e-7)
    np.testing.assert_allclose(res.covariances[0], P1, rtol=1e-5, atol=1e-10)
    # NIS vᵀ S⁻¹ v with S⁻¹ by the Woodbury identity: N⁻¹ − N⁻¹ H P1 Hᵀ N⁻¹
    Si = Ni - Ni @ Hn @ P1 @ Hn.T @ Ni
    assert res.nis[0] == pytest.approx(v @ Si @ v, rel=1e-5)


def test_wrong_map_kind_is_one_line(loctool, tmp_path):
    out = tmp_path / "loc"
    grid = tmp_path / "map.yaml"
    grid.write_text("image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map", grid,
                "-o", out)
    assert r.code == 2 and "cannot use the grid map" in r.err
    assert len(r.err.strip().splitlines()) == 1 and not out.exists()
    odd = tmp_path / "odd.yaml"
    odd.write_text("something: 1\n")
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map", odd,
                "-o", out)
    assert r.code == 1 and "no map kind recognised" in r.err
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map",
                SAMPLE / "world.yaml", "-o", out, "--initial-pose", "1,2")
    assert r.code == 2 and "x,y,theta" in r.err


@pytest.mark.slow
def test_beacon_ekf_range_bearing(loctool, tmp_path, office720):
    """--method ekf with a beacon map (the world file's beacons): range-bearing updates."""
    from scipy.stats import chi2

    sim = office720
    out = tmp_path / "loc"
    r = loctool("localize", sim / "run_000/log.mcap", "--method", "ekf", "--map",
                sim / "world.yaml", "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["method"] == "ekf-beacons"
    assert m["ate_rmse_m"] < 0.05 and m["match_rate"] > 0.9
    assert chi2.ppf(0.025, 3) < m["nees_mean"] < chi2.ppf(0.975, 3)


@pytest.mark.slow
def test_joint_compatibility_option(loctool, line_map, tmp_path):
    out = tmp_path / "jcbb"
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map", line_map,
                "-o", out, "--set", "ekf.association=jcbb")
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["ate_rmse_m"] < 0.05 and m["match_rate"] > 0.9 and m["lost_intervals_ns"] == []


@pytest.mark.slow
def test_triangulation_seeds_the_ekf(loctool, line_map, tmp_path, office720):
    """No initial pose given: a ToTal fix from the beacons starts the filter."""
    sim = office720
    log = sim / "run_000/log.mcap"
    out = tmp_path / "seeded"
    r = loctool("-v", "localize", log, "--method", "ekf", "--map", line_map, "-o", out,
                "--initial-pose", "triangulation", "--beacons", sim / "world.yaml")
    assert r.code == 0, r
    assert "ToTal fix" in r.err
    m = json.loads((out / "metrics.json").read_text())
    assert m["ate_rmse_m"] < 0.05
    r = loctool("localize", log, "--method", "ekf", "--map", line_map, "-o", tmp_path / "x",
                "--initial-pose", "triangulation")
    assert r.code == 2 and "--beacons" in r.err


def _jcbb_by_enumeration(d2, v, H, P, Rz, Mc, level):
    """Joint compatibility by enumerating every assignment of observations to lines (or to
    none): an assignment is admissible when each of its prefixes, in observation order,
    passes the joint χ² test (JCBB's branching rule); the most pairings win, then the
    smallest joint NIS."""
    import itertools

    from scipy.stats import chi2

    J, L = d2.shape
    best = (0, 0.0, ())
    for assign in itertools.product([None, *range(L)], repeat=J):
        pairs = [(j, i) for j, i in enumerate(assign) if i is not None]
        if any(not np.isfinite(d2[j, i]) for j, i in pairs):
            continue
        nis, ok = 0.0, True
        for q in range(1, len(pairs) + 1):
            sub = pairs[:q]
            vv = np.concatenate([v[j, i] for j, i in sub])
            HH = np.concatenate([H[i] for _, i in sub])
            S = HH @ P @ HH.T + np.block([[Rz[j] + Mc[i] if a == b else np.zeros((2, 2))
                                           for b, (j, i) in enumerate(sub)]
                                          for a, _ in enumerate(sub)])
            nis = float(vv @ np.linalg.inv(S) @ vv)
            if nis > chi2.ppf(level, 2 * q):
                ok = False
                break
        if ok and (len(pairs) > best[0] or (len(pairs) == best[0] and pairs
                                             and nis < best[1])):
            best = (len(pairs), nis, tuple(pairs))
    return best


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(st.integers(0, 10_000))
def test_jcbb_finds_the_best_jointly_compatible_pairing(seed):
    """ekf._jcbb (Neira & Tardós's branch and bound) against enumerating every assignment,
    on random problems of three observations and two lines with correlated predictions, some
    individual pairings out of the gate."""
    from scipy.stats import chi2

    from loctool.pipeline.ekf import _jcbb

    rng = np.random.default_rng(seed)
    J, L = 3, 2
    A = rng.normal(0, 0.1, (3, 3))
    P = A @ A.T + 1e-3 * np.eye(3)
    H = rng.normal(0, 1, (L, 2, 3))
    Rz = np.tile(np.diag([4e-3, 2e-3]), (J, 1, 1))
    Mc = np.tile(np.diag([1e-3, 1e-3]), (L, 1, 1))
    v = rng.normal(0, 0.12, (J, L, 2))
    d2 = np.array([[v[j, i] @ np.linalg.solve(H[i] @ P @ H[i].T + Rz[j] + Mc[i], v[j, i])
                    for i in range(L)] for j in range(J)])
    d2 = np.where(d2 <= chi2.ppf(0.99, 2), d2, np.inf)
    line, ok = _jcbb(d2, v, H, P, Rz, Mc, 0.99)
    n, nis, pairs = _jcbb_by_enumeration(d2, v, H, P, Rz, Mc, 0.99)
    assert ok.dtype == bool and line.dtype == np.int64
    assert int(ok.sum()) == n
    assert tuple((j, int(line[j])) for j in range(J) if ok[j]) == pairs


def test_jcbb_with_no_candidate_pairs_nothing():
    from loctool.pipeline.ekf import _jcbb

    line, ok = _jcbb(np.full((2, 3), np.inf), np.zeros((2, 3, 2)), np.zeros((3, 2, 3)),
                     np.eye(3), np.tile(np.eye(2), (2, 1, 1)), np.tile(np.eye(2), (3, 1, 1)), 0.99)
    assert not ok.any() and line.tolist() == [0, 0]


@pytest.mark.parametrize("offset, matched", [((0.03, -0.025, 0.02), 1), ((0.6, 0.0, 0.0), 0)])
def test_one_beacon_observation_through_run_beacon_ekf(offset, matched, progress_log):
    """One range–bearing observation of a beacon through run_beacon_ekf, with a lever arm:
    the update is the information-form update with ∇h by central differences of
    beacon_measurement; an observation 0.6 m off (d² far beyond the χ²(2) gate) is
    rejected and leaves the prior."""
    from loctool.pipeline.ekf import EkfConfig, beacon_measurement, run_beacon_ekf
    from loctool.pipeline.geometry import wrap_angle

    mount = (0.2, 0.1, -0.3)
    beacons = np.array([[4.0, 3.0], [40.0, -30.0]])
    x0 = np.array([1.0, 0.5, 0.3])
    P0 = np.array([[0.010, 0.002, 0.001], [0.002, 0.008, -0.001], [0.001, -0.001, 0.004]])
    rho_t, phi_t, _ = beacon_measurement(x0 + offset, beacons[:1], mount)
    s_r, s_b = 0.02, 0.01
    res = run_beacon_ekf(np.array([0]), np.zeros((1, 3)), np.zeros((1, 3, 3)), np.array([0]),
                         rho_t, phi_t, beacons, mount, x0, P0, EkfConfig(), s_r, s_b,
                         progress_log)
    assert res.matched.dtype == np.int64 and res.observed.dtype == np.int64
    assert (res.matched[0], res.observed[0], res.rejected[0]) == (matched, 1, 1 - matched)
    assert progress_log.bars[0]["done"] == 1
    if not matched:
        np.testing.assert_array_equal(res.poses[0], x0)
        np.testing.assert_array_equal(res.covariances[0], P0)
        return

    def h(q):
        r, p, _ = beacon_measurement(q, beacons[:1], mount)
        return np.stack([r, p], axis=1)

    Hn = central(h, x0, angle=1)[0]
    z_hat = h(x0)[0]
    v = np.array([rho_t[0] - z_hat[0], wrap_angle(phi_t[0] - z_hat[1])])
    N = np.diag([s_r ** 2, s_b ** 2])
    P1 = np.linalg.inv(np.linalg.inv(P0) + Hn.T @ np.linalg.inv(N) @ Hn)
    x1 = x0 + P1 @ Hn.T @ np.linalg.inv(N) @ v
    np.testing.assert_allclose(res.poses[0], x1, atol=1e-7)
    np.testing.assert_allclose(res.covariances[0], P1, rtol=1e-5, atol=1e-10)


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(_POSE, st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)))
def test_prediction_is_composition_with_its_jacobians(pose, delta):
    """ekf's prediction step: x ⊕ Δ (against geometry.compose2, itself checked against
    matrix products) and F_x P F_xᵀ + F_Δ Σ_Δ F_Δᵀ with F_x, F_Δ the central differences
    of the composition."""
    from loctool.pipeline.ekf import _predict
    from loctool.pipeline.geometry import compose2, wrap_angle

    x, d = np.array(pose), np.array(delta)
    P = np.array([[0.02, 0.004, 0.001], [0.004, 0.03, -0.002], [0.001, -0.002, 0.01]])
    Q = np.array([[1e-3, 2e-4, 0.0], [2e-4, 4e-4, 1e-4], [0.0, 1e-4, 2e-4]])
    x1, P1 = _predict(x, P, d, Q)
    want = compose2(x, d)
    np.testing.assert_allclose(x1[:2], want[:2], atol=1e-12)
    assert abs(wrap_angle(x1[2] - want[2])) < 1e-12 and -np.pi < x1[2] <= np.pi

    J = central(lambda z: compose2(z[:3], z[3:])[None], np.concatenate([x, d]), angle=2)[0]
    Fx, Fd = J[:, :3], J[:, 3:]
    np.testing.assert_allclose(P1, Fx @ P @ Fx.T + Fd @ Q @ Fd.T, atol=1e-8)


def test_lost_intervals_are_the_runs_of_lost_scans():
    from loctool.pipeline.ekf import lost_intervals

    stamps = np.arange(10, 20) * 100
    lost = np.array([1, 1, 0, 0, 1, 0, 1, 1, 1, 1], bool)
    assert lost_intervals(stamps, lost) == [(1000, 1100), (1400, 1400), (1600, 1900)]
    assert lost_intervals(stamps, np.zeros(10, bool)) == []
    assert lost_intervals(stamps[:1], np.ones(1, bool)) == [(1000, 1000)]


# --------------------------------------------------------------------------------------------
# hand-made single-scan scenes: gating, visibility, overlap, joint compatibility, bookkeeping


def _normal_form(p, q):
    """(α, r) of the line through points p and q, r ≥ 0 its distance from the origin and α
    the direction of its normal, by plain geometry (the foot of the perpendicular)."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    u = (q - p) / np.linalg.norm(q - p)
    foot = p - (p @ u) * u
    return float(np.arctan2(foot[1], foot[0])), float(np.hypot(*foot))


def _to_laser(w, x, mount):
    """World points (n, 2) in the laser frame of robot pose x."""
    xs, ys, ths = _sensor(x, mount)
    c, s = np.cos(ths), np.sin(ths)
    d = np.atleast_2d(w) - [xs, ys]
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])


def _line_map(lines, ends=None, cov=None):
    """A LineMap of (α, r) rows, with world end points (or none: NaN)."""
    from loctool.pipeline.linemap import LineMap

    A = np.array([a for a, _ in lines], float)
    R = np.array([r for _, r in lines], float)
    k = A.size
    cov = np.tile(np.diag([1e-6, 1e-6]), (k, 1, 1)) if cov is None else np.asarray(cov, float)
    if ends is None:
        p0 = p1 = np.full((k, 2), np.nan)
    else:
        p0, p1 = (np.array([e[i] for e in ends], float) for i in (0, 1))
    return LineMap(A, R, cov, p0, p1, np.full(k, 5), np.zeros(k, np.int64))


def _obs(scan, alpha, r, cov, p0=None, p1=None):
    """Lines observed: scan index, (α, r), their covariance, laser-frame end points."""
    from loctool.pipeline.lines import Lines

    n = len(scan)
    p0 = np.zeros((n, 2)) if p0 is None else np.asarray(p0, float)
    p1 = np.ones((n, 2)) if p1 is None else np.asarray(p1, float)
    return Lines(np.asarray(scan, np.int64), np.asarray(alpha, float), np.asarray(r, float),
                 np.asarray(cov, float), p0, p1, np.full(n, 20, np.int64))


def _one_scan(m, obs, x0, P0, cfg, mount=(0.0, 0.0, 0.0), credibility=None, progress=None):
    from loctool.pipeline.ekf import run_ekf
    from loctool.pipeline.progress import no_progress

    cred = np.ones(len(m.alpha)) if credibility is None else np.asarray(credibility, float)
    return run_ekf(np.array([0]), np.zeros((1, 3)), np.zeros((1, 3, 3)), obs, m, cred, mount,
                   np.asarray(x0, float), np.asarray(P0, float), cfg, progress or no_progress)


def test_mahalanobis2_is_the_quadratic_form_of_the_inverse():
    """ekf._mahalanobis2 on a batch of correlated 2×2 covariances: vᵀ S⁻¹ v as numpy's
    linear solver gives it."""
    from loctool.pipeline.ekf import _mahalanobis2

    rng = np.random.default_rng(7)
    B = rng.normal(0, 1, (4, 3, 2, 2))
    S = B @ np.swapaxes(B, -1, -2) + 0.1 * np.eye(2)
    v = rng.normal(0, 1, (4, 3, 2))
    want = np.einsum("...i,...i->...", v, np.linalg.solve(S, v[..., None])[..., 0])
    np.testing.assert_allclose(_mahalanobis2(v, S), want, rtol=1e-12)


def test_block_diag_is_scipys():
    """ekf._block_diag of three 2×2 blocks is scipy.linalg.block_diag of them."""
    from scipy.linalg import block_diag

    from loctool.pipeline.ekf import _block_diag

    b = np.arange(12.0).reshape(3, 2, 2) + 1
    np.testing.assert_array_equal(_block_diag(b), block_diag(*b))


def _gating_scene():
    """A robot at the origin (no lever arm) with P = diag(2e-4, 2e-4, 1e-4) and a map line
    α = 0.5, r = 3 of covariance diag(1e-4, 3e-4); observations of covariance
    diag(2e-4, 5e-4). By hand, ∇h = [0 0 −1; −cos α −sin α 0] and G = I here, so
    S = diag(1e-4 + 2e-4 + 1e-4, (cos²α + sin²α)·2e-4 + 5e-4 + 3e-4) = diag(4e-4, 1e-3):
    the first observation (+0.04 rad, +√4e-3 m) has d² = 4 + 4 = 8 < χ²₂(0.99) = 9.21, the
    second (−0.04 rad, −√6e-3 m) d² = 4 + 6 = 10 > 9.21."""
    m = _line_map([(0.5, 3.0)], cov=[np.diag([1e-4, 3e-4])])
    Rz = np.tile(np.diag([2e-4, 5e-4]), (2, 1, 1))
    obs = _obs([0, 0], [0.54, 0.46], [3 + np.sqrt(4e-3), 3 - np.sqrt(6e-3)], Rz)
    return m, obs, np.zeros(3), np.diag([2e-4, 2e-4, 1e-4])


def test_gate_admits_d2_8_and_rejects_d2_10():
    """run_ekf's χ² gate on _gating_scene's hand-computed d²: at gate_chi2 0.99 (9.21) the
    observation at d² = 8 matches, the one at d² = 10 is rejected, and the update's NIS is
    8 (one match: S as computed by hand); at 0.995 (χ²₂ = 10.60) both match."""
    from scipy.stats import chi2

    from loctool.pipeline.ekf import EkfConfig

    m, obs, x0, P0 = _gating_scene()
    assert chi2.ppf(0.99, 2) < 10 < chi2.ppf(0.995, 2)
    res = _one_scan(m, obs, x0, P0, EkfConfig())
    assert (res.matched[0], res.rejected[0], res.observed[0], res.nis_dof[0]) == (1, 1, 2, 2)
    assert res.nis[0] == pytest.approx(8.0, rel=1e-12)
    res = _one_scan(m, obs, x0, P0, EkfConfig(gate_chi2=0.995))
    assert (res.matched[0], res.rejected[0], res.nis_dof[0]) == (2, 0, 4)


def test_credibility_threshold_keeps_lines_at_it():
    """min_credibility: _gating_scene's map line at credibility exactly the threshold is
    used (the first observation matches it), one just below it is ignored (nothing else in
    the map fits: no match); a map with no line left is a DataError."""
    from loctool.pipeline.ekf import EkfConfig
    from loctool.pipeline.errors import DataError

    _, obs, x0, P0 = _gating_scene()
    m = _line_map([(0.5, 3.0), (2.0, 1.0)], cov=np.tile(np.diag([1e-4, 3e-4]), (2, 1, 1)))
    cfg = EkfConfig(min_credibility=0.5)
    assert _one_scan(m, obs, x0, P0, cfg, credibility=[0.5, 1.0]).matched[0] == 1
    res = _one_scan(m, obs, x0, P0, cfg, credibility=[0.4999, 1.0])
    assert (res.matched[0], res.rejected[0]) == (0, 2)
    with pytest.raises(DataError, match="no lines"):
        _one_scan(m, obs, x0, P0, cfg, credibility=[0.4, 0.3])


def test_a_line_through_the_sensor_is_not_flipped():
    """line_measurement when the sensor lies on the map line (r̂ = 0 exactly, not negative):
    the line keeps the orientation α_w − θ_s and the unflipped rows of ∇h and G (by hand:
    α_w = 0, sensor at x = 1 facing 0.3 rad)."""
    from loctool.pipeline.ekf import line_measurement

    a, r, H, G = line_measurement(np.array([1.0, 0.0, 0.3]), np.array([0.0]), np.array([1.0]),
                                  (0.0, 0.0, 0.0))
    assert r[0] == 0.0 and a[0] == pytest.approx(-0.3, abs=1e-15)
    np.testing.assert_array_equal(H[0], [[0, 0, -1], [-1, 0, 0]])
    np.testing.assert_array_equal(G[0], [[1, 0], [0, 1]])


_X_SCENE = np.array([1.0, 6.0, 0.6])
_MOUNT_SCENE = (0.3, -0.2, 0.4)


def _segment_scene(Q0, Q1, W0, W1, cfg, others=()):
    """A map line from world point Q0 to Q1 (offsets from the sensor of _X_SCENE through
    _MOUNT_SCENE), the map segments ``others`` beside it, and one observation of the segment
    W0–W1 of it, its (α, r) and end points by plain geometry in the laser frame: run_ekf's
    result for the one scan."""
    xs, ys, _ = _sensor(_X_SCENE, _MOUNT_SCENE)
    Q0, Q1, W0, W1 = (np.asarray(p, float) + [xs, ys] for p in (Q0, Q1, W0, W1))
    segs = [(Q0, Q1)] + [tuple(np.asarray(p, float) + [xs, ys] for p in o) for o in others]
    m = _line_map([_normal_form(*q) for q in segs], ends=segs)
    w = _to_laser([W0, W1], _X_SCENE, _MOUNT_SCENE)
    a, r = _normal_form(w[0], w[1])
    obs = _obs([0], [a], [r], [np.diag([1e-4, 1e-4])], w[:1], w[1:])
    return _one_scan(m, obs, _X_SCENE, np.diag([1e-3, 1e-3, 1e-4]), cfg, _MOUNT_SCENE)


@pytest.mark.parametrize("Q0, Q1, seen", [
    ((3, 1), (3, 9), True),        # Q0 at √10 = 3.2 m, Q1 at 9.5 m, the middle (3, 5) 5.8 m
    ((3, 9), (3, 1), True),        # the same wall given the other way round
    ((-6, 2), (6, 2), True),       # both ends at √40 = 6.3 m, the middle at 2 m
    ((-6, 4.5), (6, 4.5), True),   # ends at 7.5 m, the middle at 4.5 m
    ((-6, 5.5), (6, 5.5), False),  # ends at 8.1 m, the middle at 5.5 m: all beyond 5 m
    ((7, -2), (7, 2), False),      # ends at 7.3 m, the middle at 7 m
])
def test_map_lines_beyond_max_range_are_not_predicted(Q0, Q1, seen):
    """max_range = 5 m: a map line whose nearest end point or middle (offsets from the
    sensor, distances by hand in the comments) is within 5 m of the sensor matches the
    observation of it, one further away does not — with a lever arm, the sensor away from
    the origin."""
    from loctool.pipeline.ekf import EkfConfig

    res = _segment_scene(Q0, Q1, Q0, Q1, EkfConfig(max_range=5.0))
    assert (res.matched[0], res.rejected[0]) == (int(seen), int(not seen))


def _along(t, dist=2.0, normal=0.3):
    """The point at parameter t along the line at ``dist`` from the sensor whose normal
    points at ``normal`` (offsets from the sensor)."""
    n = np.array([np.cos(normal), np.sin(normal)])
    return dist * n + t * np.array([-n[1], n[0]])


@pytest.mark.parametrize("t0, t1, seen", [
    (0.0, 1.0, True),      # inside the map segment t ∈ [−1, 3]
    (3.3, 4.5, True),      # 0.3 m beyond its end: inside the 0.5 m margin
    (4.5, 3.3, True),      # the same, its end points the other way round
    (3.7, 5.0, False),     # 0.7 m beyond its end
    (5.0, 3.7, False),
    (-2.8, -1.7, False),   # 0.7 m before its start
    (-1.4, -2.8, True),    # 0.4 m before its start
    (-4.0, 6.0, True),     # covering it
    (3.55, 5.0, False),    # 0.55 m beyond its end
])
@pytest.mark.parametrize("normal", [0.3, 0.8])
def test_observed_segments_must_overlap_the_map_segment(t0, t1, seen, normal):
    """overlap_margin 0.5 m: an observed segment along the map line (parameters t of the
    points along it, the map segment t ∈ [−1, 3]) matches when its gap to the map segment
    is below the margin, whatever the order of either's end points — the observed end
    points moved from the laser frame to the map frame through a rotated, offset sensor;
    walls at two slants (normals 0.3 and 0.8 rad), alone in the map or beside a second
    segment far from the observation (4 m away, across it)."""
    from loctool.pipeline.ekf import EkfConfig

    across = (_along(-1, 4.0, normal + 1.5), _along(2, 4.0, normal + 1.5))
    for others in ((), (across,)):
        for q0, q1 in ((-1, 3), (3, -1)):
            res = _segment_scene(_along(q0, normal=normal), _along(q1, normal=normal),
                                 _along(t0, normal=normal), _along(t1, normal=normal),
                                 EkfConfig(), others)
            assert (res.matched[0], res.rejected[0]) == (int(seen), int(not seen))


def test_a_map_line_needs_both_end_points_to_be_gated_by_them():
    """A map line with one end point unknown (NaN) counts as a line without end points: no
    range or overlap test, the observation of a far segment of it matches; with both end
    points known the same observation (7 m beyond the end) does not."""
    from loctool.pipeline.ekf import EkfConfig

    xs, ys, _ = _sensor(_X_SCENE, _MOUNT_SCENE)
    Q0, Q1 = _along(-1) + [xs, ys], _along(3) + [xs, ys]
    w = _to_laser([_along(10) + [xs, ys], _along(12) + [xs, ys]], _X_SCENE, _MOUNT_SCENE)
    a, r = _normal_form(w[0], w[1])
    obs = _obs([0], [a], [r], [np.diag([1e-4, 1e-4])], w[:1], w[1:])
    P0 = np.diag([1e-3, 1e-3, 1e-4])
    for ends, seen in [((Q0, [np.nan, Q1[1]]), 1), (([Q0[0], np.nan], Q1), 1), ((Q0, Q1), 0)]:
        m = _line_map([_normal_form(Q0, Q1)], ends=[ends])
        res = _one_scan(m, obs, _X_SCENE, P0, EkfConfig(max_range=5.0), _MOUNT_SCENE)
        assert res.matched[0] == seen
    # each line by its own end points: beside a line without any, the far one is still gated
    m = _line_map([_normal_form(Q0, Q1), (2.5, 1.0)], ends=[(Q0, Q1), ([np.nan] * 2,) * 2])
    res = _one_scan(m, obs, _X_SCENE, P0, EkfConfig(max_range=5.0), _MOUNT_SCENE)
    assert (res.matched[0], res.rejected[0]) == (0, 1)


def _information_update(x, P, rows, mount=(0.0, 0.0, 0.0)):
    """The update of pose x, covariance P by observations rows = [(z, (α_w, r_w), R_z, M)]
    of map lines through the ``mount``, in information form with ∇h and G the
    central differences of line_measurement: P⁺ = (P⁻¹ + Hᵀ N⁻¹ H)⁻¹,
    x⁺ = x + P⁺ Hᵀ N⁻¹ v, N = blockdiag(R_z + G M Gᵀ); the NIS vᵀ S⁻¹ v with S⁻¹ by the
    Woodbury identity."""
    from scipy.linalg import block_diag

    from tests.oracles import wrap

    Hs, vs, Ns = [], [], []
    for z, (a, r), Rz, M in rows:
        h_of_pose, h_of_line = _line_h(x, np.array([a]), np.array([r]), mount)
        Hs.append(central(h_of_pose, x, angle=0)[0])
        G = central(h_of_line, np.array([a, r]), angle=0)[0]
        zh = h_of_pose(x)[0]
        vs.append([wrap(z[0] - zh[0]), z[1] - zh[1]])
        Ns.append(Rz + G @ M @ G.T)
    H, v, Ni = np.concatenate(Hs), np.concatenate(vs), np.linalg.inv(block_diag(*Ns))
    P1 = np.linalg.inv(np.linalg.inv(P) + H.T @ Ni @ H)
    x1 = x + P1 @ H.T @ Ni @ v
    return x1, P1, float(v @ (Ni - Ni @ H @ P1 @ H.T @ Ni) @ v)


def test_nearest_neighbour_and_jcbb_on_two_contradicting_observations():
    """Two observations of one wall (x = 3, α = 0, r = 3) from a robot at the origin whose
    position is uncertain (σ = 0.3 m): r = 3.2 (d² = 0.2²/0.0901 = 0.44) and r = 2.7
    (d² = 0.3²/0.0901 = 1.0) each pass the gate, so nearest-neighbour matching takes both;
    jointly they put the wall 0.5 m apart with only σ_r = 1 cm each (joint NIS ≈ 1200, far
    beyond χ²₄), so JCBB keeps the one with the smaller NIS, r = 3.2. Either update is the
    information-form update with those observations."""
    from loctool.pipeline.ekf import EkfConfig

    M, Rz = np.diag([1e-6, 1e-6]), np.diag([1e-4, 1e-4])
    m = _line_map([(0.0, 3.0)], cov=[M])
    obs = _obs([0, 0], [0.0, 0.0], [3.2, 2.7], [Rz, Rz])
    x0, P0 = np.zeros(3), np.diag([0.09, 0.09, 1e-4])
    res_nn = _one_scan(m, obs, x0, P0, EkfConfig())
    res_jc = _one_scan(m, obs, x0, P0, EkfConfig(association="jcbb"))
    line = (0.0, 3.0)
    for res, rows, n in [(res_nn, [((0.0, 3.2), line, Rz, M), ((0.0, 2.7), line, Rz, M)], 2),
                         (res_jc, [((0.0, 3.2), line, Rz, M)], 1)]:
        assert (res.matched[0], res.rejected[0], res.nis_dof[0]) == (n, 2 - n, 2 * n)
        x1, P1, nis = _information_update(x0, P0, rows)
        np.testing.assert_allclose(res.poses[0], x1, atol=1e-7)
        np.testing.assert_allclose(res.covariances[0], P1, rtol=1e-5, atol=1e-10)
        assert res.nis[0] == pytest.approx(nis, rel=1e-5)


def _predicted(x, P, d, Q):
    """x ⊕ Δ by geometry.compose2 and F_x P F_xᵀ + F_Δ Q F_Δᵀ with F the central
    differences of compose2."""
    from loctool.pipeline.geometry import compose2

    J = central(lambda z: compose2(z[:3], z[3:])[None], np.concatenate([x, d]), angle=2)[0]
    return compose2(x, d), J[:, :3] @ P @ J[:, :3].T + J[:, 3:] @ Q @ J[:, 3:].T


def test_four_scans_through_run_ekf_are_predictions_and_updates(progress_log):
    """run_ekf over four scans with a lever arm, its lines given out of scan order (scans
    3, 1, 0, 1) and none in scan 2, odometry row 0 garbage (it is unused): every scan's pose,
    covariance and NIS are those of the chain of compose2 predictions and information-form
    updates (one line flipped: the sensor beyond it from the origin), and the counters and
    progress are those of the scene (1, 2, 0, 1 lines, all matched)."""
    from loctool.pipeline.ekf import EkfConfig, line_measurement, run_ekf
    from loctool.pipeline.geometry import compose2

    mount = (0.2, 0.1, 0.05)
    lines = [(0.0, 0.2), (np.pi / 2, 2.0)]            # x = 0.2 (behind), y = 2
    M = [np.diag([2e-4, 1e-4]), np.array([[1e-4, 2e-5], [2e-5, 3e-4]])]
    m = _line_map(lines, cov=M)
    deltas = np.array([[5.0, 5.0, 1.0], [0.1, 0.02, 0.05], [0.1, -0.01, 0.03],
                       [0.12, 0.0, -0.02]])
    Q = np.array([[4e-4, 1e-5, 0.0], [1e-5, 1e-4, 2e-5], [0.0, 2e-5, 1e-4]])
    dcov = np.stack([np.eye(3), Q, Q, Q])
    x0 = np.array([0.5, 0.3, 0.2])
    P0 = np.array([[0.010, 0.002, 0.001], [0.002, 0.008, -0.001], [0.001, -0.001, 0.004]])
    truth = [x0 + [0.03, -0.02, 0.02]]
    for d in deltas[1:]:
        truth.append(compose2(truth[-1], d + [0.01, -0.005, 0.004]))
    scan, which = [3, 1, 0, 1], [1, 0, 0, 1]
    z = [np.array([q[0] for q in line_measurement(truth[k], np.array([lines[i][0]]),
                                                  np.array([lines[i][1]]), mount)[:2]])
         for k, i in zip(scan, which)]
    assert _sensor(x0, mount)[0] > 0.2      # line 0 (x = 0.2) is flipped: r_w − x_s < 0
    Rz = [np.diag([3e-4, 1e-4]), np.diag([2e-4, 2e-4]), np.diag([4e-4, 1e-4]),
          np.diag([1e-4, 3e-4])]
    obs = _obs(scan, [q[0] for q in z], [q[1] for q in z], Rz)
    stamps = np.array([0, 100, 200, 300]) * 1_000_000
    res = run_ekf(stamps, deltas, dcov, obs, m, np.ones(2), mount, x0, P0, EkfConfig(),
                  progress_log)

    x, P = x0, P0
    for k in range(4):
        if k:
            x, P = _predicted(x, P, deltas[k], Q)
        rows = [(z[q], lines[which[q]], Rz[q], M[which[q]]) for q in range(4) if scan[q] == k]
        nis = np.nan
        if rows:
            x, P, nis = _information_update(x, P, rows, mount)
        np.testing.assert_allclose(res.poses[k], x, atol=1e-7)
        np.testing.assert_allclose(res.covariances[k], P, rtol=1e-5, atol=1e-10)
        np.testing.assert_allclose(res.nis[k], nis, rtol=1e-5)
    assert res.matched.tolist() == res.observed.tolist() == [1, 2, 0, 1]
    assert res.nis_dof.tolist() == [2, 4, 0, 2] and res.rejected.tolist() == [0, 0, 0, 0]
    assert res.lost.tolist() == [False] * 4
    for a in (res.matched, res.observed, res.rejected, res.nis_dof):
        assert a.dtype == np.int64
    assert res.lost.dtype == bool and res.nis.dtype == np.float64
    assert progress_log.bars == [{"label": "ekf", "total": 4, "done": 4,
                                  "counters": {"matched": 1}}]


_T0 = 1_700_000_000_000_000_000      # a stamp of today's order (ns)


def _monitor(steps, cfg=None):
    """ekf._LostMonitor's verdicts for steps (t − _T0 in ns, observed, rejected, NIS, dof)."""
    from loctool.pipeline.ekf import EkfConfig, _LostMonitor

    mon = _LostMonitor(cfg or EkfConfig(), _T0)
    return [mon.step(_T0 + t, o, r, nis, d) for t, o, r, nis, d in steps]


S_ = 1_000_000_000       # one second in ns


def test_lost_when_nothing_matched_for_more_than_1_5_s():
    """lost_no_match_s = 1.5: one unmatched observation per step is lost once the last
    match (the start) is more than 1.5 s ago — not at exactly 1.5 s, at 1.5 s + 1 ns; a
    scan that observes nothing is no evidence and restarts the clock."""
    nan = float("nan")
    steps = [(0, 1, 1, nan, 0), (15 * S_ // 10, 1, 1, nan, 0), (15 * S_ // 10 + 1, 1, 1, nan, 0),
             (16 * S_ // 10, 0, 0, nan, 0), (31 * S_ // 10, 1, 1, nan, 0),
             (32 * S_ // 10 + 1, 1, 1, nan, 0)]
    assert _monitor(steps) == [False, False, True, False, False, True]
    # observed twice, matched once each time: never lost, however long
    assert _monitor([(k * S_, 2, 1, 1.0, 2) for k in range(6)]) == [False] * 6


def test_lost_when_most_nis_in_the_window_are_high():
    """lost_nis_window_s = 2: lost when at least 5 updates lie in the last 2 s (an update
    exactly 2 s old still in it, one 2 s + 1 ns old not) and more than half of them had a
    NIS above its χ²(dof) 99.9% bound (13.82 for 2 dof, 18.47 for 4; a NIS at the bound is
    not above it)."""
    from scipy.stats import chi2

    b2 = chi2.ppf(0.999, 2)
    assert 13.8 < b2 < 13.9 and 18.4 < chi2.ppf(0.999, 4) < 18.5
    hi, lo = 20.0, 1.0
    half = S_ // 2
    # 3 of 5 high at t = 2 s (the update at 0 s still in the window); at 2.5 s that one
    # has left: 2 of 5 high
    seq = [(k * half, 1, 0, n, 2) for k, n in enumerate([hi, hi, lo, hi, lo, lo])]
    assert _monitor(seq) == [False, False, False, False, True, False]
    # 3 of 5, then 3 of 6 (not more than half)
    seq = [(k * 4 * S_ // 10, 1, 0, n, 2) for k, n in enumerate([hi, lo, hi, lo, hi, lo])]
    assert _monitor(seq) == [False, False, False, False, True, False]
    # all high, but the first of five is 2 s + 1 ns old when the fifth comes: four in it
    seq = [(t, 1, 0, hi, 2) for t in (0, half, 2 * half, 3 * half, 2 * S_ + 1)]
    assert _monitor(seq) == [False] * 5
    # four high of four: too few to tell
    assert _monitor([(k * half, 1, 0, hi, 2) for k in range(4)]) == [False] * 4
    # exactly at the bound is not above it
    assert _monitor([(k * half, 1, 0, b2, 2) for k in range(5)]) == [False] * 5
    # each dof its own bound: NIS 15 is high for 2 dof, not for 4
    seq = [(k * 3 * S_ // 10, 1, 0, n, d) for k, (n, d) in enumerate(
        [(lo, 2), (15.0, 4), (15.0, 4), (15.0, 4), (15.0, 4), (15.0, 4)])]
    assert _monitor(seq) == [False] * 6
    seq = [(k * 3 * S_ // 10, 1, 0, n, d) for k, (n, d) in enumerate(
        [(lo, 4), (15.0, 2), (15.0, 2), (15.0, 2), (15.0, 2), (15.0, 2)])]
    assert _monitor(seq) == [False] * 4 + [True, True]


def test_lost_when_too_many_observations_in_the_window_match_nothing():
    """lost_reject_share = 0.3: lost when at least 10 lines were observed in the last 2 s
    and more than 30% of them matched nothing (4 of 10, not 3 of 10, not 2 of 4); the
    observations of a step more than 2 s old leave the window."""
    half = S_ // 2
    seq = [(k * half, 2, r, 1.0, 2) for k, r in enumerate([0, 1, 1, 1, 1])]
    assert _monitor(seq) == [False, False, False, False, True]
    seq = [(k * half, 2, r, 1.0, 2) for k, r in enumerate([0, 1, 1, 1, 0])]
    assert _monitor(seq) == [False] * 5
    # 4 of 10 at 2 s (the step at 0 s in the window), 3 of 10 at 2.5 s (it has left)
    seq = [(k * half, 2, r, 1.0, 2) for k, r in enumerate([1, 1, 1, 1, 0, 0])]
    assert _monitor(seq) == [False, False, False, False, True, False]
    seq = [(k * half, 2, r, 1.0, 2) for k, r in enumerate([1, 0, 0, 0, 0, 0])]
    assert _monitor(seq) == [False] * 6


def test_run_ekf_reports_lost_and_recovery():
    """run_ekf on scans every 0.5 s: an observation 1 m off the only map line (rejected)
    in scans 0–5 is lost from the first scan more than 1.5 s after the start (2.0 s), the
    same observation on the line in scans 6–7 recovers; lost_intervals gives that run."""
    from loctool.pipeline.ekf import EkfConfig, lost_intervals, run_ekf

    m = _line_map([(0.5, 3.0)])
    n = 8
    r = [4.0] * 6 + [3.0] * 2
    obs = _obs(range(n), [0.5] * n, r, np.tile(np.diag([1e-4, 1e-4]), (n, 1, 1)))
    stamps = _T0 + np.arange(n) * (S_ // 2)
    res = run_ekf(stamps, np.zeros((n, 3)), np.zeros((n, 3, 3)), obs, m, np.ones(1),
                  (0.0, 0.0, 0.0), np.zeros(3), np.diag([1e-3, 1e-3, 1e-4]), EkfConfig())
    assert res.rejected.tolist() == [1] * 6 + [0] * 2
    assert res.lost.tolist() == [False] * 4 + [True] * 2 + [False] * 2
    assert lost_intervals(stamps, res.lost) == [(int(stamps[4]), int(stamps[5]))]


def _beacon_information_update(x, P, rows, mount, N):
    """The update of x, P by range–bearing observations rows = [(ρ, φ, beacon (2,))] in
    information form, ∇h by central differences of beacon_measurement, noise N each."""
    from scipy.linalg import block_diag

    from loctool.pipeline.ekf import beacon_measurement
    from tests.oracles import wrap

    Hs, vs = [], []
    for rho, phi, b in rows:
        def h(q, b=b):
            r, p, _ = beacon_measurement(q, np.array([b]), mount)
            return np.stack([r, p], axis=1)

        Hs.append(central(h, x, angle=1)[0])
        zh = h(x)[0]
        vs.append([rho - zh[0], wrap(phi - zh[1])])
    H, v = np.concatenate(Hs), np.concatenate(vs)
    Ni = np.linalg.inv(block_diag(*[N] * len(rows)))
    P1 = np.linalg.inv(np.linalg.inv(P) + H.T @ Ni @ H)
    return x + P1 @ H.T @ Ni @ v, P1, float(v @ (Ni - Ni @ H @ P1 @ H.T @ Ni) @ v)


def test_beacon_gate_admits_d2_8_and_rejects_d2_10():
    """run_beacon_ekf's gate with the pose known exactly (P = 0, so S = diag(σ_ρ², σ_φ²)):
    an observation (2σ_ρ, 2σ_φ) off the beacon's prediction has d² = 8 and matches, one
    (−2σ_ρ, √6 σ_φ) off has d² = 10 > χ²₂(0.99) = 9.21 and is rejected; the NIS of the
    update is 8. A beacon map given with a third column (radius) uses x, y only."""
    from loctool.pipeline.ekf import EkfConfig, beacon_measurement, run_beacon_ekf

    mount = (0.2, 0.1, -0.3)
    beacons = np.array([[4.0, 3.0, 0.05], [-30.0, 20.0, 0.05]])
    x0 = np.array([1.0, 0.5, 0.3])
    rho, phi, _ = beacon_measurement(x0, beacons[:1, :2], mount)
    s_r, s_b = 0.02, 0.01
    rng_obs = rho[0] + np.array([2 * s_r, -2 * s_r])
    brg_obs = phi[0] + np.array([2 * s_b, np.sqrt(6) * s_b])
    res = run_beacon_ekf(np.array([0]), np.zeros((1, 3)), np.zeros((1, 3, 3)), np.array([0, 0]),
                         rng_obs, brg_obs, beacons, mount, x0, np.zeros((3, 3)), EkfConfig(),
                         s_r, s_b)
    assert (res.matched[0], res.rejected[0], res.nis_dof[0]) == (1, 1, 2)
    assert res.nis[0] == pytest.approx(8.0, rel=1e-9)


def test_three_scans_through_run_beacon_ekf(progress_log):
    """run_beacon_ekf over three scans with a lever arm, detections out of scan order
    (scans 2, 0, 2), none in scan 1, odometry row 0 garbage: every pose, covariance and NIS
    is the chain of compose2 predictions and information-form updates, and the counters,
    types and progress are those of the scene."""
    from loctool.pipeline.ekf import EkfConfig, beacon_measurement, run_beacon_ekf
    from loctool.pipeline.geometry import compose2

    mount = (0.2, 0.1, -0.3)
    beacons = np.array([[4.0, 3.0], [-2.0, 5.0], [3.0, -4.0]])
    deltas = np.array([[3.0, -2.0, 1.0], [0.2, 0.05, 0.1], [0.15, -0.02, -0.05]])
    Q = np.array([[4e-4, 1e-5, 0.0], [1e-5, 1e-4, 2e-5], [0.0, 2e-5, 1e-4]])
    dcov = np.stack([np.eye(3), Q, Q])
    x0 = np.array([1.0, 0.5, 0.3])
    P0 = np.array([[0.010, 0.002, 0.001], [0.002, 0.008, -0.001], [0.001, -0.001, 0.004]])
    truth = [x0 + [0.03, -0.02, 0.01]]
    for d in deltas[1:]:
        truth.append(compose2(truth[-1], d + [0.01, -0.005, 0.004]))
    scan, which = np.array([2, 0, 2]), [1, 0, 2]
    z = [beacon_measurement(truth[k], beacons[[i]], mount) for k, i in zip(scan, which)]
    rng_obs, brg_obs = np.array([q[0][0] for q in z]), np.array([q[1][0] for q in z])
    s_r, s_b = 0.03, 0.01
    stamps = np.array([0, 100, 200]) * 1_000_000
    res = run_beacon_ekf(stamps, deltas, dcov, scan, rng_obs, brg_obs, beacons, mount, x0, P0,
                         EkfConfig(), s_r, s_b, progress_log)
    x, P = x0, P0
    N = np.diag([s_r ** 2, s_b ** 2])
    for k in range(3):
        if k:
            x, P = _predicted(x, P, deltas[k], Q)
        rows = [(rng_obs[q], brg_obs[q], beacons[which[q]]) for q in range(3) if scan[q] == k]
        nis = np.nan
        if rows:
            x, P, nis = _beacon_information_update(x, P, rows, mount, N)
        np.testing.assert_allclose(res.poses[k], x, atol=1e-7)
        np.testing.assert_allclose(res.covariances[k], P, rtol=1e-5, atol=1e-10)
        np.testing.assert_allclose(res.nis[k], nis, rtol=1e-5)
    assert res.matched.tolist() == res.observed.tolist() == [1, 0, 2]
    assert res.nis_dof.tolist() == [2, 0, 4] and res.rejected.tolist() == [0, 0, 0]
    assert res.lost.tolist() == [False] * 3
    for a in (res.matched, res.observed, res.rejected, res.nis_dof):
        assert a.dtype == np.int64
    assert res.lost.dtype == bool and res.nis.dtype == np.float64
    assert progress_log.bars == [{"label": "ekf", "total": 3, "done": 3,
                                  "counters": {"matched": 2}}]


def test_run_beacon_ekf_reports_lost_and_recovery():
    """run_beacon_ekf on scans every 0.5 s: a detection 2 m off the beacon's range in scans
    0–5 (rejected) is lost from 2.0 s on, detections on the beacon in scans 6–9 recover and
    keep the filter found (their matches count, 2 s and more after the last rejection)."""
    from loctool.pipeline.ekf import EkfConfig, beacon_measurement, run_beacon_ekf

    mount = (0.2, 0.1, -0.3)
    beacons = np.array([[4.0, 3.0]])
    x0 = np.array([1.0, 0.5, 0.3])
    rho, phi, _ = beacon_measurement(x0, beacons, mount)
    n = 10
    rng_obs = rho[0] + np.array([2.0] * 6 + [0.0] * 4)
    stamps = _T0 + np.arange(n) * (S_ // 2)
    res = run_beacon_ekf(stamps, np.zeros((n, 3)), np.zeros((n, 3, 3)), np.arange(n), rng_obs,
                         np.full(n, phi[0]), beacons, mount, x0, np.diag([1e-3, 1e-3, 1e-4]),
                         EkfConfig(), 0.02, 0.01)
    assert res.rejected.tolist() == [1] * 6 + [0] * 4
    assert res.lost.tolist() == [False] * 4 + [True] * 2 + [False] * 4


# --------------------------------------------------------------------------------------------
# beacons: detection in scans, triangulation runs, the global fix (pipeline/beacons.py)


def test_detect_finds_runs_of_bright_finite_beams():
    """beacons.detect on two hand-made scans of 8 beams: each run of consecutive beams
    brighter than the threshold (500 itself is not brighter; a NaN intensity is dark; a
    beam without range ends a run) is one beacon at the mean range plus the radius and the
    mean bearing (wrapped: 3.2 rad is 3.2 − 2π) — runs at the first and last beam too."""
    from loctool.pipeline.beacons import BeaconConfig, detect

    nan = np.nan
    ranges = np.array([[1, 2, 3, 4, 5, 6, 7, 8], [2, 2, 2, 3, nan, 5, 6, 7]], float)
    angles = np.array([-1 + 0.1 * np.arange(8), 2.9 + 0.1 * np.arange(8)])
    inten = np.array([[0, 600, 700, 500, 0, 0, 0, 900],
                      [800, 0, 0, 600, 600, 600, nan, 0]], float)
    det = detect(ranges, angles, inten, BeaconConfig(radius=0.05))
    assert det.scan.dtype == np.int64 and det.scan.tolist() == [0, 0, 1, 1, 1]
    np.testing.assert_allclose(det.range, [2.55, 8.05, 2.05, 3.05, 5.05], rtol=1e-12)
    np.testing.assert_allclose(det.bearing, [-0.85, -0.3, 2.9, 3.2 - 2 * np.pi, 3.4 - 2 * np.pi],
                               rtol=1e-12)


def _scan_stream(ranges, intensities, angle_min, increment):
    """A scan Stream of equal-length scans as the log readers lay it out (offsets)."""
    from loctool.pipeline.streams import Stream

    ranges, intensities = np.asarray(ranges, np.float32), np.asarray(intensities, np.float32)
    B, n = ranges.shape
    return Stream("scan", "/scan", "sensor_msgs/msg/LaserScan", "laser", "",
                  np.arange(B, dtype=np.int64) * 100_000_000,
                  {"offsets": np.arange(B + 1, dtype=np.int64) * n,
                   "ranges": ranges.reshape(-1), "intensities": intensities.reshape(-1),
                   "angle_min": np.asarray(angle_min, float),
                   "angle_increment": np.asarray(increment, float),
                   "range_min": np.zeros(B), "range_max": np.full(B, 30.0)})


def test_detections_in_selected_scans_and_the_bearing_noise_of_the_spacing(caplog):
    """beacons.detections on scans 2 and 0 of a three-scan stream: the detections index
    the selection (scan 2 → 0, scan 0 → 1) with bearings from each scan's angle_min and
    increment; the bearing noise is raised to increment/√12 = 0.1/√12 = 0.0289 rad when the
    configured one is smaller (and says so), kept when it is larger."""
    import logging

    from loctool.pipeline.beacons import BeaconConfig, detections
    from loctool.pipeline.errors import DataError, UsageError

    ranges = np.full((3, 6), 4.0)
    inten = np.zeros((3, 6))
    inten[0, 1:3] = 900          # scan 0: beams 1–2
    inten[2, 4] = 900            # scan 2: beam 4
    s = _scan_stream(ranges, inten, [-0.5, 0.0, 1.0], [0.1, 0.1, -0.1])
    with caplog.at_level(logging.INFO, logger="loctool"):
        det, cfg = detections(s, np.array([2, 0]), BeaconConfig(radius=0.1))
    assert det.scan.tolist() == [0, 1]
    np.testing.assert_allclose(det.range, [4.1, 4.1], rtol=1e-7)
    np.testing.assert_allclose(det.bearing, [1.0 - 0.4, -0.5 + 0.15], rtol=1e-12)
    assert cfg.sigma_bearing == pytest.approx(0.1 / np.sqrt(12), rel=1e-12)
    assert "bearing noise 0.0289 rad" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="loctool"):
        _, cfg = detections(s, np.array([0]), BeaconConfig(sigma_bearing=0.05))
    assert cfg.sigma_bearing == 0.05 and "bearing noise" not in caplog.text
    from loctool.pipeline.streams import Stream

    both = Stream("scan", "/scan", "", "laser", "", np.arange(2),
                  {"offsets": np.array([0, 6, 13]), "ranges": np.full(13, 4.0, np.float32),
                   "intensities": np.zeros(13, np.float32), "angle_min": np.zeros(2),
                   "angle_increment": np.full(2, 0.1)})
    with pytest.raises(UsageError, match="one beam count"):
        detections(both, np.array([0, 1]), BeaconConfig())
    assert detections(both, np.array([1]), BeaconConfig())[0].scan.size == 0
    dark = _scan_stream(ranges, np.full((3, 6), np.nan), [0, 0, 0], [0.1] * 3)
    with pytest.raises(DataError, match="no intensities"):
        detections(dark, np.array([0, 1]), BeaconConfig())


_BEACONS = np.array([[0.0, 0.0], [9.0, 1.0], [7.0, 7.0], [-1.0, 5.0]])
_BMOUNT = (0.2, 0.1, 0.3)


def _sightings(pose, ids, mount=_BMOUNT):
    """Range and bearing (sensor frame) of beacons ``ids`` from robot pose, by geometry."""
    from tests.oracles import wrap

    xs, ys, ths = _sensor(np.asarray(pose, float), mount)
    b = _BEACONS[list(ids)]
    return np.hypot(b[:, 0] - xs, b[:, 1] - ys), wrap(np.arctan2(b[:, 1] - ys, b[:, 0] - xs)
                                                      - ths)


def test_triangulate_run_fixes_rejects_jumps_and_predicts():
    """beacons.triangulate_run on four scans (0, 1, 5, 6 s) with a lever arm: scan 0 sees
    beacons 0–2 (and beacon 1 a second time 0.05 rad off: the closer detection is kept) and
    is fixed at the truth with ToTal's covariance of those bearings; scan 1's odometry is
    0.4 m off, so its exact fix jumps 0.4 m > max_jump 0.3 within 5 s of the last fix and
    is rejected (the prediction kept); scan 2, exactly 5 s after the last fix, takes the same
    kind of jump; scan 3 sees two beacons only: the odometry prediction. With max_jump 0.5
    scan 1 is fixed too."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, triangulate_run
    from loctool.pipeline.errors import DataError
    from loctool.pipeline.geometry import compose2
    from loctool.pipeline.triangulation import total_with_covariance

    truth = [np.array([3.0, 2.0, 0.4])]
    true_d = np.array([[0, 0, 0], [0.5, 0.1, 0.2], [0.4, -0.1, 0.1], [0.3, 0.0, 0.0]])
    for d in true_d[1:]:
        truth.append(compose2(truth[-1], d))
    odo = true_d + [[0, 0, 0], [0.4, 0, 0], [0, 0, 0], [0, 0, 0]]
    seen = [[0, 1, 2, 1], [0, 1, 3], [1, 2, 3], [0, 2]]
    scan, rng, brg = [], [], []
    for k, ids in enumerate(seen):
        r, b = _sightings(truth[k], ids)
        if k == 0:
            b[3] += 0.05
        scan += [k] * len(ids)
        rng += list(r)
        brg += list(b)
    det = Detections(np.array(scan), np.array(rng), np.array(brg))
    stamps = np.array([0, 1, 5, 6]) * S_
    x0 = truth[0] + [0.05, -0.05, 0.02]
    cfg = BeaconConfig(max_jump=0.3)
    poses, covs, fixed = triangulate_run(stamps, odo, det, _BEACONS, _BMOUNT, x0, cfg)
    assert fixed.tolist() == [True, False, True, False]
    pred1 = compose2(truth[0], odo[1])
    want = [truth[0], pred1, truth[2], compose2(truth[2], odo[3])]
    for k in range(4):
        np.testing.assert_allclose(poses[k], want[k], atol=1e-9)
    r0, b0 = _sightings(truth[0], [0, 1, 2])
    _, P0 = total_with_covariance(_BEACONS[[0, 1, 2]], b0 + _BMOUNT[2], cfg.sigma_bearing)
    np.testing.assert_allclose(covs[0], P0, rtol=1e-9)
    r2, b2 = _sightings(truth[2], [1, 2, 3])
    _, P2 = total_with_covariance(_BEACONS[[1, 2, 3]], b2 + _BMOUNT[2], cfg.sigma_bearing)
    np.testing.assert_allclose(covs[2], P2, rtol=1e-9)
    assert np.isnan(covs[[1, 3]]).all()
    assert np.hypot(*(pred1[:2] - truth[1][:2])) == pytest.approx(0.4, rel=1e-9)
    poses, _, fixed = triangulate_run(stamps, odo, det, _BEACONS, _BMOUNT, x0, BeaconConfig())
    assert fixed.tolist() == [True, True, True, False]
    np.testing.assert_allclose(poses[1], truth[1], atol=1e-9)
    with pytest.raises(DataError, match="three beacons"):
        triangulate_run(stamps, odo, det, _BEACONS[:2], _BMOUNT, x0, cfg)


def _widest_trio(brg):
    """The three bearings (indices) whose smallest angular gap is largest, by enumeration."""
    import itertools

    def smallest_gap(t):
        a = np.sort(np.mod(brg[list(t)], 2 * np.pi))
        return min(a[1] - a[0], a[2] - a[1], 2 * np.pi - (a[2] - a[0]))

    return list(max(itertools.combinations(range(len(brg)), 3), key=smallest_gap))


def test_global_fix_finds_the_pose_without_a_prior():
    """beacons.global_fix from the four beacons seen (in a shuffled order) from a known
    pose, with a lever arm: the robot pose exactly, and ToTal's covariance of the three
    best-spread detections (found by enumerating the triples); None with fewer than three
    detections or beacons, with ranges 1 m off, or with a fourth detection pointing at no
    beacon."""
    from loctool.pipeline.beacons import BeaconConfig, global_fix
    from loctool.pipeline.triangulation import total_with_covariance

    pose = np.array([3.0, 2.0, 0.4])
    ids = [2, 0, 3, 1]
    rng, brg = _sightings(pose, ids)
    cfg = BeaconConfig()
    got = global_fix(rng, brg, _BEACONS, _BMOUNT, cfg)
    assert got is not None
    np.testing.assert_allclose(got[0], pose, atol=1e-9)
    t = _widest_trio(brg)
    _, P = total_with_covariance(_BEACONS[[ids[q] for q in t]], brg[t] + _BMOUNT[2],
                                 cfg.sigma_bearing)
    np.testing.assert_allclose(got[1], P, rtol=1e-9)
    assert global_fix(rng[:2], brg[:2], _BEACONS, _BMOUNT, cfg) is None
    assert global_fix(rng[:3], brg[:3], _BEACONS[:2], _BMOUNT, cfg) is None
    assert global_fix(rng + 1.0, brg, _BEACONS, _BMOUNT, cfg) is None
    stray = np.append(brg[:3], brg[t[0]] + 1.0)     # no beacon 1 rad beside another
    assert global_fix(np.append(rng[:3], 3.0), stray, _BEACONS, _BMOUNT, cfg) is None


def test_first_fix_is_the_first_scan_with_a_consistent_triple(caplog):
    """beacons.first_fix over detections in scans 0 (two beacons), 3 (three, ranges 1 m
    off) and 5 (four, exact; beacons given with a radius column): scan 5 and the pose seen
    from it; with max_scans = 2 no scan has a fix: a DataError asking for a pose."""
    import logging

    from loctool.pipeline.beacons import BeaconConfig, Detections, first_fix
    from loctool.pipeline.errors import DataError

    pose = np.array([3.0, 2.0, 0.4])
    r, b = _sightings(pose, [0, 1, 2, 3])
    scan = np.array([0, 0, 3, 3, 3, 5, 5, 5, 5])
    rng = np.concatenate([r[:2], r[:3] + 1.0, r])
    brg = np.concatenate([b[:2], b[:3], b])
    beacons = np.column_stack([_BEACONS, np.full(4, 0.05)])
    with caplog.at_level(logging.INFO, logger="loctool"):
        k, got, P = first_fix(Detections(scan, rng, brg), beacons, _BMOUNT, BeaconConfig())
    assert k == 5 and "ToTal fix at scan 5" in caplog.text
    np.testing.assert_allclose(got, pose, atol=1e-9)
    assert P.shape == (3, 3) and np.all(np.linalg.eigvalsh(P) > 0)
    with pytest.raises(DataError, match="--initial-pose"):
        first_fix(Detections(scan, rng, brg), beacons, _BMOUNT, BeaconConfig(), max_scans=2)
