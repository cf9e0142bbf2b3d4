"""Beacon detection and triangulation (pipeline/beacons.py) against hand-computed geometry,
brute-force enumeration and an independent linear resection of three bearings."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tests.oracles import wrap

S_ = 1_000_000_000                   # one second in ns
T0_ = 1_700_000_000_000_000_000      # a stamp of today's order (ns)


# --------------------------------------------------------------------------------------------
# yardsticks written without loctool


def _sensor_of(pose, mount):
    """The sensor pose of robot pose (x, y, θ): the lever arm rotated by θ, yaw added."""
    x, y, th = (float(v) for v in pose)
    arm = complex(mount[0], mount[1]) * np.exp(1j * th)
    return x + arm.real, y + arm.imag, th + mount[2]


def _robot_of(sensor, mount):
    """The robot pose whose sensor is at ``sensor`` (x_s, y_s, θ_s): the inverse of the above."""
    th = float(wrap(sensor[2] - mount[2]))
    arm = complex(mount[0], mount[1]) * np.exp(1j * th)
    return np.array([sensor[0] - arm.real, sensor[1] - arm.imag, th])


def _seen(pose, beacons, mount):
    """Ranges and sensor-frame bearings of ``beacons`` (k, 2) from robot pose, by complex
    numbers: z = b − s, range |z|, bearing arg(z e^{−iθ_s})."""
    xs, ys, ths = _sensor_of(pose, mount)
    z = (beacons[:, 0] - xs) + 1j * (beacons[:, 1] - ys)
    return np.abs(z), np.angle(z * np.exp(-1j * ths))


def _resect(beacons, bearings):
    """The sensor pose (x, y, θ_s) seeing beacons (3, 2) under sensor bearings (3,), by a
    linear null space instead of ToTal's cotangents: with w ∝ e^{−iθ} and s = p w, every
    (b_i − p) w e^{−iφ_i} is real, i.e. Im(b_i e^{−iφ_i} w) − Im(e^{−iφ_i} s) = 0: three
    real equations in (Re w, Im w, Re s, Im s). The heading is that under which beacon 1 is
    seen at φ_1 (ToTal's convention where a line-of-sight only matches up to π)."""
    b = beacons[:, 0] + 1j * beacons[:, 1]
    h = np.exp(-1j * np.asarray(bearings, float))
    g = b * h
    A = np.column_stack([g.imag, g.real, -h.imag, -h.real])
    _, sv, vt = np.linalg.svd(A)
    assert sv[-1] > 1e-9 * sv[0], "a degenerate triple in a yardstick case"
    a, bb, c, d = vt[-1]
    p = complex(c, d) / complex(a, bb)
    th = np.angle(b[0] - p) - bearings[0]
    return np.array([p.real, p.imag, float(wrap(th))])


def _smallest_gap(b):
    """The smallest angular distance between any two of the bearings, by pairs."""
    return min(abs(float(wrap(u - v))) for u, v in itertools.combinations(b, 2))


def _widest(b):
    """Indices of the three bearings whose smallest pairwise angular distance is largest."""
    return list(max(itertools.combinations(range(len(b)), 3),
                    key=lambda t: _smallest_gap([b[i] for i in t])))


def _scans(ranges, intensities, angle_min, increment):
    """A scan Stream of equal-length scans laid out as the log readers do (offsets)."""
    from loctool.pipeline.streams import Stream

    ranges = np.asarray(ranges, np.float32)
    B, n = ranges.shape
    return Stream("scan", "/scan", "sensor_msgs/msg/LaserScan", "laser", "",
                  np.arange(B, dtype=np.int64) * 100_000_000,
                  {"offsets": np.arange(B + 1, dtype=np.int64) * n,
                   "ranges": ranges.reshape(-1),
                   "intensities": np.asarray(intensities, np.float32).reshape(-1),
                   "angle_min": np.asarray(angle_min, float),
                   "angle_increment": np.asarray(increment, float),
                   "range_min": np.zeros(B), "range_max": np.full(B, 30.0)})


# --------------------------------------------------------------------------------------------
# detection


def test_detect_run_at_the_very_first_beam_and_nan_intensity_under_a_low_threshold():
    """detect on two scans of 4 beams with a threshold of 0.5: the run of beams 0–1 of scan 0
    (the first beam of all) is one beacon at (2 + 4)/2 + 0.1 = 3.1 m and bearing
    (0.2 + 0.3)/2 = 0.25; a NaN intensity is dark even under a threshold below 1, so scan 1
    has only the run of beam 3 (5 + 0.1 m, bearing −0.5 + 3·0.2 = 0.1)."""
    from loctool.pipeline.beacons import BeaconConfig, detect

    nan = np.nan
    ranges = np.array([[2.0, 4.0, 6.0, 7.0], [3.0, 3.0, 3.0, 5.0]])
    angles = np.array([[0.2, 0.3, 0.4, 0.5], [-0.5, -0.3, -0.1, 0.1]])
    inten = np.array([[9.0, 0.7, 0.0, 0.0], [0.0, nan, 0.0, 0.6]])
    det = detect(ranges, angles, inten, BeaconConfig(intensity_threshold=0.5, radius=0.1))
    assert det.scan.tolist() == [0, 1]
    np.testing.assert_allclose(det.range, [3.1, 5.1], rtol=1e-12)
    np.testing.assert_allclose(det.bearing, [0.25, 0.1], rtol=1e-12)


def test_detect_mean_range_is_untouched_by_many_beams_without_a_return():
    """detect on 1000 scans of 720 beams without a return (inf) but for beams 10–12 of the
    last scan (0.1, 0.2, 0.3 m, bright): one beacon at 0.2 + 0.05 m, to 1e-12 — the beams
    without a return add nothing to the running sums (were each counted as 1 m, the sum
    before the run would be 719 290 m and the mean would lose 1e-10 m to rounding)."""
    from loctool.pipeline.beacons import BeaconConfig, detect

    ranges = np.full((1000, 720), np.inf)
    ranges[-1, 10:13] = [0.1, 0.2, 0.3]
    inten = np.zeros((1000, 720))
    inten[-1, 10:13] = 900.0
    angles = np.broadcast_to(np.linspace(-np.pi, np.pi, 720, endpoint=False), (1000, 720))
    det = detect(ranges, angles, inten, BeaconConfig(radius=0.05))
    assert det.scan.tolist() == [999]
    assert det.range[0] == pytest.approx(0.25, rel=1e-12)


def test_bearing_noise_floor_is_the_spacing_over_root_12():
    """detect_in_scans with a beam spacing of 0.1 rad: the floor is 0.1/√12 = 0.028868 rad,
    so a configured 0.028 rad (above 0.1/√13 = 0.027735) is raised to it and 0.029 kept."""
    from loctool.pipeline.beacons import BeaconConfig, detect_in_scans

    inten = np.zeros((2, 6))
    inten[:, 2] = 900.0
    s = _scans(np.full((2, 6), 3.0), inten, [0.0, 0.0], [0.1, 0.1])
    det, cfg = detect_in_scans(s, np.array([0, 1]), BeaconConfig(sigma_bearing=0.028))
    assert det.scan.tolist() == [0, 1]
    assert cfg.sigma_bearing == pytest.approx(0.028867513459481287, rel=1e-12)
    _, cfg = detect_in_scans(s, np.array([0, 1]), BeaconConfig(sigma_bearing=0.029))
    assert cfg.sigma_bearing == 0.029


# --------------------------------------------------------------------------------------------
# the widest trio


def test_spread_is_the_smallest_pairwise_angular_distance():
    """_spread of three bearings (any turn: negative, beyond 2π) equals the smallest angular
    distance between two of them, enumerated over the pairs; by hand for 0.1, −0.1, π: 0.2."""
    from loctool.pipeline.beacons import _spread

    assert _spread(np.array([0.1, -0.1, np.pi])) == pytest.approx(0.2, rel=1e-12)
    rng = np.random.default_rng(7)
    for b in rng.uniform(-9.0, 9.0, (200, 3)):
        assert _spread(b) == pytest.approx(_smallest_gap(b), abs=1e-12), b


# --------------------------------------------------------------------------------------------
# global fix

_MAP3 = np.array([[0.0, 0.0], [6.0, 0.5], [2.0, 5.0]])


def test_global_fix_with_exactly_three_detections_and_three_beacons():
    """global_fix on a map of exactly three beacons seen from (2.5, 1.5, 0.3) with a lever
    arm: the three detections give the pose exactly."""
    from loctool.pipeline.beacons import BeaconConfig, global_fix

    pose, mount = np.array([2.5, 1.5, 0.3]), (0.2, -0.1, 0.4)
    rng, brg = _seen(pose, _MAP3, mount)
    got = global_fix(rng, brg, _MAP3, mount, BeaconConfig())
    assert got is not None
    np.testing.assert_allclose(got[0], pose, atol=1e-9)


def test_global_fix_goes_on_after_a_degenerate_triple():
    """global_fix where the first ordered triple of the map (beacons 0, 1, 2) is degenerate
    for the three bearings: beacons 3–5 lie along the directions under which q, a point on
    the circle through beacons 0–2, sees those, at other distances from the robot. Beacons
    3–5 are tried later and give the pose."""
    from loctool.pipeline.beacons import BeaconConfig, global_fix
    from loctool.pipeline.errors import DataError
    from loctool.pipeline.triangulation import total

    tri = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])      # circle: centre (2, 1.5), r 2.5
    q = np.array([2.0 + 2.5 * np.cos(4.0), 1.5 + 2.5 * np.sin(4.0)])
    d = tri - q
    u = d / np.hypot(d[:, 0], d[:, 1])[:, None]
    p = np.array([10.0, 8.0])
    beacons = np.vstack([tri, p + u * np.array([[2.0], [3.5], [5.0]])])
    pose, mount = np.array([10.0, 8.0, 0.0]), (0.0, 0.0, 0.0)
    rng, brg = _seen(pose, beacons[3:], mount)
    with pytest.raises(DataError):
        total(beacons[:3], brg)
    got = global_fix(rng, brg, beacons, mount, BeaconConfig())
    assert got is not None
    np.testing.assert_allclose(got[0], pose, atol=1e-9)


