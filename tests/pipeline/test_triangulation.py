"""ToTal three-beacon triangulation: exact without noise, its covariance that of the fixes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loctool.pipeline.errors import DataError
from loctool.pipeline.triangulation import total, total_with_covariance
from tests.oracles import wrap

BEACONS = np.array([[0.0, 0.0], [10.0, 0.5], [4.0, 8.0]])


def _bearings(pose):
    """Bearings of BEACONS in the robot frame, by plain geometry (counter-clockwise from the
    robot's heading)."""
    x, y, th = pose
    return wrap(np.arctan2(BEACONS[:, 1] - y, BEACONS[:, 0] - x) - th)


def test_bearings_convention_by_hand():
    """A robot at the origin facing +y sees a beacon on +x at -90° and one on +y at 0°."""
    b = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 1e-9]])
    fix = total(b, np.array([-np.pi / 2, 0.0, np.pi / 2]))
    np.testing.assert_allclose(fix, [0.0, 0.0, np.pi / 2], atol=1e-7)


@settings(max_examples=200, deadline=None)
@given(st.floats(1.0, 9.0), st.floats(1.0, 6.0), st.floats(-3.1, 3.1))
def test_exact_on_noise_free_bearings(x, y, th):
    pose = np.array([x, y, th])
    # skip poses too close to the circle through the beacons (no unique fix there)
    c = np.linalg.solve(2 * (BEACONS[1:] - BEACONS[0]),
                        (BEACONS[1:] ** 2).sum(1) - (BEACONS[0] ** 2).sum())
    if abs(np.hypot(x - c[0], y - c[1]) - np.hypot(*(BEACONS[0] - c))) < 0.3:
        return
    got = total(BEACONS, _bearings(pose))
    np.testing.assert_allclose(got[:2], pose[:2], atol=1e-9)
    assert abs(wrap(got[2] - th)) < 1e-9


def _corr(M):
    d = np.sqrt(np.diag(M))
    return M / np.outer(d, d)


@pytest.mark.parametrize("sigma", [0.001, 0.005, 0.02])
def test_covariance_is_that_of_monte_carlo_fixes(sigma):
    """Bearings with Gaussian noise σ: the fixes' sample covariance (2000 draws) is the
    covariance ToTal reports, element by element (diagonal within 15 %, correlations within
    0.05), and the fixes are unbiased; the reported P scales as σ²."""
    pose = np.array([4.0, 3.0, 0.4])
    rng = np.random.default_rng(round(sigma * 1e4))
    b = _bearings(pose)
    fixes = np.array([total(BEACONS, b + sigma * rng.standard_normal(3)) for _ in range(2000)])
    d = fixes - pose
    d[:, 2] = wrap(d[:, 2])
    C = np.cov(d.T)
    _, P = total_with_covariance(BEACONS, b, sigma)
    np.testing.assert_allclose(np.diag(C), np.diag(P), rtol=0.15)
    np.testing.assert_allclose(_corr(C), _corr(P), atol=0.05)
    # the mean within 4 standard errors of the truth
    assert np.all(np.abs(d.mean(axis=0)) < 4 * np.sqrt(np.diag(P) / len(d)))
    _, P1 = total_with_covariance(BEACONS, b, 1.0)
    np.testing.assert_allclose(P, P1 * sigma ** 2, rtol=1e-6)


def test_on_the_beacon_circle_there_is_no_fix():
    c = np.linalg.solve(2 * (BEACONS[1:] - BEACONS[0]),
                        (BEACONS[1:] ** 2).sum(1) - (BEACONS[0] ** 2).sum())
    R = np.hypot(*(BEACONS[0] - c))
    pose = np.array([c[0] + R * np.cos(2.0), c[1] + R * np.sin(2.0), 0.0])
    with pytest.raises(DataError, match="circle through the three beacons"):
        total(BEACONS, _bearings(pose))


