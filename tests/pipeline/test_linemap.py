"""pipeline.linemap's pieces against independent yardsticks: scan beams by a loop over the
scans, lines moved to the map frame by rigid motion of their points (and their covariance
by Monte Carlo), the chi2(2) gate, fusion of a line given in either of its two forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from loctool.pipeline import linemap as lm
from loctool.pipeline.lines import Lines
from loctool.pipeline.streams import Stream
from tests.oracles import wrap


def _lines(alpha, r, cov, scan=None, half=3.0):
    """Lines (α, r) of one scan each (or of ``scan``), end points ±``half`` along them."""
    alpha, r = np.atleast_1d(np.asarray(alpha, float)), np.atleast_1d(np.asarray(r, float))
    n = alpha.size
    foot = np.stack([r * np.cos(alpha), r * np.sin(alpha)], 1)
    d = np.stack([-np.sin(alpha), np.cos(alpha)], 1)
    return Lines(np.arange(n) if scan is None else np.asarray(scan), alpha, r,
                 np.broadcast_to(cov, (n, 2, 2)).copy(), foot - half * d, foot + half * d,
                 np.full(n, 50))


def test_scan_beams_are_each_scans_beams():
    """Beam angles angle_min + i · increment and the ranges of each scan, for a stream
    whose offsets do not start at 0 (a slice of a longer log)."""
    counts, start = [3, 5, 2], 4
    off = np.concatenate([[start], start + np.cumsum(counts)])
    rng = np.random.default_rng(1)
    ranges = rng.uniform(0.5, 5.0, off[-1]).astype(np.float32)
    amin, inc = np.array([-1.0, -0.5, 0.2]), np.array([0.1, 0.25, 0.05])
    s = Stream("scan", "/scan", "sensor_msgs/msg/LaserScan", "laser", "", np.arange(3),
               {"offsets": off, "ranges": ranges, "angle_min": amin, "angle_increment": inc})
    got = lm.scan_beams(s)
    assert len(got) == 3
    for k, (angles, rr) in enumerate(got):
        np.testing.assert_allclose(angles, amin[k] + inc[k] * np.arange(counts[k]))
        np.testing.assert_array_equal(rr, ranges[off[k]:off[k + 1]])
        assert rr.dtype == np.float64
    empty = Stream("scan", "/scan", "sensor_msgs/msg/LaserScan", "laser", "", np.zeros(0, int),
                   {"offsets": np.zeros(1, np.int64), "ranges": np.zeros(0),
                    "angle_min": np.zeros(0), "angle_increment": np.zeros(0)})
    assert lm.scan_beams(empty) == []


def _world_lines(alpha, r, x, y, th):
    """(α, r) in the map frame of lines (α, r) seen from sensor pose (x, y, θ), by moving
    the foot of each line's perpendicular and its normal rigidly; r ≥ 0."""
    c, s = np.cos(th), np.sin(th)
    fx, fy = r * np.cos(alpha), r * np.sin(alpha)
    Fx, Fy = x + c * fx - s * fy, y + s * fx + c * fy
    nx, ny = c * np.cos(alpha) - s * np.sin(alpha), s * np.cos(alpha) + c * np.sin(alpha)
    rw = Fx * nx + Fy * ny
    aw = np.arctan2(ny, nx)
    return np.where(rw < 0, wrap(aw + np.pi), aw), np.abs(rw)