def test_global_fix_goes_on_after_a_triple_the_other_bearings_reject():
    """global_fix with a range gate of 100 m (every triple passes it) and four detections
    from (3, 2, 0.4): the first ordered triples fail the bearing gate of the fourth
    detection; the right one, later, gives the pose."""
    from loctool.pipeline.beacons import BeaconConfig, global_fix

    beacons = np.array([[0.0, 0.0], [9.0, 1.0], [7.0, 7.0], [-1.0, 5.0]])
    pose, mount = np.array([3.0, 2.0, 0.4]), (0.2, 0.1, 0.3)
    ids = [3, 2, 1, 0]
    rng, brg = _seen(pose, beacons[ids], mount)
    got = global_fix(rng, brg, beacons, mount, BeaconConfig(gate_range=100.0))
    assert got is not None
    np.testing.assert_allclose(got[0], pose, atol=1e-9)


def _best_by_enumeration(rng, brg, beacons, mount, gate_range, gate_bearing):
    """The robot pose global_fix should return, by enumeration with the linear resection:
    the three best-spread detections against every ordered triple of beacons; kept if every
    range is within the gate and every other detection within the bearing gate of some
    beacon; the least sum of squared range and bearing residuals wins. Also the runner-up's
    cost, to check the case is not a near tie."""
    t = _widest(list(brg))
    rest = [k for k in range(len(rng)) if k not in t]
    costs = []
    for ids in itertools.permutations(range(len(beacons)), 3):
        s = _resect(beacons[list(ids)], brg[t])
        z = beacons[list(ids), 0] + 1j * beacons[list(ids), 1] - complex(s[0], s[1])
        dr = np.abs(np.abs(z) - rng[t])
        if dr.max() > gate_range:
            continue
        all_z = beacons[:, 0] + 1j * beacons[:, 1] - complex(s[0], s[1])
        seen_at = np.angle(all_z * np.exp(-1j * s[2]))
        db = [min(abs(float(wrap(brg[k] - a))) for a in seen_at) for k in rest]
        if db and max(db) > gate_bearing:
            continue
        costs.append((float((dr ** 2).sum() + sum(v ** 2 for v in db)), _robot_of(s, mount)))
    costs.sort(key=lambda c: c[0])
    return costs[0][1], costs[0][0], costs[1][0]


