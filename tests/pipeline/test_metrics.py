"""pipeline.metrics against independent yardsticks: evo's time association and Umeyama
alignment, numpy.linalg.inv for the NEES, scipy's χ² quantiles, and hand-made cases whose
values sit exactly on (or one ulp beyond) the bounds the module compares against."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from evo.core.geometry import umeyama_alignment
from evo.core.sync import matching_time_indices
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from loctool.pipeline import metrics as m

SETTINGS = settings(deadline=None, derandomize=True, database=None, max_examples=150)


def _i64(*v) -> np.ndarray:
    return np.array(v, dtype=np.int64)


def _assoc(est, ref, max_diff, offset_ns=0):
    i_e, i_r = m.associate(np.asarray(est, np.int64), np.asarray(ref, np.int64), max_diff,
                           offset_ns)
    assert i_e.dtype == np.int64 and i_r.dtype == np.int64
    return i_e.tolist(), i_r.tolist()


def _evo_unique(est, ref, max_diff, offset):
    """evo's nearest matches (est + offset against ref), then one estimate per reference
    stamp: the nearest, the lowest estimate index on a tie."""
    if not est or not ref:                       # evo indexes stamps_2[0] unguarded
        return [], []
    i1, i2 = matching_time_indices(np.array(est, np.int64), np.array(ref, np.int64),
                                   max_diff=max_diff, offset_2=-offset)
    best: dict[int, tuple[int, int]] = {}
    for a, b in zip(i1, i2):
        d = abs(ref[b] - (est[a] + offset))
        if b not in best or d < best[b][0]:
            best[b] = (d, a)
    pairs = sorted((a, b) for b, (_, a) in best.items())
    return [a for a, _ in pairs], [b for _, b in pairs]


# --- associate -------------------------------------------------------------------------

@SETTINGS
@given(ref=st.sets(st.integers(0, 3000), max_size=40),
       est=st.lists(st.integers(-200, 3200), max_size=40),
       max_diff=st.integers(0, 400), offset=st.integers(-300, 300))
def test_associate_matches_evo(ref, est, max_diff, offset):
    ref = sorted(ref)
    assert _assoc(est, ref, max_diff, offset) == _evo_unique(est, ref, max_diff, offset)


def test_associate_evo_on_random_nanosecond_stamps():
    rng = np.random.default_rng(3)
    ref = np.unique(rng.integers(10**18, 10**18 + 10**10, 500))
    est = np.sort(rng.integers(10**18, 10**18 + 10**10, 400))
    got = _assoc(est, ref, 10_000_000, 0)
    assert len(got[0]) > 100
    assert got == _evo_unique(est.tolist(), ref.tolist(), 10_000_000, 0)


def test_associate_tie_takes_the_earlier_reference():
    assert _assoc([5], [0, 10], 5) == ([0], [0])
    assert _assoc([150], [100, 200, 300], 50) == ([0], [0])


def test_associate_max_diff_is_inclusive():
    assert _assoc([90, 89, 111, 110], [100], 10) == ([0], [0])
    assert _assoc([89, 111, 110], [100], 10) == ([2], [0])
    assert _assoc([89, 111], [100], 10) == ([], [])
    assert _assoc([100], [100], 0) == ([0], [0])


def test_associate_offset_shifts_the_estimates():
    assert _assoc([0, 50, 500], [1000, 1050], 5, offset_ns=1000) == ([0, 1], [0, 1])
    assert _assoc([0, 50], [1000, 1050], 5) == ([], [])
    assert _assoc([2000, 2049], [1000, 1050], 1, offset_ns=-1000) == ([0, 1], [0, 1])


def test_associate_one_reference_claimed_twice_nearest_wins():
    assert _assoc([90, 97, 104], [100], 20) == ([1], [0])
    # the losers do not fall back to another reference stamp
    assert _assoc([96, 99, 140], [100, 200], 50) == ([1], [0])
    # an exact tie between two claimants: the first estimate wins
    assert _assoc([95, 105], [100], 5) == ([0], [0])
    assert _assoc([98, 105, 102], [100], 5) == ([0], [0])
    assert _assoc([105, 98, 102, 210, 199], [100, 200], 50) == ([1, 4], [0, 1])


def test_associate_clips_at_both_ends():
    assert _assoc([0, 1000, 295], [100, 200, 300], 10**6) == ([0, 2], [0, 2])
    assert _assoc([1000], [100, 200, 300], 10**6) == ([0], [2])
    assert _assoc([-5, 5], [0], 5) == ([0], [0])
    assert _assoc([7], [0], 10) == ([0], [0])


def test_associate_duplicate_reference_stamps():
    # an estimate on a doubled reference stamp takes the first of the two (evo: the last)
    assert _assoc([100], [100, 100, 200], 10) == ([0], [0])
    assert _assoc([50, 100], [50, 100, 100], 0) == ([0, 1], [0, 1])


def test_associate_empty_inputs():
    for est, ref in (([], [1, 2]), ([1, 2], []), ([], [])):
        i_e, i_r = m.associate(np.array(est, np.int64), np.array(ref, np.int64), 10)
        assert i_e.shape == (0,) and i_r.shape == (0,)
        assert i_e.dtype == np.int64 and i_r.dtype == np.int64


def test_associate_accepts_lists_and_int_offsets():
    i_e, i_r = m.associate([10, 20], [11, 30], 1)
    assert i_e.tolist() == [0] and i_r.tolist() == [0]


# --- Alignment, umeyama ------------------------------------------------------------------

def _rot(d: int, rng) -> np.ndarray:
    if d == 2:
        a = rng.uniform(-np.pi, np.pi)
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()


def test_alignment_apply_matches_pointwise_similarity():
    rng = np.random.default_rng(0)
    for d in (2, 3):
        R, t, s = _rot(d, rng), rng.normal(size=d), 1.7
        p = rng.normal(size=(6, d))
        want = np.array([s * (R @ x) + t for x in p])
        np.testing.assert_allclose(m.Alignment(R, t, s).apply(p), want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.Alignment(R, t).apply(p), [R @ x + t for x in p],
                                   rtol=0, atol=1e-12)
    assert m.Alignment(np.eye(2), np.zeros(2)).scale == 1.0


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("with_scale", [False, True])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_umeyama_matches_evo(d, with_scale, seed):
    rng = np.random.default_rng(seed)
    est = rng.normal(size=(25, d)) * rng.uniform(0.5, 3.0, d)
    ref = 2.3 * est @ _rot(d, rng).T + rng.normal(size=d) * 5 + rng.normal(size=(25, d)) * 0.3
    a = m.umeyama(est, ref, with_scale=with_scale)
    r, t, c = umeyama_alignment(est.T, ref.T, with_scale)
    np.testing.assert_allclose(a.rotation, r, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.translation, t, rtol=0, atol=1e-10)
    assert a.scale == pytest.approx(c, rel=1e-12)
    assert isinstance(a.scale, float)
    if not with_scale:
        assert a.scale == 1.0
    assert np.linalg.det(a.rotation) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(a.apply(est), (c * r @ est.T).T + t, rtol=0, atol=1e-9)


def test_umeyama_default_is_without_scale():
    rng = np.random.default_rng(7)
    est = rng.normal(size=(10, 3))
    a = m.umeyama(est, 3.0 * est + 1.0)
    assert a.scale == 1.0
    r, t, _ = umeyama_alignment(est.T, (3.0 * est + 1.0).T)
    np.testing.assert_allclose(a.rotation, r, atol=1e-10)
    np.testing.assert_allclose(a.translation, t, atol=1e-10)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_an_exact_similarity(d, with_scale):
    rng = np.random.default_rng(11 + d)
    R, t, s = _rot(d, rng), rng.normal(size=d), (0.4 if with_scale else 1.0)
    est = rng.normal(size=(12, d))
    a = m.umeyama(est, s * est @ R.T + t, with_scale)
    np.testing.assert_allclose(a.rotation, R, atol=1e-12)
    np.testing.assert_allclose(a.translation, t, atol=1e-12)
    assert a.scale == pytest.approx(s, rel=1e-12)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_reflection_still_gives_a_rotation(d, with_scale):
    rng = np.random.default_rng(20 + d)
    est = rng.normal(size=(30, d)) * np.arange(1, d + 1)
    mirror = np.diag([1.0] * (d - 1) + [-1.0])
    ref = est @ (mirror @ _rot(d, rng)).T + rng.normal(size=(30, d)) * 0.05
    e0, r0 = est - est.mean(0), ref - ref.mean(0)
    assert np.linalg.det(r0.T @ e0) < 0          # det(U) det(V) < 0: the case is exercised
    a = m.umeyama(est, ref, with_scale)
    assert np.linalg.det(a.rotation) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(a.rotation @ a.rotation.T, np.eye(d), atol=1e-12)
    r, t, c = umeyama_alignment(est.T, ref.T, with_scale)
    np.testing.assert_allclose(a.rotation, r, atol=1e-10)
    np.testing.assert_allclose(a.translation, t, atol=1e-10)
    assert a.scale == pytest.approx(c, rel=1e-12)
    if with_scale:
        assert a.scale < 1.0                     # the reflected singular value is subtracted


# --- rmse, nees ----------------------------------------------------------------------------

def test_rmse_hand_values():
    assert m.rmse(np.array([[3.0, 4.0], [1.0, 0.0], [0.0, 2.0]])) == pytest.approx(
        math.sqrt(10.0), rel=1e-15)
    assert m.rmse(np.array([[3.0, 4.0]])) == 5.0
    assert m.rmse(np.array([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]])) == pytest.approx(
        math.sqrt(4.5), rel=1e-15)
    assert m.rmse([[-6.0, 8.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]) == 5.0
    assert isinstance(m.rmse(np.array([[1.0, 0.0]])), float)


def test_rmse_empty_is_nan():
    assert math.isnan(m.rmse(np.zeros((0, 2))))
    assert math.isnan(m.rmse([]))


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_nees_against_inverse(n):
    rng = np.random.default_rng(n)
    A = rng.normal(size=(40, n, n))
    P = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(n)
    e = rng.normal(size=(40, n)) * 3
    want = [float(x @ np.linalg.inv(p) @ x) for x, p in zip(e, P)]
    got = m.nees(e, P)
    assert got.shape == (40,)
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_nees_hand_values():
    P = np.array([[[4.0, 0.0], [0.0, 0.25]], [[2.0, 0.0], [0.0, 2.0]]])
    np.testing.assert_allclose(m.nees(np.array([[2.0, 1.0], [1.0, -3.0]]), P), [5.0, 5.0])


# --- chi2_interval, consistency ------------------------------------------------------------

@pytest.mark.parametrize("dim", [1, 2, 3, 6])
@pytest.mark.parametrize("runs", [1, 2, 5, 50])
@pytest.mark.parametrize("level", [0.5, 0.9, 0.95, 0.99])
def test_chi2_interval_against_scipy(dim, runs, level):
    lo, hi = m.chi2_interval(dim, runs, level)
    assert isinstance(lo, float) and isinstance(hi, float)
    tail = (1 - level) / 2
    assert lo == pytest.approx(chi2.ppf(tail, dim * runs) / runs, rel=1e-12)
    assert hi == pytest.approx(chi2.ppf(1 - tail, dim * runs) / runs, rel=1e-12)
    # and the defining property, through the CDF rather than the quantile function
    assert chi2.cdf(lo * runs, dim * runs) == pytest.approx(tail, rel=1e-9)
    assert chi2.sf(hi * runs, dim * runs) == pytest.approx(tail, rel=1e-9)


def test_chi2_interval_defaults_and_known_values():
    assert m.chi2_interval(3) == m.chi2_interval(3, 1, 0.95)
    lo, hi = m.chi2_interval(2)
    # χ²(2) is exponential with mean 2: ppf(p) = -2 ln(1 - p)
    assert lo == pytest.approx(-2 * math.log(0.975), rel=1e-12)
    assert hi == pytest.approx(-2 * math.log(0.025), rel=1e-12)
    assert m.chi2_interval(1) == pytest.approx((0.000982069, 5.023886), rel=1e-6)


def _bounds(dim, runs, level=0.95):
    tail = (1 - level) / 2
    return chi2.ppf(tail, dim * runs) / runs, chi2.ppf(1 - tail, dim * runs) / runs


def test_consistency_two_runs_on_the_bounds():
    lo, hi = _bounds(2, 2)
    below, above = np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf)
    cols = [(lo, lo), (below, below), (hi, hi), (above, above),
            (1.0, 3.0),        # averaged 2.0: inside
            (0.1, 5.0),        # run 0 alone would be below, the average is inside
            (0.3, 0.1),        # run 0 alone inside, the average 0.2 below
            (6.0, 6.0)]        # inside χ²(2)'s single-run interval, above the two-run one
    v = np.array(cols).T
    out = m.consistency(v, 2)
    assert set(out) == {"nees_mean", "nees_share_inside", "nees_bound_low",
                        "nees_bound_high", "runs"}
    assert out["nees_bound_low"] == lo and out["nees_bound_high"] == hi
    assert out["runs"] == 2 and isinstance(out["runs"], int)
    assert out["nees_share_inside"] == 4 / 8
    avgs = [(a + b) / 2 for a, b in cols]
    assert out["nees_mean"] == pytest.approx(math.fsum(avgs) / len(avgs), rel=1e-14)
    assert out == m.consistency(v, 2, 0.95)


def test_consistency_single_run_and_other_level():
    lo, hi = _bounds(3, 1, 0.9)
    v = np.array([lo, np.nextafter(lo, 0.0), hi, np.nextafter(hi, np.inf), 1.0])
    out = m.consistency(v, 3, level=0.9)
    assert out == {"nees_mean": pytest.approx(float(np.sum(v)) / 5, rel=1e-14),
                   "nees_share_inside": 3 / 5, "nees_bound_low": lo,
                   "nees_bound_high": hi, "runs": 1}
    assert m.consistency(v[None, :], 3, level=0.9) == out


def test_consistency_four_runs_averaged():
    lo, hi = _bounds(1, 4)
    v = np.array([[lo, 0.0, 2.0, 0.0],
                  [lo, 0.0, 2.0, 0.0],
                  [lo, 4.0, 2.0, 0.0],
                  [lo, 0.0, 2.0, 0.4]])
    out = m.consistency(v, 1)
    assert out["runs"] == 4 and out["nees_bound_low"] == lo and out["nees_bound_high"] == hi
    # averages lo, 1.0, 2.0, 0.1; hi ≈ 2.79, lo ≈ 0.12
    assert out["nees_share_inside"] == 0.75
    assert out["nees_mean"] == pytest.approx((lo + 1.0 + 2.0 + 0.1) / 4, rel=1e-14)


# --- planar_errors, pose_errors -------------------------------------------------------------

def test_planar_errors_default_window_and_heading_wrap():
    base = 7_000_000_000
    est_ns = base + _i64(0, 200_000_000, 400_000_000, 600_000_000)
    ref_ns = base + _i64(50_000_000, 250_000_001, 390_000_000, 600_000_000)
    est = np.array([[1.0, 2.0, 3.1], [0.0, 0.0, 0.0], [5.0, -1.0, -3.0], [0.5, 0.25, 0.5]])
    ref_xy = np.array([[0.5, 2.5], [9.0, 9.0], [4.0, 1.0], [0.0, 0.0]])
    ref_yaw = np.array([-3.1, 0.0, 3.0, 0.2])
    i_e, d = m.planar_errors(est_ns, est, ref_ns, ref_xy, ref_yaw)
    assert i_e.tolist() == [0, 2, 3]
    want = np.array([[0.5, -0.5, 6.2 - 2 * math.pi],
                     [1.0, -2.0, 2 * math.pi - 6.0],
                     [0.5, 0.25, 0.3]])
    np.testing.assert_allclose(d, want, rtol=0, atol=1e-12)
    # a wider window takes the second estimate too
    i_e, d = m.planar_errors(est_ns, est, ref_ns, ref_xy, ref_yaw, max_diff_ns=50_000_001)
    assert i_e.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(d[1], [-9.0, -9.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(est[0], [1.0, 2.0, 3.1])     # the input is left alone


def test_pose_errors_wrap():
    poses = np.array([[1.0, 2.0, 3.1], [0.0, -1.0, -3.0], [2.0, 2.0, 0.5], [0.0, 0.0, 10.0]])
    truth = np.array([[0.0, 0.5, -3.1], [1.0, 1.0, 3.0], [2.5, 1.0, 0.2], [0.0, 0.0, 0.0]])
    want = np.array([[1.0, 1.5, 6.2 - 2 * math.pi], [-1.0, -2.0, 2 * math.pi - 6.0],
                     [-0.5, 1.0, 0.3], [0.0, 0.0, 10.0 - 4 * math.pi]])
    np.testing.assert_allclose(m.pose_errors(poses, truth), want, rtol=0, atol=1e-12)


# --- localization_metrics, nis_share_inside --------------------------------------------------

def _scaled_cov(e, target):
    """A covariance that gives the error e the NEES target (isotropic)."""
    return np.eye(3) * float(e @ e) / target


def test_localization_metrics_skips_unknown_covariances():
    rng = np.random.default_rng(5)
    err = np.array([[0.3, -0.1, 0.2], [0.1, 0.4, -0.3], [-0.2, 0.2, 0.1], [0.5, 0.0, 0.05],
                    [0.0, -0.3, 0.4], [0.2, 0.2, -0.2], [0.1, 0.1, 0.1], [-0.4, 0.3, 0.0]])
    cov = np.empty((8, 3, 3))
    targets = {0: 0.1, 1: 0.3, 2: 9.0, 3: 10.0, 4: 2.0}   # lo ≈ 0.216, hi ≈ 9.35
    for k, tgt in targets.items():
        cov[k] = _scaled_cov(err[k], tgt)
    A = rng.normal(size=(3, 3))
    cov[5] = A @ A.T + 0.01 * np.eye(3)
    cov[6] = np.full((3, 3), np.nan)
    cov[7] = np.eye(3) * 1e-6
    cov[7, 1, 2] = np.inf
    out = m.localization_metrics(err, cov)
    assert set(out) == {"ate_rmse_m", "matched_poses", "nees_mean", "nees_share_inside_95"}
    assert out["matched_poses"] == 8 and isinstance(out["matched_poses"], int)
    ate = math.sqrt(sum(x * x + y * y for x, y, _ in err) / 8)
    assert out["ate_rmse_m"] == pytest.approx(ate, rel=1e-14)
    v = [float(err[k] @ np.linalg.inv(cov[k]) @ err[k]) for k in range(6)]
    np.testing.assert_allclose(v[:5], list(targets.values()), rtol=1e-12)
    lo, hi = _bounds(3, 1)
    assert out["nees_mean"] == pytest.approx(sum(v) / 6, rel=1e-12)
    assert out["nees_share_inside_95"] == sum(lo <= x <= hi for x in v) / 6


def test_localization_metrics_without_any_covariance():
    err = np.array([[3.0, 4.0, 1.0], [0.0, 0.0, 2.0]])
    out = m.localization_metrics(err, np.full((2, 3, 3), np.nan))
    assert out == {"ate_rmse_m": pytest.approx(math.sqrt(12.5)), "matched_poses": 2}


def test_nis_share_inside_mixed_dof():
    nis = np.array([1.0, 3.0, 8.0, 9.0, 1.0, 0.03, 6.0])
    dof = _i64(0, 1, 2, 3, 0, 2, 2)
    # dof 1: [0.00098, 5.02]; dof 2: [0.0506, 7.38]; dof 3: [0.216, 9.35]
    inside = [lo <= x <= hi for x, (lo, hi) in
              ((3.0, _bounds(1, 1)), (8.0, _bounds(2, 1)), (9.0, _bounds(3, 1)),
               (0.03, _bounds(2, 1)), (6.0, _bounds(2, 1)))]
    assert inside == [True, False, True, False, True]
    assert m.nis_share_inside(nis, dof) == 3 / 5
    assert m.nis_share_inside(nis, dof, 0.95) == 3 / 5
    # at level 0.5: dof 1 [0.102, 1.32], dof 2 [0.575, 2.77], dof 3 [1.21, 4.11]
    assert m.nis_share_inside(nis, dof, level=0.5) == 0.0
    nis2 = np.array([1.0, 0.5, 2.0, 3.0, 7.0])
    assert m.nis_share_inside(nis2, _i64(1, 2, 2, 3, 0), level=0.5) == 3 / 4


def test_nis_share_inside_bounds_are_inclusive():
    (lo2, hi2), (lo1, _) = _bounds(2, 1), _bounds(1, 1)
    nis = np.array([lo2, hi2, np.nextafter(lo2, 0), np.nextafter(hi2, np.inf), lo1])
    assert m.nis_share_inside(nis, _i64(2, 2, 2, 2, 1)) == 3 / 5


def test_nis_share_inside_none_without_updates():
    assert m.nis_share_inside(np.array([1.0, 2.0]), _i64(0, 0)) is None
    assert m.nis_share_inside(np.zeros(0), np.zeros(0, np.int64)) is None


# --- filter_metrics --------------------------------------------------------------------------

S = 300
STEP_NS = 101_000_000                # 100 scans span 9.999 s, 101 span 10.1 s
BASE_NS = 1_700_000_000_000_000_000


def _scenario():
    stamps = BASE_NS + STEP_NS * np.arange(S, dtype=np.int64)
    dist = 0.01 * np.arange(S) ** 1.5
    err = np.tile([0.15, 0.05, 0.02], (S, 1))
    err[:20] = [0.6, 0.8, 0.0]                     # 1 m off
    err[3] = [0.5, 0.0, 0.0]                       # exactly 0.5 m: not over
    err[4] = [0.6, 0.0, 0.0]
    err[5] = [0.0, 0.6, 0.0]
    err[6] = [0.0, 0.0, 0.3]                       # heading only
    # five misses in the 100 scans from 20 (exactly 95 %: not enough), four from 31
    err[30] = [0.2, 0.0, 0.0]                      # exactly 20 cm: a miss
    err[40] = [0.01, 0.01, np.radians(5)]          # exactly 5°: a miss
    err[50] = [0.25, 0.0, 0.0]
    err[60] = [0.0, 0.25, 0.0]
    err[70] = [0.01, 0.01, -0.2]
    err[200:205] = [0.3, 0.3, 0.0]
    converged = np.zeros(S, bool)
    converged[25:] = True
    converged[100:110] = False
    updated = np.zeros(S, bool)
    updated[::3] = True
    count = np.where(updated, 100 + np.arange(S) % 7, 5000).astype(np.int64)
    rng = np.random.default_rng(9)
    A = rng.normal(size=(S, 3, 3)) * 0.1
    cov = A @ A.transpose(0, 2, 1) + 0.01 * np.eye(3)
    cov[[10, 26, 150]] = np.nan
    res = SimpleNamespace(converged=converged, updated=updated, recoveries=[5, 120],
                          count=count, work_s=0.5, covariances=cov)
    return res, stamps, dist, err


def _within_oracle(stamps, err):
    """First scan from which ≥ 95 % (strictly more) of the scans in the next 10 s (integer
    nanoseconds, the scan itself included) are within 20 cm and 5°."""
    ok = [math.hypot(x, y) < 0.2 and abs(th) < math.radians(5) for x, y, th in err]
    for k in range(len(ok)):
        if not ok[k]:
            continue
        win = [ok[j] for j in range(k, len(ok)) if stamps[j] - stamps[k] < 10 * 10**9]
        if sum(win) / len(win) > 0.95:
            return k
    return None


def test_filter_metrics_every_key():
    res, stamps, dist, err = _scenario()
    assert _within_oracle(stamps, err) == 31
    out = m.filter_metrics("mcl", res, stamps, dist, err, "particles")
    k0 = 25
    upd_counts = [int(c) for c, u in zip(res.count, res.updated) if u]
    tail = m.localization_metrics(err[k0:], res.covariances[k0:])
    want = {
        "method": "mcl", "scans": S, "updates": 100,
        "converged_at_s": pytest.approx(25 * 0.101, abs=1e-9),
        "converged_after_m": dist[25],
        "converged_share": (S - 25 - 10) / S,
        "recoveries": 2,
        "recovery_stamps_ns": [BASE_NS + 5 * STEP_NS, BASE_NS + 120 * STEP_NS],
        "particles_per_update_mean": pytest.approx(sum(upd_counts) / 100, rel=1e-14),
        "particles_per_update_max": 106,
        "steps_per_second": 600.0,
        "updates_per_second": 200.0,
        "converged_at_end": bool(res.converged[-1]),
        "within_20cm_5deg_at_s": pytest.approx(31 * 0.101, abs=1e-9),
        "within_20cm_5deg_after_m": dist[31],
        "ate_rmse_m": tail["ate_rmse_m"], "matched_poses": S - 25,
        "nees_mean": tail["nees_mean"], "nees_share_inside_95": tail["nees_share_inside_95"],
        "error_share_over_0.5m": 18 / S,          # scans 0-19 but 3 and 6
        "false_convergence_share": 0.0,           # all before the first converged scan
    }
    assert out == want
    assert list(out) == list(want)
    assert isinstance(out["particles_per_update_max"], int)
    assert all(isinstance(s, int) for s in out["recovery_stamps_ns"])
    # the tail metrics, independently: rows 26 and 150 carry no covariance
    e = err[k0:]
    assert tail["ate_rmse_m"] == pytest.approx(
        math.sqrt(np.mean(np.hypot(e[:, 0], e[:, 1]) ** 2)), rel=1e-12)
    rows = [k for k in range(k0, S) if k not in (26, 150)]
    v = [float(err[k] @ np.linalg.inv(res.covariances[k]) @ err[k]) for k in rows]
    assert tail["nees_mean"] == pytest.approx(sum(v) / len(v), rel=1e-9)
    lo, hi = _bounds(3, 1)
    assert tail["nees_share_inside_95"] == sum(lo <= x <= hi for x in v) / len(v)


def test_filter_metrics_within_window_edges():
    res, stamps, dist, err = _scenario()
    # a miss 100 scans after 31 lies outside its 10 s window (10.1 s later)
    err[131] = [1.0, 0.0, 0.0]
    assert _within_oracle(stamps, err) == 31
    out = m.filter_metrics("grid", res, stamps, dist, err, "cells")
    assert out["within_20cm_5deg_at_s"] == pytest.approx(31 * 0.101, abs=1e-9)
    # one more miss inside that window: five of 100 from 31 and from 41, four from 51
    err[130] = [1.0, 0.0, 0.0]
    assert _within_oracle(stamps, err) == 51
    out = m.filter_metrics("grid", res, stamps, dist, err, "cells")
    assert out["within_20cm_5deg_at_s"] == pytest.approx(51 * 0.101, abs=1e-9)
    assert out["within_20cm_5deg_after_m"] == dist[51]
    # scans 130 and 131 are 1 m off: converged at both, they are false convergence
    far_conv = [k for k in range(S) if math.hypot(*err[k, :2]) > 0.5 and res.converged[k]]
    assert far_conv == [130, 131]
    assert out["false_convergence_share"] == 2 / S
    assert "cells_per_update_mean" in out and "cells_per_update_max" in out


def test_filter_metrics_short_window_at_the_end():
    res, stamps, dist, err = _scenario()
    err[: S - 3] = [1.0, 0.0, 0.0]
    assert _within_oracle(stamps, err) == S - 3
    out = m.filter_metrics("mcl", res, stamps, dist, err, "particles")
    assert out["within_20cm_5deg_at_s"] == pytest.approx((S - 3) * 0.101, abs=1e-9)
    assert out["error_share_over_0.5m"] == (S - 3) / S


def test_filter_metrics_nothing_converges_no_work_no_updates():
    res, stamps, dist, err = _scenario()
    res.converged = np.zeros(S, bool)
    res.updated = np.zeros(S, bool)
    res.work_s = 0.0
    res.recoveries = []
    err[:] = [0.0, 0.0, 0.5]
    out = m.filter_metrics("grid", res, stamps, dist, err, "cells")
    assert out == {
        "method": "grid", "scans": S, "updates": 0, "converged_at_s": None,
        "converged_after_m": None, "converged_share": 0.0, "recoveries": 0,
        "recovery_stamps_ns": [], "cells_per_update_mean": 0.0, "cells_per_update_max": 0,
        "steps_per_second": None, "updates_per_second": None, "converged_at_end": False,
        "within_20cm_5deg_at_s": None, "within_20cm_5deg_after_m": None,
        "error_share_over_0.5m": 0.0, "false_convergence_share": 0.0}
    assert isinstance(out["cells_per_update_max"], int)


def test_filter_metrics_without_truth():
    res, stamps, dist, _ = _scenario()
    res.converged = np.ones(S, bool)
    res.work_s = 2.0
    out = m.filter_metrics("mcl", res, stamps, dist, None, "particles")
    assert set(out) == {"method", "scans", "updates", "converged_at_s", "converged_after_m",
                        "converged_share", "recoveries", "recovery_stamps_ns",
                        "particles_per_update_mean", "particles_per_update_max",
                        "steps_per_second", "updates_per_second", "converged_at_end"}
    assert out["converged_at_s"] == 0.0 and out["converged_after_m"] == dist[0]
    assert out["converged_share"] == 1.0
    assert out["steps_per_second"] == S / 2.0 and out["updates_per_second"] == 50.0


def test_filter_metrics_converged_at_first_scan_gives_all_poses():
    res, stamps, dist, err = _scenario()
    res.converged = np.ones(S, bool)
    out = m.filter_metrics("mcl", res, stamps, dist, err, "particles")
    assert out["matched_poses"] == S
    assert out == {**out, **m.localization_metrics(err, res.covariances)}


def test_localization_metrics_without_covariances():
    """A method that keeps no covariances (FilterResult's default, no rows): the ATE alone,
    no NEES."""
    err = np.array([[0.3, 0.4, 0.1], [0.0, 0.0, 0.0]])
    out = m.localization_metrics(err, np.zeros((0, 3, 3)))
    assert out == {"ate_rmse_m": pytest.approx(np.sqrt(0.25 / 2)), "matched_poses": 2}


def test_single_precision_inputs_are_computed_in_double():
    """Errors, NEES values and trajectories given as float32 give the float64 results."""
    rng = np.random.default_rng(5)
    e32 = rng.normal(0, 1, (50, 3)).astype(np.float32)
    e64 = e32.astype(np.float64)
    assert m.rmse(e32) == m.rmse(e64)
    cov = np.tile(np.diag([0.5, 2.0, 0.1]), (50, 1, 1))
    np.testing.assert_array_equal(m.nees(e32, cov), m.nees(e64, cov))
    v32 = rng.uniform(0, 6, (3, 40)).astype(np.float32) + np.float32(1e-3)
    assert m.consistency(v32, 2) == m.consistency(v32.astype(np.float64), 2)
    ref = rng.normal(0, 10, (30, 3)).astype(np.float32) + np.float32(1000.1)
    est = (ref + np.float32(0.37)).astype(np.float32)
    a32, a64 = m.umeyama(est, ref), m.umeyama(est.astype(np.float64), ref.astype(np.float64))
    np.testing.assert_array_equal(a32.rotation, a64.rotation)
    np.testing.assert_array_equal(a32.translation, a64.translation)


def _staying_loop(ok):
    """The first index from which at least 95 % of the flags to the end are set (a loop)."""
    for k in range(len(ok)):
        if ok[k] and sum(ok[k:]) / len(ok[k:]) >= 0.95:
            return k
    return None


def test_global_run_scores_success_false_convergence_and_kidnap():
    """A run of 400 scans at 10 Hz, 0.05 m apart: lost for 60 scans (converged wrongly at
    20 of them, 1 m off), then within the bar but for 2 % misses; kidnapped at 25 s and back
    within the bar 8 s later; against a loop over the same flags."""
    n = 400
    t = np.arange(n) * 0.1
    dist = np.arange(n) * 0.05 + 3.0                   # from 3 m: travel counts from the start
    err = np.zeros((n, 3))
    err[:60] = [1.0, 0.0, 0.0]
    err[65:250:50, 2] = math.radians(6)                # a few heading misses while tracking
    err[250:330] = [3.0, 1.0, 0.0]                     # kidnapped at 25 s, back at 33 s
    conv = np.zeros(n, bool)
    conv[40:] = True
    recoveries = [10, 255]
    out = m.global_run_scores(t, dist, err, conv, recoveries, kidnap_s=25.0)
    ok = [math.hypot(*e[:2]) < 0.2 and abs(e[2]) < math.radians(5) for e in err]
    first = _staying_loop(ok[:250])
    assert first == 60
    assert out["success"] and out["success_after_m"] == pytest.approx(60 * 0.05)
    blind = (t >= 25.0) & (t < 40.0)
    assert out["steps"] == n - int(blind.sum())
    # converged and 1 m off at scans 40-59; the kidnapped stretch is blind until 40 s
    assert out["false_convergence_steps"] == 20
    assert out["spurious_recoveries"] == 1             # scan 10; scan 255 follows the kidnapping
    back = _staying_loop(ok[250:])
    assert back == 80
    assert out["kidnap_recovered_s"] == pytest.approx(8.0)
    assert out["kidnap_recovered"]


def test_global_run_scores_failures():
    """Within the bar only after 12 m of travel: no success; never within: None; a kidnap
    never recovered; no kidnapping: every recovery is spurious."""
    n = 300
    t = np.arange(n) * 0.1
    dist = np.arange(n) * 0.05
    err = np.zeros((n, 3))
    err[:241] = [0.3, 0.0, 0.0]                         # first good scan at 12.05 m
    out = m.global_run_scores(t, dist, err, np.ones(n, bool), [5, 100])
    assert not out["success"] and out["success_after_m"] == pytest.approx(241 * 0.05)
    assert out["false_convergence_steps"] == 0 and out["spurious_recoveries"] == 2
    assert "kidnap_recovered" not in out
    err[:] = [1.0, 0.0, 0.0]
    out = m.global_run_scores(t, dist, err, np.ones(n, bool), [], kidnap_s=20.0)
    assert not out["success"] and out["success_after_m"] is None
    assert out["kidnap_recovered_s"] is None and not out["kidnap_recovered"]
    assert out["false_convergence_steps"] == 200          # blind from 20 s to the end (29.9 s)
