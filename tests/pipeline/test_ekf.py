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