@pytest.mark.parametrize("seed", [3, 7, 22, 37, 48, 49])
def test_global_fix_keeps_the_least_squares_triple(seed):
    """global_fix on random detections (4 or 5 of them, ranges and bearings unrelated to the
    map of four beacons) with gates so wide that every triple passes: the pose of the ordered
    triple with the least sum of squared range and bearing residuals, found by enumeration
    with the linear resection (not ToTal)."""
    from loctool.pipeline.beacons import BeaconConfig, global_fix

    r = np.random.default_rng(100 + seed)
    beacons = r.uniform(-5.0, 5.0, (4, 2))
    m = 4 + seed % 2
    rng, brg = r.uniform(1.0, 6.0, m), r.uniform(-np.pi, np.pi, m)
    mount = (0.1, -0.05, 0.2)
    want, best, second = _best_by_enumeration(rng, brg, beacons, mount, 50.0, 4.0)
    assert second - best > 1e-6 * (1.0 + best)
    got = global_fix(rng, brg, beacons, mount, BeaconConfig(gate_range=50.0, gate_bearing=4.0))
    assert got is not None
    np.testing.assert_allclose(got[0][:2], want[:2], atol=1e-8)
    assert abs(float(wrap(got[0][2] - want[2]))) < 1e-8


def test_global_fix_keeps_the_first_of_two_equally_good_triples():
    """A map symmetric under a half turn, (1, 0), (0, 2), (−1, 0), (0, −2), seen from the
    origin (beacons 0–2): triples (0, 1, 2) and (2, 3, 0) fit exactly (heading 0 and π, the
    same ranges); the first one tried, in the order of itertools.permutations, is kept."""
    from loctool.pipeline.beacons import BeaconConfig, global_fix

    beacons = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 0.0], [0.0, -2.0]])
    rng, brg = np.array([1.0, 2.0, 1.0]), np.array([0.0, np.pi / 2, np.pi])
    got = global_fix(rng, brg, beacons, (0.0, 0.0, 0.0), BeaconConfig())
    assert got is not None
    np.testing.assert_allclose(got[0], [0.0, 0.0, 0.0], atol=1e-12)