@pytest.mark.parametrize("pose, alpha, r", [
    ((1.5, -0.7, 0.4), 0.3, 2.0),        # the line stays on its side of the origin
    ((3.0, 2.5, 0.2), 2.8, 1.0),         # r < 0 in the map frame before the flip
    ((-1.5, 0.0, 0.0), 0.0, 2.0),        # 0.5 m from the map's origin: no flip
])
def test_to_map_moves_the_line_and_its_covariance(pose, alpha, r):
    """to_map's (α, r) are the rigidly moved line; its covariance is that of Monte Carlo
    lines drawn from the line's and the pose's noise and moved the same way."""
    x, y, th = pose
    cov = np.array([[4e-4, 3e-4], [3e-4, 9e-4]])
    sxy, sth = 0.03, 0.02
    a_w, r_w, P, p0, p1 = lm.to_map(_lines(alpha, r, cov), np.array([0]), np.array(pose),
                                    sxy, sth)
    want_a, want_r = _world_lines(alpha, r, x, y, th)
    assert abs(wrap(a_w[0] - want_a)) < 1e-12 and r_w[0] == pytest.approx(want_r)
    # the end points lie on the moved line
    for p in (p0[0], p1[0]):
        assert p @ [np.cos(a_w[0]), np.sin(a_w[0])] == pytest.approx(r_w[0])
    rng = np.random.default_rng(3)
    n = 400_000
    ar = rng.multivariate_normal([alpha, r], cov, n)
    xs, ys = x + sxy * rng.standard_normal(n), y + sxy * rng.standard_normal(n)
    ts = th + sth * rng.standard_normal(n)
    sa, sr = _world_lines(ar[:, 0], ar[:, 1], xs, ys, ts)
    mc = np.cov(np.stack([wrap(sa - a_w[0]), sr]))
    np.testing.assert_allclose(P[0], mc, rtol=0.02, atol=2e-6)


def _two_scans(delta_r, sigma_r=0.01):
    """The wall (0, 2 m) seen from the origin, then again at 2 m + delta_r."""
    cov = np.diag([1e-4, sigma_r ** 2])
    lines = _lines([0.0, 0.0], [2.0, 2.0 + delta_r], cov)
    cfg = lm.LineMapConfig(pose_sigma_xy=0.0, pose_sigma_theta=0.0)
    return lm.build_line_map(lines, np.zeros((2, 3)), [], cfg)


def test_the_gate_is_chi2_with_two_degrees_of_freedom():
    """A second sighting of a wall joins the feature when its Mahalanobis distance² (here
    δr² / 2σ_r²) is inside chi2(2)'s 0.999 quantile, 13.8, and not when it is 15 (inside
    chi2(3)'s, 16.3)."""
    sigma = 0.01
    assert chi2.ppf(0.999, 2) < 15 < chi2.ppf(0.999, 3)
    inside, _ = _two_scans(np.sqrt(12 * 2) * sigma, sigma)
    assert len(inside) == 1 and inside.n_s[0] == 2
    # fused in information form: the mean of two equal variances, half the variance
    assert inside.r[0] == pytest.approx(2.0 + np.sqrt(24) * sigma / 2)
    assert inside.cov[0, 1, 1] == pytest.approx(sigma ** 2 / 2)
    outside, _ = _two_scans(np.sqrt(15 * 2) * sigma, sigma)
    assert len(outside) == 2 and list(outside.n_s) == [1, 1]


def test_a_line_fuses_the_same_in_either_form():
    """(α, r, Σ) and (α + π, −r, Σ with its cross term negated) are one line: fused into a
    feature with sign −1 the second gives what the first gives with sign +1."""
    def fused(a, r, cov, sign):
        A, R = np.array([0.52]), np.array([0.004])
        P = np.array([[[2e-4, 5e-5], [5e-5, 3e-4]]])
        Q0, Q1 = np.array([[-1.0, 1.7]]), np.array([[1.0, -1.7]])
        lm._fuse(A, R, P, Q0, Q1, 0, a, r, cov, np.array([-1.5, 2.6]), np.array([0.5, -0.9]),
                 sign)
        return A[0], R[0], P[0]

    cov = np.array([[1e-4, -4e-5], [-4e-5, 2e-4]])
    flipped = cov * [[1, -1], [-1, 1]]
    a1, r1, P1 = fused(0.5, 0.002, cov, 1.0)
    a2, r2, P2 = fused(0.5 + np.pi, -0.002, flipped, -1.0)
    assert abs(wrap(a1 - a2)) < 1e-12 and r1 == pytest.approx(r2, abs=1e-15)
    np.testing.assert_allclose(P1, P2, rtol=1e-12)
    # and the fused line lies between the two (information form, both near 0.5 rad)
    assert 0.5 < a1 < 0.52


