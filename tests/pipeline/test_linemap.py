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


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, float)))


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
    return np.where(rw < 0, _wrap(aw + np.pi), aw), np.abs(rw)


@pytest.mark.parametrize("pose, alpha, r", [
    ((1.5, -0.7, 0.4), 0.3, 2.0),        # the line stays on its side of the origin
    ((3.0, 2.5, 0.2), 2.8, 1.0),         # r < 0 in the map frame before the flip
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
    assert abs(_wrap(a_w[0] - want_a)) < 1e-12 and r_w[0] == pytest.approx(want_r)
    # the end points lie on the moved line
    for p in (p0[0], p1[0]):
        assert p @ [np.cos(a_w[0]), np.sin(a_w[0])] == pytest.approx(r_w[0])
    rng = np.random.default_rng(3)
    n = 400_000
    ar = rng.multivariate_normal([alpha, r], cov, n)
    xs, ys = x + sxy * rng.standard_normal(n), y + sxy * rng.standard_normal(n)
    ts = th + sth * rng.standard_normal(n)
    sa, sr = _world_lines(ar[:, 0], ar[:, 1], xs, ys, ts)
    mc = np.cov(np.stack([_wrap(sa - a_w[0]), sr]))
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
    assert abs(_wrap(a1 - a2)) < 1e-12 and r1 == pytest.approx(r2, abs=1e-15)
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