def test_first_fix_looks_at_200_scans_by_default():
    """first_fix over scans 0–199 with one detection each (no fix) and scan 200 with four
    exact ones: no fix among the first 200 scans (a DataError), scan 200 with 201."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, first_fix
    from loctool.pipeline.errors import DataError

    beacons = np.array([[0.0, 0.0], [9.0, 1.0], [7.0, 7.0], [-1.0, 5.0]])
    pose, mount = np.array([3.0, 2.0, 0.4]), (0.2, 0.1, 0.3)
    r, b = _seen(pose, beacons, mount)
    det = Detections(np.r_[np.arange(200), [200] * 4], np.r_[np.full(200, 3.0), r],
                     np.r_[np.zeros(200), b])
    with pytest.raises(DataError, match="--initial-pose"):
        first_fix(det, beacons, mount, BeaconConfig())
    k, got, _ = first_fix(det, beacons, mount, BeaconConfig(), max_scans=201)
    assert k == 200
    np.testing.assert_allclose(got, pose, atol=1e-9)


# --------------------------------------------------------------------------------------------
# triangulation runs


def _compose(a, d):
    """Pose a followed by the motion d (in a's frame), by complex numbers."""
    p = complex(a[0], a[1]) + complex(d[0], d[1]) * np.exp(1j * a[2])
    return np.array([p.real, p.imag, float(wrap(a[2] + d[2]))])


def test_triangulate_run_on_a_map_of_three_beacons_ignores_the_first_delta():
    """triangulate_run on a map of exactly three beacons: scan 0 has no detections, so its
    pose is x0 (deltas[0], the motion before the first scan, is not applied); scan 1 sees
    the three beacons and is fixed at the truth."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, triangulate_run

    mount = (0.2, -0.1, 0.4)
    x0 = np.array([2.0, 1.0, 0.2])
    deltas = np.array([[0.3, 0.2, 0.1], [0.5, 0.1, 0.1]])
    truth = _compose(x0, deltas[1])
    r, b = _seen(truth, _MAP3, mount)
    det = Detections(np.array([1, 1, 1]), r, b)
    poses, covs, fixed = triangulate_run(np.array([0, 1]) * S_, deltas, det, _MAP3, mount, x0,
                                         BeaconConfig())
    assert fixed.tolist() == [False, True]
    np.testing.assert_allclose(poses[0], x0, rtol=1e-12)
    np.testing.assert_allclose(poses[1], truth, atol=1e-9)
    assert np.isnan(covs[0]).all() and np.isfinite(covs[1]).all()


def test_triangulate_run_predicts_in_double_precision_from_a_single_precision_start():
    """triangulate_run from a float32 x0 without detections: the predictions are those of
    the float64 start (composed by complex numbers), to 1e-12."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, triangulate_run

    x0 = np.array([1.1, -0.7, 0.9], np.float32)
    deltas = np.array([[0.0, 0.0, 0.0], [0.5, 0.2, 0.3], [0.4, -0.1, -0.2]])
    empty = Detections(np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    poses, _, fixed = triangulate_run(np.arange(3) * S_, deltas, empty, _MAP3, (0, 0, 0), x0,
                                      BeaconConfig())
    want = [x0.astype(float)]
    for d in deltas[1:]:
        want.append(_compose(want[-1], d))
    assert not fixed.any()
    np.testing.assert_allclose(poses, want, rtol=1e-12, atol=1e-12)


def test_triangulate_run_needs_both_gates_for_an_association():
    """triangulate_run where the third detection has the right bearing but a range 1 m off
    (gate 0.5 m): two associations only, no fix; with the range right, a fix."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, triangulate_run

    mount = (0.0, 0.0, 0.0)
    x0 = np.array([2.0, 1.0, 0.2])
    r, b = _seen(x0, _MAP3, mount)
    args = (np.array([0]), np.zeros((1, 3)))
    far = Detections(np.zeros(3, np.int64), r + [0.0, 0.0, 1.0], b)
    _, _, fixed = triangulate_run(*args, far, _MAP3, mount, x0, BeaconConfig())
    assert fixed.tolist() == [False]
    _, _, fixed = triangulate_run(*args, Detections(np.zeros(3, np.int64), r, b), _MAP3, mount,
                                  x0, BeaconConfig())
    assert fixed.tolist() == [True]


_MAP5 = np.array([[0.0, 0.0], [9.0, 1.0], [7.0, 7.0], [-1.0, 5.0], [4.0, -3.0]])


def test_triangulate_run_takes_the_widest_trio_of_four():
    """triangulate_run where one scan sees four beacons (in the order 4, 0, 3, 1) with
    bearing errors of up to 0.02 rad: the fix is that of the three whose smallest pairwise
    bearing gap is largest (by enumeration), by the linear resection, with ToTal's
    covariance of those three bearings."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, triangulate_run
    from loctool.pipeline.triangulation import total_with_covariance

    mount = (0.2, 0.1, 0.3)
    pose = np.array([3.0, 2.0, 0.4])
    ids = [4, 0, 3, 1]
    r, b = _seen(pose, _MAP5[ids], mount)
    b = b + [0.02, -0.015, 0.01, -0.02]
    t = _widest(list(b))
    # the case is not one where the largest tuple of beacon ids happens to be the widest
    assert tuple(ids[i] for i in t) != max(itertools.combinations(ids, 3))
    cfg = BeaconConfig()
    poses, covs, fixed = triangulate_run(np.array([0]), np.zeros((1, 3)),
                                         Detections(np.zeros(4, np.int64), r, b), _MAP5,
                                         mount, pose, cfg)
    trio = [ids[i] for i in t]
    want = _robot_of(_resect(_MAP5[trio], b[t] + mount[2]) + [0.0, 0.0, mount[2]], mount)
    assert fixed.tolist() == [True]
    np.testing.assert_allclose(poses[0], want, atol=1e-9)
    _, P = total_with_covariance(_MAP5[trio], b[t] + mount[2], cfg.sigma_bearing)
    np.testing.assert_allclose(covs[0], P, rtol=1e-9)


def test_triangulate_run_keeps_the_prediction_on_the_beacon_circle():
    """triangulate_run with the sensor on the circle through the three beacons it sees
    (radius 2 about the origin, the robot at (−2, 0)): ToTal has no fix, the pose stays the
    prediction."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, triangulate_run

    beacons = np.array([[2.0, 0.0], [0.0, 2.0], [0.0, -2.0]])
    x0 = np.array([-2.0, 0.0, 0.0])
    r, b = _seen(x0, beacons, (0.0, 0.0, 0.0))
    poses, covs, fixed = triangulate_run(np.array([0]), np.zeros((1, 3)),
                                         Detections(np.zeros(3, np.int64), r, b), beacons,
                                         (0.0, 0.0, 0.0), x0, BeaconConfig())
    assert fixed.tolist() == [False]
    np.testing.assert_allclose(poses[0], x0, rtol=1e-12)
    assert np.isnan(covs).all()


def test_triangulate_run_recency_window_counts_from_the_start():
    """triangulate_run on scans at T0 + 0, 1, 5.5, 6.5 s (stamps of today's order): scans 0
    and 1 see nothing; scan 2's fix is 0.4 m from the prediction (more than max_jump 0.3) but
    5.5 s after the start, the last fix: accepted; scan 3's is 0.4 m off 1 s after that fix:
    rejected, the prediction kept."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, triangulate_run

    mount = (0.2, 0.1, 0.3)
    x0 = np.array([3.0, 2.0, 0.4])
    true_d = np.array([[0, 0, 0], [0.3, 0.0, 0.1], [0.3, 0.1, 0.0], [0.2, 0.0, -0.1]])
    truth = [x0]
    for d in true_d[1:]:
        truth.append(_compose(truth[-1], d))
    odo = true_d + [[0, 0, 0], [0.4, 0, 0], [0, 0, 0], [0.4, 0, 0]]
    scan, rng, brg = [], [], []
    for k in (2, 3):
        r, b = _seen(truth[k], _MAP5[:4], mount)
        scan += [k] * 4
        rng += list(r)
        brg += list(b)
    det = Detections(np.array(scan), np.array(rng), np.array(brg))
    stamps = T0_ + np.array([0, 10, 55, 65]) * (S_ // 10)
    poses, _, fixed = triangulate_run(stamps, odo, det, _MAP5[:4], mount, x0,
                                      BeaconConfig(max_jump=0.3))
    assert fixed.tolist() == [False, False, True, False]
    np.testing.assert_allclose(poses[2], truth[2], atol=1e-9)
    np.testing.assert_allclose(poses[3], _compose(truth[2], odo[3]), atol=1e-9)
    assert np.hypot(*(poses[3][:2] - truth[3][:2])) == pytest.approx(0.4, rel=1e-9)


def test_triangulate_run_does_not_depend_on_the_order_of_scans_in_the_detections():
    """triangulate_run on the same detections listed scan by scan and with the scans'
    blocks swapped (each scan's detections in the same order): the same poses and
    covariances. Scan 1 sees four beacons at sensor bearings 0, 1, 2, 3 rad exactly (every
    trio's smallest gap is 1 rad, a tie the detections' order breaks) among 16 detections
    far off any beacon; scan 0 has 20 such."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, triangulate_run

    mount = (0.0, 0.0, 0.0)
    x0 = np.array([1.0, 0.5, 0.3])
    brg4 = np.array([0.0, 1.0, 2.0, 3.0])
    dist = np.array([3.0, 4.0, 5.0, 6.0])
    beacons = np.column_stack([1.0 + dist * np.cos(0.3 + brg4), 0.5 + dist * np.sin(0.3 + brg4)])
    junk_r, junk_b = np.full(16, 40.0), np.linspace(-3.0, 3.0, 16)
    s1 = (np.ones(20, np.int64), np.r_[junk_r[:8], dist[[2, 0]], junk_r[8:], dist[[3, 1]]],
          np.r_[junk_b[:8], brg4[[2, 0]], junk_b[8:], brg4[[3, 1]]])
    s0 = (np.zeros(20, np.int64), np.full(20, 50.0), np.linspace(-2.0, 2.0, 20))
    deltas = np.zeros((2, 3))
    cfg = BeaconConfig()
    ordered = Detections(*(np.r_[a, b] for a, b in zip(s0, s1)))
    swapped = Detections(*(np.r_[b, a] for a, b in zip(s0, s1)))
    p1, c1, f1 = triangulate_run(np.arange(2) * S_, deltas, ordered, beacons, mount, x0, cfg)
    p2, c2, f2 = triangulate_run(np.arange(2) * S_, deltas, swapped, beacons, mount, x0, cfg)
    assert f1.tolist() == f2.tolist() == [False, True]
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(c1[1], c2[1])


def test_triangulate_run_keeps_the_first_of_two_equally_close_detections():
    """triangulate_run from the origin (heading 0, no lever arm) where beacon (2, 0), predicted
    at bearing 0 exactly, is detected twice, at +1/16 and −1/16 rad (both 1/16 off, exactly
    in floats): the first detection is kept, so the fix is the resection of bearings 1/16 and
    the exact ones of the other two beacons — not that of −1/16."""
    from loctool.pipeline.beacons import BeaconConfig, Detections, triangulate_run

    beacons = np.array([[2.0, 0.0], [0.0, 3.0], [-2.0, -2.0]])
    mount, x0 = (0.0, 0.0, 0.0), np.zeros(3)
    r, b = _seen(x0, beacons, mount)
    det = Detections(np.zeros(4, np.int64), np.array([r[0], r[1], r[0], r[2]]),
                     np.array([0.0625, b[1], -0.0625, b[2]]))
    poses, _, fixed = triangulate_run(np.array([0]), np.zeros((1, 3)), det, beacons, mount, x0,
                                      BeaconConfig(max_jump=10.0))
    first = _resect(beacons, np.array([0.0625, b[1], b[2]]))
    other = _resect(beacons, np.array([-0.0625, b[1], b[2]]))
    assert fixed.tolist() == [True] and np.hypot(*(first[:2] - other[:2])) > 0.01
    np.testing.assert_allclose(poses[0], first, atol=1e-9)