def test_triangulation_command_on_the_office(loctool, tmp_path, office720):
    """Beacons detected by their intensities give ToTal fixes at the truth within 3σ of
    their own covariance (χ²₃ at 99.73 %) for at least 95 % of the fixes; the reported ATE
    and NEES are those computed here from the run folder's files and the log's ground truth
    (read by the mcap packages, paired by evo)."""
    import json

    from evo.core.sync import matching_time_indices
    from scipy.spatial.transform import Rotation
    from scipy.stats import chi2

    from tests.pipeline.test_evaluate import _log_poses

    sim = office720
    out = tmp_path / "tri"
    r = loctool("localize", sim / "run_000/log.mcap", "--method", "triangulation", "--map",
                sim / "world.yaml", "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    est = np.loadtxt(out / "trajectory.tum")
    cov = np.load(out / "covariances.npy")
    ref_t, ref = _log_poses(sim / "run_000/log.mcap", "/ground_truth")
    i, j = (np.asarray(k) for k in matching_time_indices(est[:, 0], ref_t, max_diff=0.05))
    assert len(i) == len(est) == m["scans"]
    yaw_e = Rotation.from_quat(est[i, 4:8]).as_euler("ZYX")[:, 0]
    yaw_r = Rotation.from_quat(ref[j, 3:7]).as_euler("ZYX")[:, 0]
    e = np.column_stack([est[i, 1] - ref[j, 0], est[i, 2] - ref[j, 1], wrap(yaw_e - yaw_r)])
    fixed = np.isfinite(cov[i]).all(axis=(1, 2))
    assert fixed.sum() == m["fixes"] > 100
    ef, P = e[fixed], cov[i][fixed]
    v = np.einsum("ni,nij,nj->n", ef, np.linalg.inv(P), ef)
    assert np.mean(v <= chi2.ppf(0.9973, 3)) >= 0.95
    assert m["nees_mean"] == pytest.approx(v.mean(), rel=1e-6)
    assert m["ate_rmse_fixes_m"] == pytest.approx(np.sqrt(np.mean(ef[:, 0] ** 2
                                                                  + ef[:, 1] ** 2)), rel=1e-6)
    assert m["ate_rmse_m"] == pytest.approx(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2)),
                                            rel=1e-6)
    r = loctool("localize", sim / "run_000/log.mcap", "--method", "triangulation", "--map",
                tmp_path / "nope.yaml", "-o", tmp_path / "x")
    assert r.code == 2


def _bearings_of(beacons, pose):
    x, y, th = pose
    return wrap(np.arctan2(beacons[:, 1] - y, beacons[:, 0] - x) - th)


@pytest.mark.parametrize("beacons, pose", [
    # the robot on the segment between beacons 1 and 2: φ2 − φ1 = π, cot at its limit
    (np.array([[-2.0, 0.0], [3.0, 0.0], [0.5, 4.0]]), (0.0, 0.0, 0.3)),
    # beacons 2 and 3 in one direction from the robot: φ3 − φ2 = 0
    (np.array([[-1.0, 3.0], [2.0, 1.0], [4.0, 2.0]]), (0.0, 0.0, -0.4)),
    # beacons 1 and 3 in one direction, beacon 2 square to it: T12 + T23 = 0 exactly
    (np.array([[0.0, -1.0], [1.0, 0.0], [0.0, -2.0]]), (0.0, 0.0, 0.0)),
])
def test_limit_cases_of_the_paper(beacons, pose):
    """ToTal's limit cases (Pierlot & Van Droogenbroeck, §IV-C): a bearing difference of 0
    or π makes a cot infinite; the algorithm replaces it by a large value and still gives
    the pose."""
    fix = total(beacons, _bearings_of(beacons, pose))
    np.testing.assert_allclose(fix[:2], pose[:2], atol=1e-6)
    assert abs(wrap(fix[2] - pose[2])) < 1e-6


def test_cot_limit_keeps_the_sign_of_the_cotangent():
    from loctool.pipeline.triangulation import _COT_LIMIT, _cot

    lim = pytest.approx(_COT_LIMIT, rel=1e-12)
    assert _cot(np.pi / 4) == pytest.approx(1.0)
    assert _cot(0.0) == lim and _cot(1e-12) == lim
    assert -_cot(-1e-12) == lim
    assert -_cot(np.pi) == lim                    # sin(π) is 1.2e-16 > 0, cos(π) = −1
    assert _cot(np.pi + 1e-12) == lim             # sin < 0, cos < 0
    assert _cot(1.5e-8) == pytest.approx(1 / 1.5e-8, rel=1e-6)   # just above the limit


def test_a_small_beacon_layout_is_no_degenerate_case():
    """Beacons 20 cm apart (a docking station): the determinant D is small, not zero."""
    b = BEACONS * 0.02
    pose = (0.08, 0.05, 1.0)
    fix = total(b, _bearings_of(b, pose))
    np.testing.assert_allclose(fix, pose, atol=1e-9)


def test_single_precision_beacons_give_the_double_precision_fix():
    pose = (3.3, 2.7, 0.6)
    b32 = BEACONS.astype(np.float32) + np.float32(0.1)
    bearings = _bearings_of(b32.astype(np.float64), pose)
    np.testing.assert_array_equal(total(b32, bearings), total(b32.astype(np.float64), bearings))