def test_line_map_reports_its_progress(progress_log):
    """One bar over the scans, reaching its total, with the features counted."""
    lines = _lines([0.0, 0.0, 1.0], [2.0, 2.0, 3.0], np.diag([1e-4, 1e-4]), scan=[0, 1, 2])
    lm.build_line_map(lines, np.zeros((3, 3)), [], lm.LineMapConfig(), progress_log)
    (bar,) = progress_log.bars
    assert bar["label"] == "line map" and bar["total"] == 3 and bar["done"] == 3
    assert bar["counters"] == {"features": 2}


def _segment(bearing_deg, dist, length, turn_deg=0.0):
    """A wall segment in the sensor frame: its midpoint at ``dist`` along ``bearing``, square
    to that ray (turned by ``turn_deg``)."""
    b = np.radians(bearing_deg)
    mid = dist * np.array([np.cos(b), np.sin(b)])
    d = np.array([-np.sin(b + np.radians(turn_deg)), np.cos(b + np.radians(turn_deg))])
    return mid - 0.5 * length * d, mid + 0.5 * length * d


def _to_world(seg, pose):
    """A sensor-frame segment's end points in the world and its line (α, r ≥ 0)."""
    x, y, th = pose
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    q0, q1 = (R @ p + [x, y] for p in seg)
    t = (q1 - q0) / np.linalg.norm(q1 - q0)
    n = np.array([t[1], -t[0]])
    r = q0 @ n
    if r < 0:
        n, r = -n, -r
    return q0, q1, np.arctan2(n[1], n[0]), r


def test_visibility_prediction_by_hand():
    """_predicted on hand-made walls around a sensor at (2, −1, 0.7) with a 181-beam scan
    over ±90°: each wall's verdict follows from one of the rules (range, incidence, field
    of view, occlusion, beams it subtends)."""
    pose = (2.0, -1.0, 0.7)
    walls = {                               # bearing °, distance m, length m, turn °: seen?
        "ahead": ((0, 3.0, 2.0, 0), 1),
        "too far": ((50, 9.0, 2.0, 0), 0),
        "grazing": ((-45, 3.0, 3.0, 55), 0),      # 55° from square: beyond 0.6 rad
        "behind": ((150, 3.0, 2.0, 0), 0),        # outside the scan's ±90°
        "occluded": ((-80, 5.0, 2.0, 0), 0),      # the scan measured 4 m along it
        "too short": ((30, 4.0, 0.3, 0), 0),      # 4 beams of the 8 needed
        # 0.8 m away, the world's origin behind the sensor: its normal points away
        "close": ((-55, 0.8, 0.6, 0), 1),
        # square to the world's y axis, 0.8 m away, the world's origin beyond it
        "above": ((50, 0.8, 0.6, 0), 1),
        "left edge": ((-90.5, 2.0, 2.0, 0), 1),  # within one beam spacing of the scan
        "right edge": ((90.5, 2.0, 2.0, 0), 1),
    }
    angles = np.radians(np.arange(-90.0, 90.5, 1.0))
    ranges = np.full(angles.size, np.inf)
    near = np.abs(angles) <= np.radians(20)
    ranges[near] = 3.0 / np.cos(angles[near])             # the wall ahead, measured
    ranges[np.abs(angles + np.radians(80)) <= np.radians(10)] = 4.0
    ranges[[1, -2]] = 0.5         # something close on the second and next-to-last beams
    q0, q1, a, r = (np.array(v) for v in zip(*(_to_world(_segment(*w), pose)
                                                for w, _ in walls.values())))
    cfg = lm.LineMapConfig(predict_max_incidence=0.6)
    got = lm._predicted(q0, q1, a, r, np.array(pose), (angles, ranges), cfg)
    assert got.dtype == np.int64
    assert dict(zip(walls, got.tolist())) == {k: v for k, (_, v) in walls.items()}
    # no beams: nothing is predicted; one beam straight at the wall ahead: it is
    none = lm._predicted(q0, q1, a, r, np.array(pose), (np.zeros(0), np.zeros(0)), cfg)
    assert none.dtype == np.int64 and none.tolist() == [0] * len(walls)
    one = lm._predicted(q0[:1], q1[:1], a[:1], r[:1], np.array(pose),
                        (np.zeros(1), np.array([3.0])), cfg)
    assert one.tolist() == [1]


@pytest.mark.parametrize("beams, seen", [(7.95, 0), (8.03, 1)])
def test_predicted_beams_count_against_the_threshold(beams, seen):
    """A wall ahead that subtends ``beams`` beam spacings of a 1° scan is predicted when
    that is at least predict_min_beams (8)."""
    half = np.radians(beams / 2)
    seg = _segment(0, 3.0, 2 * 3.0 * np.tan(half))
    pose = (0.5, 0.25, -0.3)
    q0, q1, a, r = (np.array([v]) for v in _to_world(seg, pose))
    angles = np.radians(np.arange(-90.0, 90.5, 1.0))
    got = lm._predicted(q0, q1, a, r, np.array(pose), (angles, np.full(angles.size, np.inf)),
                        lm.LineMapConfig())
    assert got.tolist() == [seen]


def _features(rows):
    """A LineMap of features (α, r, σ_α², σ_r², along0, along1, n_s, n_u): each wall's
    extent from along0 to along1 along its direction."""
    a, r, va, vr, s0, s1, ns, nu = (np.array(c, float) for c in zip(*rows))
    foot = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    d = np.stack([-np.sin(a), np.cos(a)], 1)
    cov = np.zeros((a.size, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = va, vr
    return lm.LineMap(a, r, cov, foot + s0[:, None] * d, foot + s1[:, None] * d,
                      ns.astype(np.int64), nu.astype(np.int64))


def test_consolidate_merges_the_pieces_of_one_wall():
    """Two overlapping pieces of one wall become one feature (information form: the mean of
    equal variances, half the variance; extents joined; the larger n_s, the smaller n_u);
    a wall apart stays; a map of one feature is kept as it is."""
    gate = chi2.ppf(0.999, 2)
    m = _features([(1.0, 4.0, 1e-4, 1e-4, -3.0, -1.0, 5, 1),      # apart: another wall
                   (0.3, 2.00, 1e-4, 1e-4, 0.0, 2.0, 3, 2),
                   (0.3, 2.01, 1e-4, 1e-4, 1.8, 4.0, 6, 0)])
    out = lm._consolidate(m, gate, 0.5)
    assert len(out) == 2 and out.alpha.shape == (2,)
    i = int(np.argmin(np.abs(out.alpha - 0.3)))
    assert out.r[i] == pytest.approx(2.005) and out.cov[i, 1, 1] == pytest.approx(5e-5)
    assert (out.n_s[i], out.n_u[i]) == (6, 0)
    d = np.array([-np.sin(0.3), np.cos(0.3)])
    assert sorted([out.p0[i] @ d, out.p1[i] @ d]) == pytest.approx([0.0, 4.0], abs=0.02)
    j = 1 - i
    assert (out.alpha[j], out.r[j], out.n_s[j]) == (1.0, 4.0, 5)
    one = lm._consolidate(m.select(np.array([True, False, False])), gate, 0.5)
    assert len(one) == 1 and one.r[0] == 4.0
    two = lm._consolidate(m.select(np.array([False, True, True])), gate, 0.5)
    assert len(two) == 1 and two.r[0] == pytest.approx(2.005)


GATE = float(chi2.ppf(0.999, 2))    # LineMapConfig's match_chi2


def _match(line, feats, gate=GATE, margin=0.5):
    a, r, va, vr, s0, s1 = line
    f = _features([(*line, 1, 0)])
    return lm._best_match(a, r, f.cov[0], f.p0[0], f.p1[0], feats.alpha, feats.r, feats.cov,
                          feats.p0, feats.p1, gate, margin)


def test_best_match_in_either_form_and_only_where_the_pieces_overlap():
    feats = _features([(0.6, 3.0, 1e-4, 1e-4, 0.0, 2.0, 2, 0),
                       (0.5, 0.003, 1e-4, 1e-4, -1.0, 1.0, 2, 0)])   # through the origin
    assert _match((0.6, 3.005, 1e-4, 1e-4, 1.5, 3.0), feats) == (0, 1.0)
    # (0.5 + π, 0.002) is (0.5, −0.002): 5 mm from feature 1, in its flipped form
    assert _match((0.5 + np.pi, 0.002, 1e-4, 1e-4, -1.0, 1.0), feats) == (1, -1.0)
    # the same wall 1 m beyond the feature's end (margin 0.5 m): no match
    assert _match((0.6, 3.0, 1e-4, 1e-4, 3.0, 4.0), feats) == (-1, 1.0)
    assert _match((0.6, 3.0, 1e-4, 1e-4, -2.0, -1.0), feats) == (-1, 1.0)
    empty = feats.select(np.zeros(2, bool))
    assert _match((0.6, 3.0, 1e-4, 1e-4, 0.0, 1.0), empty) == (-1, 1.0)


@pytest.mark.parametrize("d2", [12.5, 15.0])
def test_best_match_gates_the_mahalanobis_distance_of_correlated_lines(d2):
    """With correlated (α, r) covariances the gate is on vᵀ(Σ_line + Σ_feature)⁻¹v, computed
    here with numpy: a line at d² = 12.5 matches, at 15 (beyond chi2(2)'s 13.8) not."""
    Pf = np.array([[4e-4, 3e-4], [3e-4, 5e-4]])
    Pl = np.array([[2e-4, -1e-4], [-1e-4, 3e-4]])
    S = Pf + Pl
    u = np.array([0.8, -0.6])                       # a direction of the difference
    v = u * np.sqrt(d2 / (u @ np.linalg.solve(S, u)))
    feats = lm.LineMap(np.array([0.4]), np.array([2.0]), Pf[None], np.array([[1.0, 0.0]]),
                       np.array([[-1.0, 2.5]]), np.array([1]), np.array([0]))
    a, r = 0.4 + v[0], 2.0 + v[1]
    foot = r * np.array([np.cos(a), np.sin(a)])
    d = np.array([-np.sin(a), np.cos(a)])
    got = lm._best_match(a, r, Pl, foot - d, foot + d, feats.alpha, feats.r, feats.cov,
                         feats.p0, feats.p1, chi2.ppf(0.999, 2), 0.5)
    assert got == ((0, 1.0) if d2 < chi2.ppf(0.999, 2) else (-1, 1.0))


def test_one_scan_adds_each_new_wall_once():
    """One scan on an empty map: two walls become two features seen once; two pieces of one
    wall (a door between them) become one feature, still seen once."""
    cov = np.diag([1e-4, 1e-4])
    walls = _lines([0.0, 1.5], [2.0, 3.0], cov, scan=[0, 0])
    cfg = lm.LineMapConfig(min_credibility=0.0)
    m, _ = lm.build_line_map(walls, np.zeros((1, 3)), [], cfg)
    assert len(m) == 2 and list(m.n_s) == [1, 1]
    assert m.n_s.dtype == np.int64 and m.n_u.dtype == np.int64
    a, r = np.array([0.0, 0.0]), np.array([2.0, 2.0])
    foot = np.array([2.0, 0.0])
    d = np.array([0.0, 1.0])
    pieces = Lines(np.array([0, 0]), a, r, np.stack([cov, cov]),
                   np.stack([foot - 2 * d, foot + 0.2 * d]),
                   np.stack([foot - 0.1 * d, foot + 2 * d]), np.array([30, 30]))
    m2, _ = lm.build_line_map(pieces, np.zeros((1, 3)), [], cfg)
    assert len(m2) == 1 and list(m2.n_s) == [1]


def test_predicted_with_a_two_beam_scan():
    """Two beams 10° apart: the beam spacing is 10°, so a wall subtending 85° is 8.5 beam
    spacings wide (predicted) and one subtending 60° is not."""
    pose = (0.0, 0.0, 0.0)
    angles, ranges = np.radians([0.0, 10.0]), np.full(2, np.inf)
    for deg, seen in ((85.0, 1), (60.0, 0)):
        seg = _segment(5.0, 2.0, 2 * 2.0 * np.tan(np.radians(deg / 2)))
        q0, q1, a, r = (np.array([v]) for v in _to_world(seg, pose))
        got = lm._predicted(q0, q1, a, r, np.array(pose), (angles, ranges), lm.LineMapConfig())
        assert got.tolist() == [seen], deg


def test_predicted_reads_the_nearest_beam_at_the_scan_edges():
    """A wall whose midpoint lies 0.8 beam spacings outside the scan (in its field of view
    by the one-spacing margin) is checked for occlusion against the edge beam nearest it,
    not the one at the other end: the other end measures 0.5 m, the near edge nothing."""
    pose = (0.5, -0.4, 0.2)
    angles = np.radians(np.arange(-90.0, 90.5, 1.0))
    cfg = lm.LineMapConfig()
    for bearing, short in ((-90.8, -1), (90.8, 0)):
        ranges = np.full(angles.size, np.inf)
        ranges[short] = 0.5
        q0, q1, a, r = (np.array([v]) for v in _to_world(_segment(bearing, 2.0, 2.0), pose))
        got = lm._predicted(q0, q1, a, r, np.array(pose), (angles, ranges), cfg)
        assert got.tolist() == [1], bearing


def test_predicted_side_of_a_slanted_wall_seen_from_off_the_origin():
    """The sensor at (3, 0) facing 60°, a wall 2 m ahead square to its view: the wall's line
    is α = 60°, r = 3 · cos 60° + 2 = 3.5 m, and the sensor is on the side of the world's
    origin (3.5 − 3 cos 60° = 2 m > 0), facing the wall head-on: predicted. Seen from
    beyond the wall (the sensor at the foot of the normal 1 m past it, facing back) it is
    as visible."""
    angles = np.radians(np.arange(-90.0, 90.5, 1.0))
    ranges = np.full(angles.size, np.inf)
    cfg = lm.LineMapConfig()
    for pose in ((3.0, 0.0, np.pi / 3),
                 (3.0 + 3.0 * np.cos(np.pi / 3), 3.0 * np.sin(np.pi / 3), np.pi + np.pi / 3)):
        q0, q1, a, r = (np.array([v]) for v in _to_world(_segment(0, 2.0 if pose[0] == 3.0
                                                                   else 1.0, 2.0), pose))
        got = lm._predicted(q0, q1, a, r, np.array(pose), (angles, ranges), cfg)
        assert got.tolist() == [1], pose
    q0, q1, a, r = (np.array([v]) for v in _to_world(_segment(0, 2.0, 2.0), (3.0, 0.0,
                                                                             np.pi / 3)))
    assert a[0] == pytest.approx(np.pi / 3) and r[0] == pytest.approx(3.5)


def test_consolidate_repeats_until_no_two_features_match():
    """Four pieces of one wall (found by a random search over maps) where one pass over the
    features leaves three, two of which match once their neighbours have been fused into
    them: _consolidate goes on until no feature has a match among the others (checked with
    _best_match, the rule it merges by), here two."""
    rows = [(0.332476, 1.994841, 5.01113e-4, 7.51106e-6, -1.75383e-5, 2.416104, 0.325319),
            (0.309457, 1.991872, 1.46177e-4, 1.63793e-5, -5.88207e-6, 0.107896, 1.853453),
            (0.267748, 1.983566, 2.29566e-5, 2.62635e-5, -7.79647e-6, 0.129767, 1.257707),
            (0.309684, 2.013057, 2.43419e-4, 7.34185e-4, 8.42728e-5, -0.981556, 2.692756)]
    a, r, va, vr, c, s0, length = (np.array(x) for x in zip(*rows))
    foot = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    d = np.stack([-np.sin(a), np.cos(a)], 1)
    cov = np.zeros((4, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1], cov[:, 0, 1], cov[:, 1, 0] = va, vr, c, c
    m = lm.LineMap(a, r, cov, foot + s0[:, None] * d, foot + (s0 + length)[:, None] * d,
                   np.arange(1, 5), np.zeros(4, np.int64))
    gate = chi2.ppf(0.999, 2)
    out = lm._consolidate(m, gate, 0.5)
    assert len(out) == 2
    for i in range(2):
        k = 1 - i
        j, _ = lm._best_match(out.alpha[i], out.r[i], out.cov[i], out.p0[i], out.p1[i],
                              out.alpha[k:k + 1], out.r[k:k + 1], out.cov[k:k + 1],
                              out.p0[k:k + 1], out.p1[k:k + 1], gate, 0.5)
        assert j == -1
    # the third piece stays as it was; the others are one feature with the largest count
    assert out.n_s.tolist() == [3, 4] and out.r[0] == 1.983566
