"""Line extraction checked against the simulated office's walls, and on real CARMEN scans."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from loctool.pipeline.lines import LinesConfig, lines_of_ranges, score_lines
from loctool.pipeline.robot import RobotProfile
from loctool.pipeline.simulate import SimulateConfig, raycast, simulate_run
from loctool.pipeline.worlds import office

REPO = Path(__file__).resolve().parents[2]


def _visible_walls(world, sensor, beam, cfg_lines: LinesConfig, range_max: float):
    """Walls a scan sees along enough consecutive, jump-free beams to expect a line."""
    ang = sensor[:, 2:3] + beam[None, :]
    r, _, ids = raycast(world, sensor[:, :2], ang, range_max, return_ids=True)
    out = []
    for k in range(len(sensor)):
        vis = set()
        rr, idk = r[k], ids[k]
        jump = np.zeros(rr.size, bool)
        with np.errstate(invalid="ignore"):
            jump[1:] = np.abs(np.diff(rr)) > cfg_lines.discontinuity + 0.05 * np.fmin(rr[1:],
                                                                                       rr[:-1])
        for w in np.unique(idk[idk >= 0]):
            on = idk == w
            start = on & ~np.concatenate([[False], on[:-1] & ~jump[1:]])
            run_id = np.cumsum(start) * on
            if not on.any():
                continue
            counts = np.bincount(run_id[on])
            best = int(np.argmax(counts))
            beams = np.nonzero(run_id == best)[0]
            if beams.size < cfg_lines.min_points + 2:
                continue
            a, b = beams[0], beams[-1]
            pa = rr[a] * np.array([np.cos(beam[a]), np.sin(beam[a])])
            pb = rr[b] * np.array([np.cos(beam[b]), np.sin(beam[b])])
            if np.hypot(*(pb - pa)) >= cfg_lines.min_length + 0.1:
                vis.add(int(w))
        out.append(vis)
    return out


@pytest.fixture(scope="module")
def office_scans():
    sc = office()
    cfg = SimulateConfig()  # 360 beams, sigma_rho = 1 cm
    robot = RobotProfile()
    run = simulate_run(sc.world, sc.runs[0], cfg, robot, np.random.default_rng(0))
    p = run.true_pose[run.scan_idx]
    m = robot.laser
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    sensor = np.stack([p[:, 0] + c * m.x - s * m.y, p[:, 1] + s * m.x + c * m.y,
                       p[:, 2] + m.yaw], axis=1)
    beam = run.angle_min + run.angle_increment * np.arange(run.ranges.shape[1])
    return sc.world, run, sensor, beam, cfg.laser.range_max


@pytest.mark.slow
@pytest.mark.parametrize("extractor, min_pr", [("split_and_merge", 0.95), ("ransac", 0.95),
                                               ("incremental", 0.95)])
def test_lines_match_the_walls(office_scans, extractor, min_pr):
    world, run, sensor, beam, rmax = office_scans
    cfg = LinesConfig(extractor=extractor)
    L = lines_of_ranges(run.ranges, np.broadcast_to(beam, run.ranges.shape),
                        np.full(len(sensor), rmax), cfg, np.random.default_rng(1))
    score = score_lines(L, world.segments, sensor, _visible_walls(world, sensor, beam, cfg, rmax))
    assert score.precision >= min_pr and score.recall >= min_pr, score
    assert math.degrees(score.mean_abs_alpha_error_rad) < 0.5
    assert score.mean_abs_r_error_m < 0.01
    # consistent covariance: the matched lines' mean NEES inside the 95% chi2(2) interval,
    # and close to its expectation 2
    lo, hi = chi2.ppf([0.025, 0.975], 2)
    assert lo < score.nees.mean() < hi
    assert 1.5 < score.nees.mean() < 2.6


def test_covariance_matches_monte_carlo():
    """The propagated (α, r) covariance equals the spread over noisy re-draws of one wall."""
    cfg = LinesConfig(sigma_range=0.01, min_length=0.0)
    ang = np.linspace(-0.6, 0.4, 60)
    true_r = 3.0 / np.cos(ang - 0.2)        # a wall at alpha 0.2, r 3
    rng = np.random.default_rng(4)
    R = true_r[None, :] + 0.01 * rng.standard_normal((4000, ang.size))
    L = lines_of_ranges(R, np.broadcast_to(ang, R.shape), np.full(4000, 20.0), cfg)
    # a 4-sigma point now and then splits the wall, and the 3-sigma trim drops an end point
    single = np.bincount(L.scan, minlength=4000)[L.scan] == 1
    whole = single & (L.n_points >= 55)
    assert whole.sum() >= 0.97 * 4000
    emp = np.cov(np.stack([L.alpha[whole], L.r[whole]]))
    pred = L.cov[whole].mean(axis=0)
    np.testing.assert_allclose(emp, pred, rtol=0.1, atol=1e-9)
    assert np.mean(L.alpha[whole]) == pytest.approx(0.2, abs=1e-3)
    assert np.mean(L.r[whole]) == pytest.approx(3.0, abs=1e-3)


def test_canonical_form_and_invalid_beams():
    cfg = LinesConfig(min_length=0.0)
    ang = np.linspace(np.pi - 0.5, np.pi + 0.5, 50)
    r = 2.0 / np.cos(ang - np.pi)           # a wall behind the laser: alpha = pi
    r[10] = np.nan                          # invalid beams split, never join a fit
    r[30] = np.inf
    L = lines_of_ranges(r[None, :], ang[None, :], np.array([10.0]), cfg)
    assert np.all(L.r >= 0) and np.all((L.alpha > -np.pi) & (L.alpha <= np.pi))
    assert np.allclose(np.abs(L.alpha), np.pi, atol=1e-6) and np.allclose(L.r, 2.0)
    assert L.n_points.sum() <= 48


@pytest.mark.slow
@pytest.mark.parametrize("extractor", ["split_and_merge", "incremental", "ransac"])
def test_intel_every_scan_every_extractor(loctool, shared_data, tmp_path, extractor):
    import json

    out = tmp_path / extractor
    r = loctool("lines", shared_data / "carmen/intel.clf.bz2", "-o", out, "--set",
                f"lines.extractor={extractor}", "--set", "lines.sigma_range=0.02")
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 13631 and m["lines_per_scan"] > 2
    header = (out / "lines.csv").read_text().splitlines()[0]
    assert header == "stamp_ns,alpha,r,cov_aa,cov_ar,cov_rr,x0,y0,x1,y1,n_points"


def test_lines_command_on_a_simulated_log(loctool, tmp_path):
    import csv

    from tests.logs_helpers import simulate

    log = simulate(tmp_path, "mcap")
    out = tmp_path / "lines"
    assert loctool("lines", log, "-o", out).code == 0
    rows = list(csv.DictReader(open(out / "lines.csv")))
    assert rows and all(float(r["r"]) >= 0 for r in rows)
    assert (out / "lines.png").stat().st_size > 10_000


def test_line_map_from_ground_truth_matches_the_world(loctool, tmp_path):
    """build-map --type lines on the bundled office sample reproduces the world's walls."""
    import yaml

    from loctool.formats.maps import read_line_map
    from loctool.formats.worldio import read_world
    from loctool.pipeline.lines import Lines

    sample = REPO / "samples/office/run_000"
    out = tmp_path / "map"
    r = loctool("build-map", sample / "log.mcap", "--type", "lines", "-o", out)
    assert r.code == 0, r
    m, cred, frame = read_line_map(out / "map_lines.yaml")
    assert frame == "map" and len(m) > 10 and np.all(cred >= 0.5)
    doc = yaml.safe_load((out / "map_lines.yaml").read_text())
    assert doc["format_version"] == 1 and {"alpha", "r", "p0", "p1", "cov", "credibility"} <= \
        set(doc["lines"][0])
    world = read_world(REPO / "samples/office/world.yaml")
    # walls the run saw well enough (from the true poses of its scans)
    truth = yaml.safe_load((sample / "truth.yaml").read_text())
    from loctool.formats import load_dataset
    from loctool.pipeline.geometry import quat_to_yaw

    ds = load_dataset(sample / "log.mcap")
    gt, scans = ds.require("ground_truth"), ds.require("scan")
    idx = np.searchsorted(gt.stamps, scans.stamps).clip(0, len(gt) - 1)
    pos = np.array(gt["position"])[idx]
    yaw = quat_to_yaw(np.array(gt["orientation"])[idx])
    sensor = np.stack([pos[:, 0] + 0.1 * np.cos(yaw), pos[:, 1] + 0.1 * np.sin(yaw), yaw], 1)
    beam = scans.scan(0).angles
    seen = set().union(*_visible_walls(world, sensor, beam, LinesConfig(),
                                       truth["laser"]["range_max"]))
    as_lines = Lines(np.zeros(len(m), np.int64), m.alpha, m.r, m.cov, m.p0, m.p1,
                     np.zeros(len(m), np.int64))
    score = score_lines(as_lines, world.segments, np.zeros((1, 3)), [seen])
    assert score.precision >= 0.95 and score.recall >= 0.95, score
    assert math.degrees(score.mean_abs_alpha_error_rad) < 0.5
    assert score.mean_abs_r_error_m < 0.01


def test_credibility_drops_features_that_disappear():
    """A wall seen at first and then missed again and again loses its credibility."""
    from loctool.pipeline.linemap import LineMapConfig, build_line_map
    from loctool.pipeline.lines import Lines

    cfg = LineMapConfig()
    n = 12
    # one wall at x = 3 (alpha 0, r 3), seen in the first 3 scans, absent afterwards
    seen = np.arange(3)
    L = Lines(seen, np.zeros(3), np.full(3, 3.0), np.tile(np.diag([1e-5, 1e-5]), (3, 1, 1)),
              np.tile([3.0, -1.0], (3, 1)), np.tile([3.0, 1.0], (3, 1)), np.full(3, 20))
    poses = np.zeros((n, 3))
    ang = np.linspace(-1.0, 1.0, 101)
    ranges = [(ang, np.full(ang.size, 10.0))] * n   # nothing in front of it: it should show
    m, cred = build_line_map(L, poses, ranges, cfg)
    assert len(m) == 1 and m.n_s[0] == 3 and m.n_u[0] == n - 3
    assert cred[0] < cfg.min_credibility
    # the chapter's c = 1 − exp(−(n_s/a − n_u/b)) for n_s = 3, n_u = 9, a = b = 2
    assert cred[0] == pytest.approx(1 - math.exp(-(3 / 2 - 9 / 2)), rel=1e-12)
    m2, cred2 = build_line_map(L, poses[:3], ranges[:3], cfg)
    assert cred2[0] > 0.7  # seen every time it could be
    assert cred2[0] == pytest.approx(1 - math.exp(-3 / 2), rel=1e-12)
    # a ≠ b: each count divided by its own constant
    odd = LineMapConfig(credibility_a=1.5, credibility_b=4.0)
    _, cred3 = build_line_map(L, poses, ranges, odd)
    assert cred3[0] == pytest.approx(1 - math.exp(-(3 / 1.5 - 9 / 4.0)), rel=1e-12)
    assert m.credibility(4.0, 1.5)[0] == pytest.approx(1 - math.exp(-(3 / 4.0 - 9 / 1.5)),
                                                       rel=1e-12)


def test_lines_stage_keeps_the_csv_bytes(tmp_path):
    """lines.csv comes from the stage's Table through the one CSV writer, byte for byte what
    the command's own loop wrote ("%.9g" numbers, integer stamps and counts, "\\n" rows)."""
    from loctool.formats import load_dataset
    from loctool.formats.results import write_table
    from loctool.pipeline.features import extract_lines

    ds = load_dataset(REPO / "samples/office/run_000/log.mcap")
    res = extract_lines(ds, LinesConfig(), np.random.default_rng(0))
    write_table(tmp_path / "lines.csv", res.tables["lines.csv"])
    scans = ds.require("scan")
    L = res.tables["lines.csv"].columns
    n = res.metrics["lines"]
    assert n > 100 and res.metrics["scans"] == len(scans)
    old = ["stamp_ns,alpha,r,cov_aa,cov_ar,cov_rr,x0,y0,x1,y1,n_points\n"]
    for k in range(n):
        row = [L[c][k] for c in ("alpha", "r", "cov_aa", "cov_ar", "cov_rr", "x0", "y0",
                                 "x1", "y1")]
        old.append(f"{int(L['stamp_ns'][k])}," + ",".join(f"{v:.9g}" for v in row)
                   + f",{int(L['n_points'][k])}\n")
    assert (tmp_path / "lines.csv").read_bytes() == "".join(old).encode()
    assert res.figures["lines.png"].kind == "lines" and len(res.figures["lines.png"].args[
        "scans"]) == 4


def test_lines_progress_ticks_every_scan(progress_log):
    """lines_of_scans ticks the progress bar per batch until every scan is counted."""

    from loctool.formats import load_dataset
    from loctool.pipeline.lines import lines_of_scans

    ticks = progress_log.ticks
    scans = load_dataset(REPO / "samples/office/run_000/log.mcap").require("scan")
    L = lines_of_scans(scans, LinesConfig(), batch=100, progress=progress_log)
    assert {t[0] for t in ticks} == {"lines"} and ticks[0][1] == len(scans)
    assert sum(t[2] for t in ticks) == len(scans) and ticks[-1][3]["lines"] == len(L)


# ---------------------------------------------------------------------------------------
# the fit, the extractors and the scoring on hand-placed points (yardsticks: numpy's eigh
# total least squares, central differences, hand arithmetic)

def _tls(px, py):
    """(α, r) of the total-least-squares line by numpy.linalg.eigh: the normal is the
    scatter matrix's eigenvector of the smallest eigenvalue, turned so that r ≥ 0."""
    P = np.stack([px, py], axis=1)
    m = P.mean(axis=0)
    _, V = np.linalg.eigh((P - m).T @ (P - m))
    nrm = V[:, 0] if m @ V[:, 0] >= 0 else -V[:, 0]
    return math.atan2(nrm[1], nrm[0]), float(m @ nrm), nrm


#: walls (α, r) in every quadrant, α = ±π and r small among them, each seen at 9–14 bearings
_WALLS = [(0.3, 2.0), (math.pi - 0.05, 1.5), (-2.5, 3.0), (1.2, 0.4), (-math.pi / 2, 2.0),
          (math.pi, 2.5)]


def _wall_points(rng):
    """Noisy points of each wall of _WALLS: flat x, y, bearings, ranges, and the wall of each
    point (sorted)."""
    th, rho, sid = [], [], []
    for k, (a, r) in enumerate(_WALLS):
        t = a + np.linspace(-0.6, 0.5, 9 + k)
        th.append(t)
        rho.append(r / np.cos(t - a) + 0.01 * rng.standard_normal(t.size))
        sid.append(np.full(t.size, k))
    th, rho, sid = map(np.concatenate, (th, rho, sid))
    return rho * np.cos(th), rho * np.sin(th), th, rho, sid


def test_fit_is_numpy_total_least_squares():
    """_fit_points' (α, r) of six noisy walls at once, in every quadrant and through the
    α = ±π cut, equal eigh's TLS line in canonical form (r ≥ 0, α in (−π, π]); its end
    points are the first and last listed points projected onto that line."""
    from loctool.pipeline.lines import _fit_points
    from tests.oracles import wrap

    x, y, th, _, sid = _wall_points(np.random.default_rng(7))
    idx = np.arange(x.size)
    perm = np.concatenate([np.random.default_rng(1).permutation(np.nonzero(sid == k)[0])
                           for k in range(len(_WALLS))])        # any order within a line
    alpha, r, cov, p0, p1 = _fit_points(x, y, th, perm, sid, len(_WALLS), LinesConfig())
    assert np.all(r >= 0) and np.all((alpha > -np.pi) & (alpha <= np.pi))
    for k in range(len(_WALLS)):
        on = idx[sid == k]
        a_k, r_k, nrm = _tls(x[on], y[on])
        assert wrap(alpha[k] - a_k) == pytest.approx(0.0, abs=1e-12)
        assert r[k] == pytest.approx(r_k, rel=1e-12)
        assert abs(wrap(alpha[k] - _WALLS[k][0])) < 0.05          # near the true wall
        first, last = perm[sid == k][[0, -1]]
        for got, i in ((p0[k], first), (p1[k], last)):
            p = np.array([x[i], y[i]])
            np.testing.assert_allclose(got, p - (p @ nrm - r_k) * nrm, rtol=1e-12, atol=1e-12)
    assert cov.shape == (len(_WALLS), 2, 2)


def test_fit_of_exact_points_hand_values():
    """Points exactly on x = 3 give α = 0, r = 3; on y = −2, α = −π/2, r = 2; and on the line
    through (0, 1) and (1, 0), α = π/4, r = 1/√2 — each to machine precision; the end points
    are the first and last point themselves."""
    from loctool.pipeline.lines import _fit_points

    x = np.array([3.0, 3.0, 3.0, 3.0, -1.0, 0.5, 2.0, 0.0, 0.25, 0.5, 1.0])
    y = np.array([-1.0, 0.0, 0.5, 2.0, -2.0, -2.0, -2.0, 1.0, 0.75, 0.5, 0.0])
    sid = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2])
    th = np.arctan2(y, x)
    alpha, r, _, p0, p1 = _fit_points(x, y, th, np.arange(11), sid, 3, LinesConfig())
    np.testing.assert_allclose(alpha, [0.0, -np.pi / 2, np.pi / 4], atol=1e-15)
    np.testing.assert_allclose(r, [3.0, 2.0, 1 / math.sqrt(2)], rtol=1e-15)
    np.testing.assert_allclose(p0, [[3.0, -1.0], [-1.0, -2.0], [0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(p1, [[3.0, 2.0], [2.0, -2.0], [1.0, 0.0]], atol=1e-15)


@pytest.mark.parametrize("sigma_bearing", [0.0, 0.003])
def test_fit_covariance_is_the_central_difference_jacobian(sigma_bearing):
    """The (α, r) covariance of each wall equals J diag(σ_ρ²) Jᵀ (+ σ_θ² of the bearing
    Jacobian) with J the central differences of the fitted (α, r) in each point's range
    and bearing — the canonical form's flips (α ± π, −r) included."""
    from loctool.pipeline.lines import _fit_points
    from tests.oracles import central

    x, y, th, rho, sid = _wall_points(np.random.default_rng(3))
    cfg = LinesConfig(sigma_range=0.02, sigma_bearing=sigma_bearing)
    idx, nseg = np.arange(x.size), len(_WALLS)

    def fit(rh, tt):
        a, r, *_ = _fit_points(rh * np.cos(tt), rh * np.sin(tt), tt, idx, sid, nseg, cfg)
        return np.stack([a, r], axis=1)

    J_rho = central(lambda q: fit(q, th), rho, angle=0)       # (S, 2, N)
    J_th = central(lambda q: fit(rho, q), th, angle=0)
    want = 0.02 ** 2 * J_rho @ J_rho.transpose(0, 2, 1) \
        + sigma_bearing ** 2 * J_th @ J_th.transpose(0, 2, 1)
    _, _, cov, _, _ = _fit_points(x, y, th, idx, sid, nseg, cfg)
    np.testing.assert_allclose(cov, want, rtol=1e-6, atol=1e-16)


def test_segment_bounds_hand_case():
    """Runs of valid beams without a jump: a jump counts when it exceeds discontinuity + 5%
    of the nearer range (2 → 2.26 m: 0.26 > 0.15 + 0.1; 3 → 3.24 m: 0.24 < 0.15 + 0.15),
    NaN and zero beams break a run, runs shorter than min_points are dropped; start/stop
    are flat indices of the (B·n) beams."""
    from loctool.pipeline.lines import _segment_bounds

    R = np.array([[2.0, 2.0, 2.0, 2.0, 2.26, 2.26, 2.26, np.nan, 1, 1, 1, 1],
                  [3.0, 3.0, 3.0, 3.0, 3.0, 0.0, 3.0, 3.0, 3.0, 3.24, 3.24, 3.24],
                  [1.0, 1.0, np.nan, 1.0, 1.0, 1.0, 1.3, 1.3, 2.0, 2.0, 2.0, 2.0]])
    valid = np.isfinite(R) & (R > 0)
    scan, start, stop = _segment_bounds(R, np.zeros_like(R), valid, LinesConfig(min_points=3))
    # row 2: [0, 2) too short, 1.0 → 1.3 is 0.3 > 0.15 + 0.05, 1.3 → 2.0 a jump too
    np.testing.assert_array_equal(scan, [0, 0, 0, 1, 1, 2, 2])
    np.testing.assert_array_equal(start, [0, 4, 8, 12, 18, 27, 32])
    np.testing.assert_array_equal(stop, [4, 7, 12, 17, 24, 30, 36])
    s4 = _segment_bounds(R, np.zeros_like(R), valid, LinesConfig(min_points=4))
    np.testing.assert_array_equal(s4[1], [0, 8, 12, 18, 32])     # runs of 3 dropped


def _corner():
    """Twenty points on two walls meeting at (9, 0): y = 0 for x = 0..9 (points 0–9), then
    x = 9 for y = 1..10 (points 10–19)."""
    x = np.concatenate([np.arange(10.0), np.full(10, 9.0)])
    y = np.concatenate([np.zeros(10), np.arange(1.0, 11.0)])
    return x, y


def test_split_and_merge_hand_cases():
    """Split-and-merge splits a corner at its farthest point from the chord (the corner
    point (9, 0), which opens the second run); of two farthest points the first wins
    ((1, 1) and (2, 1) are both 1 from the chord y = 0 of (0,0)…(3,0)); a segment shorter
    than min_points + 2 is not split, however far its points are from the chord."""
    from loctool.pipeline.lines import _split_and_merge

    x, y = _corner()
    one = np.array([0]), np.array([20])
    s, e = _split_and_merge(x, y, *one, LinesConfig(min_points=4, split_distance=0.04))
    assert sorted(zip(s.tolist(), e.tolist())) == [(0, 9), (9, 20)]
    # split distance: the corner is 9·10/√181 = 6.69 m from the chord (0,0)–(9,10)
    s, e = _split_and_merge(x, y, *one, LinesConfig(min_points=4, split_distance=6.6))
    assert sorted(zip(s.tolist(), e.tolist())) == [(0, 9), (9, 20)]
    s, e = _split_and_merge(x, y, *one, LinesConfig(min_points=4, split_distance=6.7))
    assert sorted(zip(s.tolist(), e.tolist())) == [(0, 20)]
    tx, ty = np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.0, 1.0, 1.0, 0.0])
    s, e = _split_and_merge(tx, ty, np.array([0]), np.array([4]),
                            LinesConfig(min_points=2, split_distance=0.5))
    assert sorted(zip(s.tolist(), e.tolist())) == [(0, 1), (1, 4)]
    # 4 points, min_points 3: 4 < 3 + 2, kept whole; 5 points (one more on y = 0) split
    s, e = _split_and_merge(tx, ty, np.array([0]), np.array([4]),
                            LinesConfig(min_points=3, split_distance=0.5))
    assert (s.tolist(), e.tolist()) == ([0], [4])
    fx, fy = np.append(tx, 4.0), np.append(ty, -1.0)      # chord (0,0)–(4,−1)
    s, e = _split_and_merge(fx, fy, np.array([0]), np.array([5]),
                            LinesConfig(min_points=3, split_distance=0.5))
    assert sorted(zip(s.tolist(), e.tolist())) == [(0, 2), (2, 5)]


def test_split_and_merge_many_segments_at_once():
    """Segments of several scans split together give the runs each gives alone."""
    from loctool.pipeline.lines import _split_and_merge

    x, y = _corner()
    X, Y = np.concatenate([x, x[::-1], x]), np.concatenate([y, y[::-1] + 1, -y])
    starts, stops = np.array([0, 20, 43]), np.array([20, 40, 57])
    cfg = LinesConfig(min_points=4, split_distance=0.04)
    s, e = _split_and_merge(X, Y, starts, stops, cfg)
    alone = []
    for a, b in zip(starts, stops):
        sa, ea = _split_and_merge(X, Y, np.array([a]), np.array([b]), cfg)
        alone += list(zip(sa.tolist(), ea.tolist()))
    assert sorted(zip(s.tolist(), e.tolist())) == sorted(alone)
    assert sorted(alone)[:2] == [(0, 9), (9, 20)] and (20, 30) in alone and (30, 40) in alone


def _incremental_brute(x, y, s0, e0, m, rms):
    """Line tracking by brute force: from s, grow e one point at a time while eigh's TLS
    residual RMS √(λ_min/n) of [s, e) stays ≤ rms; at least m points per run."""
    out = []
    s = s0
    while e0 - s >= m:
        end = s + m
        for e in range(s + m, e0 + 1):
            P = np.stack([x[s:e], y[s:e]], axis=1)
            lam = np.linalg.eigvalsh(np.cov(P.T, bias=True))[0]
            if math.sqrt(max(lam, 0.0)) > rms:
                break
            end = e
        out.append((s, end))
        s = end
    return out


def test_incremental_hand_and_brute_force():
    """Incremental line tracking: the corner's first run stops before the first point off
    y = 0 (the corner point (9, 0) still on it), the second takes the rest; on a noisy
    polyline of five walls it gives the runs of a brute-force grower by eigh; a start whose
    first min_points points are no line already still emits them as one run."""
    from loctool.pipeline.lines import _incremental

    x, y = _corner()
    cfg = LinesConfig(min_points=4, incremental_rms=0.02)
    s, e = _incremental(x, y, np.array([0]), np.array([20]), cfg)
    assert list(zip(s.tolist(), e.tolist())) == [(0, 10), (10, 20)]
    # exactly min_points left after the first run: they are the last run
    s, e = _incremental(x, y, np.array([0]), np.array([14]), cfg)
    assert list(zip(s.tolist(), e.tolist())) == [(0, 10), (10, 14)]
    rng = np.random.default_rng(5)
    corners = np.array([[0, 0], [3, 0.5], [3.5, 3], [1, 4], [-1, 2.5], [-1.2, 0.5]])
    pts = np.concatenate([a + np.linspace(0, 1, 23)[:-1, None] * (b - a)
                          for a, b in zip(corners[:-1], corners[1:])])
    pts += 0.005 * rng.standard_normal(pts.shape)
    px, py = pts[:, 0], pts[:, 1]
    starts, stops = np.array([0, 40]), np.array([37, 110])
    for m, rms in ((4, 0.02), (6, 0.05), (3, 0.004)):
        s, e = _incremental(px, py, starts, stops, LinesConfig(min_points=m, incremental_rms=rms))
        want = _incremental_brute(px, py, 0, 37, m, rms) + _incremental_brute(px, py, 40, 110,
                                                                              m, rms)
        assert list(zip(s.tolist(), e.tolist())) == want, (m, rms)
    # a zigzag start: [0, 4) is already off any line by more than 2 cm
    zx, zy = np.arange(12.0), np.array([0.0, 0.3, -0.3, 0.3] + [0.0] * 8)
    s, e = _incremental(zx, zy, np.array([0]), np.array([12]), cfg)
    assert list(zip(s.tolist(), e.tolist())) == [(0, 4), (4, 12)]


def test_ransac_hand_cases():
    """RANSAC on points of y = 0 claims the longest contiguous run of inliers (distance
    below ransac_inlier) and searches the rest again: an outlier 10 cm off at point 12 splits
    x = 0..19 into [0, 12) and [13, 20); 2 cm off it is an inlier and the run is whole; the
    corner gives its two walls, the corner point to the longer (x = 9, 11 points)."""
    from loctool.pipeline.lines import _ransac

    cfg = LinesConfig(min_points=4, ransac_inlier=0.03)
    x, y = np.arange(20.0), np.zeros(20)
    one = np.array([0]), np.array([20])
    for off, want in ((0.1, [(0, 12), (13, 20)]), (0.02, [(0, 20)])):
        y[12] = off
        s, e = _ransac(x, y, *one, cfg, np.random.default_rng(2))
        assert sorted(zip(s.tolist(), e.tolist())) == want, off
    cx, cy = _corner()
    s, e = _ransac(cx, cy, *one, cfg, np.random.default_rng(2))
    assert sorted(zip(s.tolist(), e.tolist())) == [(0, 9), (9, 20)]
    # a run shorter than min_points is never claimed
    s, e = _ransac(cx, cy, *one, LinesConfig(min_points=11), np.random.default_rng(2))
    assert list(zip(s.tolist(), e.tolist())) == [(9, 20)]
    s, e = _ransac(cx, cy, *one, LinesConfig(min_points=12), np.random.default_rng(2))
    assert s.size == 0 and e.size == 0
    # a segment of exactly min_points collinear points is one line
    s, e = _ransac(x, np.zeros(20), np.array([3]), np.array([7]), cfg, np.random.default_rng(2))
    assert list(zip(s.tolist(), e.tolist())) == [(3, 7)]
    # one sample: a pair of two points finds the line; a pair drawing one point twice (the
    # generator's first two draws with seed 11) is no sample, and nothing is found
    one_sample = LinesConfig(min_points=4, ransac_iterations=1)
    s, e = _ransac(x, np.zeros(20), *one, one_sample, np.random.default_rng(2))
    assert list(zip(s.tolist(), e.tolist())) == [(0, 20)]
    s, e = _ransac(x, np.zeros(20), *one, one_sample, np.random.default_rng(11))
    assert s.size == 0
    # ... and the next segment is still searched: [10, 20) (searched first) draws 11 twice
    s, e = _ransac(x, np.zeros(20), np.array([0, 10]), np.array([10, 20]), one_sample,
                   np.random.default_rng(11))
    assert list(zip(s.tolist(), e.tolist())) == [(0, 10)]
    # the longest run is claimed wherever it lies: an outlier at point 3 leaves [0, 3), too
    # short, and [4, 20); at point 16, [0, 16) and [17, 20)
    for k, want in ((3, [(4, 20)]), (16, [(0, 16)])):
        yk = np.zeros(20)
        yk[k] = 0.1
        s, e = _ransac(x, yk, *one, cfg, np.random.default_rng(2))
        assert sorted(zip(s.tolist(), e.tolist())) == want, k
    # a slanted wall (direction 0.4 rad), an outlier 10 cm off its normal at point 12
    t = np.arange(20.0)
    px, py = t * math.cos(0.4), t * math.sin(0.4)
    px[12] -= 0.1 * math.sin(0.4)
    py[12] += 0.1 * math.cos(0.4)
    s, e = _ransac(px, py, *one, cfg, np.random.default_rng(2))
    assert sorted(zip(s.tolist(), e.tolist())) == [(0, 12), (13, 20)]
    # a segment without any line (a zigzag, searched first) does not end the search
    zx = np.concatenate([x, 20.0 + np.arange(6.0)])
    zy = np.concatenate([np.zeros(20), 0.5 * (-1.0) ** np.arange(6)])
    s, e = _ransac(zx, zy, np.array([0, 20]), np.array([20, 26]), cfg, np.random.default_rng(2))
    assert list(zip(s.tolist(), e.tolist())) == [(0, 20)]


def test_trim_drops_end_points_beyond_three_sigma():
    """_trim on x = 3 (201 points, σ_ρ 1 cm): the first point 3.4 cm off (3.3 cm from the
    fit) goes, the last 2.7 cm off stays (3σ = 3 cm; 3.45 cm with σ_ρ 1.15 cm: both stay);
    four points 20 cm off at the start go one per pass, three passes by default; a segment
    trimmed below min_points is dropped."""
    from loctool.pipeline.lines import _trim

    y = np.linspace(-1.5, 1.5, 201)
    x = np.full(201, 3.0)
    x[0] += 0.034
    x[-1] -= 0.027
    args = np.arctan2(y, x), np.hypot(x, y), np.array([0]), np.array([201])
    s, e = _trim(x, y, *args, LinesConfig(sigma_range=0.01, min_points=5))
    assert (s.tolist(), e.tolist()) == ([1], [201])
    s, e = _trim(x, y, *args, LinesConfig(sigma_range=0.0115, min_points=5))
    assert (s.tolist(), e.tolist()) == ([0], [201])               # 3.45 cm tolerance
    x = np.full(201, 3.0)
    x[:4] += 0.2
    args = np.arctan2(y, x), np.hypot(x, y), np.array([0]), np.array([201])
    s, e = _trim(x, y, *args, LinesConfig(sigma_range=0.01, min_points=5))
    assert (s.tolist(), e.tolist()) == ([3], [201])
    s, e = _trim(x, y, *args, LinesConfig(sigma_range=0.01, min_points=5), passes=4)
    assert (s.tolist(), e.tolist()) == ([4], [201])
    # three cuts leave 198 points: kept with min_points 198, dropped with 199
    s, e = _trim(x, y, *args, LinesConfig(sigma_range=0.01, min_points=198))
    assert (s.tolist(), e.tolist()) == ([3], [201])
    s, e = _trim(x, y, *args, LinesConfig(sigma_range=0.01, min_points=199))
    assert (s.tolist(), e.tolist()) == ([], [])


def test_merge_chi2_gap_and_scan_hand_case():
    """_merge sorts the segments by (scan, start) and joins neighbours of one scan whose
    (α, r) difference d has dᵀ(P₁+P₂)⁻¹d below χ²₂(0.99) = −2 ln 0.01 = 9.2103 and whose
    facing ends are closer than merge_gap. By hand, every P = 10⁻⁴ I unless said:
    0→1: d = (0.002 across ±π, 0.0424), m² = (4e-6 + 1.79776e-3)/2e-4 = 9.009: join;
    1→2: d = 0 but a 0.6 m gap: apart (joined with merge_gap 0.7);
    2→3: d = 0, gap 0.1 m, another scan: apart;
    3→4: P = 10⁻⁴[[1, ½], [½, 1]], d = (0.03, 0.04), m² = (1e4/3)(2·9e-4 − 2·1.2e-3 +
    2·16e-4) = 8.667: join (12.5 without the correlation);
    4→5: P₅ = 10⁻⁴ I, d = (0, 0.0436), m² = 0.0436² · 2/3.75e-4 = 10.14: apart."""
    from loctool.pipeline.lines import _merge

    x, y = 0.1 * np.arange(65.0), np.zeros(65)
    s = np.array([0, 10, 25, 35, 45, 55])
    sc = np.array([0, 0, 0, 1, 1, 1])
    a0 = -math.pi + 0.001
    alpha = np.array([math.pi - 0.001, a0, a0, a0, a0 + 0.03, a0 + 0.03])
    r = np.array([3.0, 3.0424, 3.0424, 3.0424, 3.0824, 3.0824 + 0.0436])
    cov = np.tile(np.eye(2) * 1e-4, (6, 1, 1))
    cov[3:5] = [[1e-4, 0.5e-4], [0.5e-4, 1e-4]]
    perm = np.array([4, 1, 5, 0, 3, 2])                      # any order in
    args = alpha[perm], r[perm], cov[perm], sc[perm], s[perm], s[perm] + 10
    ms, me, group = _merge(*args, LinesConfig(), x, y)
    np.testing.assert_array_equal(ms, s)
    np.testing.assert_array_equal(me, s + 10)
    np.testing.assert_array_equal(group, [0, 0, 1, 2, 2, 3])
    _, _, group = _merge(*args, LinesConfig(merge_gap=0.7), x, y)
    np.testing.assert_array_equal(group, [0, 0, 0, 1, 1, 2])
    # χ²₂(0.995) = 10.597 joins 4→5 too; χ²₂(0.98) = 7.824 leaves 0→1 and 3→4 apart
    _, _, group = _merge(*args, LinesConfig(merge_chi2=0.995), x, y)
    np.testing.assert_array_equal(group, [0, 0, 1, 2, 2, 2])
    _, _, group = _merge(*args, LinesConfig(merge_chi2=0.98), x, y)
    np.testing.assert_array_equal(group, [0, 1, 2, 3, 4, 5])
    one = _merge(alpha[:1], r[:1], cov[:1], sc[:1], s[:1], s[:1] + 10, LinesConfig(), x, y)
    assert [v.tolist() for v in one] == [[0], [10], [0]]
    two = _merge(alpha[:2], r[:2], cov[:2], sc[:2], s[:2], s[:2] + 10, LinesConfig(), x, y)
    assert two[2].tolist() == [0, 0]                          # 0→1 of above: joined


def _hand_scans():
    """Three scans of 60 beams over ±0.6 rad: (0) the wall x = 3 with beam 30 NaN; (1) the
    same wall on beams 0–29, beams 30–59 at exactly range_max (no return); (2) as (0) with
    range_max 3.2 m."""
    th = np.linspace(-0.6, 0.6, 60)
    R = np.tile(3.0 / np.cos(th), (3, 1))
    R[0, 30] = R[2, 30] = np.nan
    R[1, 30:] = 10.0
    return R, np.tile(th, (3, 1)), np.array([10.0, 10.0, 3.2])


@pytest.mark.parametrize("extractor", ["split_and_merge", "incremental", "ransac"])
def test_lines_of_ranges_hand_scans(extractor):
    """Every extractor finds one line per scan of _hand_scans: exact points give α = 0,
    r = 3 (eigh TLS of the same points), the two halves around the NaN merged into 59
    points from (3, 3 tan(−0.6)) to (3, 3 tan 0.6); range_max readings are no points; a
    range_max (or max_range) of 3.2 m keeps the beams with 3/cos θ < 3.2 only."""
    R, A, rmax = _hand_scans()
    th = A[0]
    cfg = LinesConfig(extractor=extractor)
    L = lines_of_ranges(R, A, rmax, cfg)
    inside = np.nonzero(3.0 / np.cos(th) < 3.2)[0]
    near = inside.size - 1                                   # less the NaN beam
    np.testing.assert_array_equal(L.scan, [0, 1, 2])
    np.testing.assert_array_equal(L.n_points, [59, 30, near])
    np.testing.assert_allclose(L.alpha, 0.0, atol=1e-12)
    np.testing.assert_allclose(L.r, 3.0, rtol=1e-12)
    t = 3 * np.tan(th)
    np.testing.assert_allclose(L.p0, [[3, t[0]], [3, t[0]], [3, t[inside[0]]]], atol=1e-9)
    np.testing.assert_allclose(L.p1, [[3, t[-1]], [3, t[29]], [3, t[inside[-1]]]], atol=1e-9)
    capped = lines_of_ranges(R[:1], A[:1], rmax[:1], replace_cfg(cfg, max_range=3.2))
    np.testing.assert_array_equal(capped.n_points, [near])
    assert lines_of_ranges(R[:1], A[:1], rmax[:1], replace_cfg(cfg, max_range=2.9)).alpha.size \
        == 0
    # min_length against the line's own end points
    length = float(np.hypot(*(L.p1[0] - L.p0[0])))
    assert length == pytest.approx(3 * 2 * math.tan(0.6), rel=1e-12)
    keep = lines_of_ranges(R[:1], A[:1], rmax[:1], replace_cfg(cfg, min_length=length - 1e-9))
    drop = lines_of_ranges(R[:1], A[:1], rmax[:1], replace_cfg(cfg, min_length=length + 1e-9))
    assert len(keep) == 1 and len(drop) == 0
    # a wall closer than 1 m: every beam valid
    near_wall = lines_of_ranges(0.6 / np.cos(th)[None], A[:1], rmax[:1],
                                replace_cfg(cfg, min_length=0.0))
    np.testing.assert_array_equal(near_wall.n_points, [60])
    np.testing.assert_allclose(near_wall.r, [0.6], rtol=1e-12)


def replace_cfg(cfg, **kw):
    """cfg with some fields replaced."""
    import dataclasses

    return dataclasses.replace(cfg, **kw)


@pytest.mark.parametrize("extractor", ["split_and_merge", "incremental", "ransac"])
def test_scans_without_a_valid_beam_give_no_lines(extractor):
    """Scans whose beams are all NaN or beyond range_max have no line (split-and-merge raised
    numpy's "need at least one array to concatenate" on them)."""
    th = np.tile(np.linspace(-1.0, 1.0, 60), (2, 1))
    R = np.stack([np.full(60, np.nan), np.full(60, 12.0)])
    L = lines_of_ranges(R, th, np.array([10.0, 10.0]), LinesConfig(extractor=extractor))
    assert len(L) == 0 and L.cov.shape == (0, 2, 2)


def test_wall_lines_hand_case():
    """wall_lines: from the sensor pose (1, 1, π/2) the wall (3, 0)–(3, 5) runs from (−1, −2)
    to (4, −2) in the sensor frame, the line y = −2: α = −π/2, r = 2; from (0, 0, 0) the wall
    (2, 1)–(2, −1) is α = 0, r = 2 and, drawn the other way, still α = 0, r = 2."""
    from loctool.pipeline.lines import wall_lines

    a, r, p, q = wall_lines(np.array([[3.0, 0.0, 3.0, 5.0]]), np.array([1.0, 1.0, math.pi / 2]))
    assert a[0] == pytest.approx(-math.pi / 2, abs=1e-12) and r[0] == pytest.approx(2.0)
    np.testing.assert_allclose(p, [[-1.0, -2.0]], atol=1e-12)
    np.testing.assert_allclose(q, [[4.0, -2.0]], atol=1e-12)
    segs = np.array([[2.0, 1.0, 2.0, -1.0], [2.0, -1.0, 2.0, 1.0], [-1.0, 3.0, 1.0, 3.0]])
    a, r, p, q = wall_lines(segs, np.zeros(3))
    np.testing.assert_allclose(a, [0.0, 0.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(r, [2.0, 2.0, 3.0], rtol=1e-12)
    np.testing.assert_allclose(p, segs[:, :2], atol=1e-12)
    np.testing.assert_allclose(q, segs[:, 2:], atol=1e-12)


def test_score_lines_hand_case():
    """score_lines on five lines of two scans (sensor at the origin) against five walls, by
    hand: L0 (α 0.01, r 2.02) matches W0 (x = 2, r 2) rather than W4 (x = 2.05, farther in
    r), 79% of it on the wall; L1 is 0.1 m off in r; L2 has 1/6 of its length on W1; L3
    (α π − 0.02, r 3.03, its ends given backwards) matches W2; L4 (α π/4 + 0.01, r 0.01)
    matches W3 through the origin as (α + π, −r). Precision 3/5, recall 3/4 (W1 unseen),
    mean |Δα| = 0.04/3, mean |Δr| = 0.06/3, NEES Δᵀ C⁻¹ Δ = 2, 13, 2; with an empty scan and
    a scan of one exact line after them, 4/6 and 4/6."""
    from loctool.pipeline.lines import Lines

    walls = np.array([[2.0, -1.0, 2.0, 1.0], [-1.0, 3.0, 1.0, 3.0], [-3.0, -1.0, -3.0, 1.0],
                      [-1.0, 1.0, 1.0, -1.0], [2.05, -1.0, 2.05, 1.0]])
    d = np.diag
    L = Lines(np.array([0, 0, 0, 1, 1, 3]),
              np.array([0.01, math.pi / 2, math.pi / 2 - 0.02, math.pi - 0.02,
                        math.pi / 4 + 0.01, 0.0]),
              np.array([2.02, 3.1, 3.0, 3.03, 0.01, 2.0]),
              np.stack([d([1e-4, 4e-4]), d([1e-4, 1e-4]), d([1e-4, 1e-4]), d([1e-4, 1e-4]),
                        d([1e-4, 1e-4]), d([1e-4, 1e-4])]),
              np.array([[2.0, -1.4], [0.0, 3.1], [0.5, 3.0], [-3.0, 0.6], [0.0, 0.0],
                        [2.0, -0.5]]),
              np.array([[2.0, 0.5], [0.5, 3.1], [3.5, 3.0], [-3.0, -1.0], [1.2, -1.2],
                        [2.0, 0.5]]),
              np.full(6, 20))
    # scans 0 and 1 as above, scan 2 without lines, scan 3 one exact line on W0
    sc = score_lines(L, walls, np.zeros((4, 3)), [{0, 1}, {2, 3}, {0}, {0}])
    assert (sc.matched, sc.extracted, sc.visible_walls) == (4, 6, 6)
    assert sc.precision == pytest.approx(4 / 6, rel=1e-12)
    assert sc.recall == pytest.approx(4 / 6, rel=1e-12)
    np.testing.assert_allclose(sc.nees, [2.0, 13.0, 2.0, 0.0], rtol=1e-9, atol=1e-12)
    L = Lines(*(v[:5] for v in (L.scan, L.alpha, L.r, L.cov, L.p0, L.p1, L.n_points)))
    sc = score_lines(L, walls, np.zeros((2, 3)), [{0, 1}, {2, 3}])
    assert (sc.matched, sc.extracted, sc.visible_walls) == (3, 5, 4)
    assert sc.precision == pytest.approx(3 / 5, rel=1e-12)
    assert sc.recall == pytest.approx(3 / 4, rel=1e-12)
    assert sc.mean_abs_alpha_error_rad == pytest.approx(0.04 / 3, rel=1e-9)
    assert sc.mean_abs_r_error_m == pytest.approx(0.06 / 3, rel=1e-9)
    np.testing.assert_allclose(sc.nees, [2.0, 13.0, 2.0], rtol=1e-9)
    # with W0 out of the world L0 matches W4: Δr = −0.03
    sc4 = score_lines(L, walls[[4, 1, 2, 3]], np.zeros((2, 3)), [{0, 1}, {2, 3}])
    assert sc4.mean_abs_r_error_m == pytest.approx(0.07 / 3, rel=1e-9)
    # a line of no length (both ends at (2, 0.5) on W0) has no share on any wall
    dot = Lines(np.zeros(1, np.int64), np.zeros(1), np.full(1, 2.0), np.eye(2)[None] * 1e-4,
                np.array([[2.0, 0.5]]), np.array([[2.0, 0.5]]), np.full(1, 20))
    assert score_lines(dot, walls, np.zeros((1, 3)), [{0}]).matched == 0
    empty = score_lines(Lines(*(np.zeros((0,) + v.shape[1:], v.dtype) for v in (
        L.scan, L.alpha, L.r, L.cov, L.p0, L.p1, L.n_points))), walls, np.zeros((1, 3)),
        [set()])
    assert math.isnan(empty.precision) and math.isnan(empty.recall)
    assert math.isnan(empty.mean_abs_alpha_error_rad) and empty.nees.size == 0


def test_lines_of_scans_equals_lines_of_ranges_per_scan(progress_log):
    """lines_of_scans over a stream of scans of 60, 5 (fewer than min_points: none; two such), 8 (as
    many as min_points: one line) and 90 beams, batched by 2, gives for each scan what
    lines_of_ranges gives on it alone, ordered by scan; its progress counts every scan once
    and ends with the number of lines."""

    from loctool.pipeline.lines import lines_of_scans
    from loctool.pipeline.streams import Stream

    rng = np.random.default_rng(9)
    nb = [60, 5, 90, 60, 90, 60, 8, 5]
    amin = np.array([-0.6, -0.1, -0.9, -0.5, -0.8, -0.7, -0.2, -0.1])
    inc = np.array([0.02, 0.05, 0.02, 0.02, 0.02, 0.025, 0.05, 0.05])
    rmax = np.array([10.0, 10.0, 10.0, 3.2, 10.0, 10.0, 10.0, 10.0])
    ranges = [2.5 / np.cos(amin[k] + inc[k] * np.arange(n) - 0.1 * ((3 * k) % 7))  # α unsorted
              + 0.005 * rng.standard_normal(n) for k, n in enumerate(nb)]
    cols = {"offsets": np.concatenate([[0], np.cumsum(nb)]).astype(np.int64),
            "angle_min": amin, "angle_increment": inc, "range_max": rmax,
            "ranges": np.concatenate(ranges)}
    st = Stream("scan", "/scan", "sensor_msgs/LaserScan", "laser", "", np.arange(8) * 10**8,
                cols)
    cfg = LinesConfig(min_length=0.0)
    ticks = progress_log.ticks
    got = lines_of_scans(st, cfg, batch=2, progress=progress_log)
    assert {t[:2] for t in ticks} == {("lines", 8)} and sum(t[2] for t in ticks) == 8
    assert ticks[-1][3]["lines"] == len(got) and ticks[0] == ("lines", 8, 2, {"lines": 0})
    want_scan, want_a, want_r = [], [], []
    for k, n in enumerate(nb):
        if n < cfg.min_points:
            continue
        one = lines_of_ranges(ranges[k][None], (amin[k] + inc[k] * np.arange(n))[None],
                              rmax[k:k + 1], cfg)
        want_scan += [k] * len(one)
        want_a += one.alpha.tolist()
        want_r += one.r.tolist()
    assert len(want_scan) >= 6 and {1, 7}.isdisjoint(want_scan) and want_scan.count(6) == 1
    np.testing.assert_array_equal(got.scan, want_scan)
    np.testing.assert_allclose(got.alpha, want_a, rtol=1e-12)
    np.testing.assert_allclose(got.r, want_r, rtol=1e-12)
    none = lines_of_scans(Stream("scan", "/scan", "", "", "", np.zeros(1, np.int64), {
        **cols, "offsets": np.array([0, 5])}), cfg)
    shapes = {f: (getattr(none, f).shape, getattr(none, f).dtype) for f in (
        "scan", "alpha", "r", "cov", "p0", "p1", "n_points")}
    assert shapes == {"scan": ((0,), np.int64), "alpha": ((0,), np.float64),
                      "r": ((0,), np.float64), "cov": ((0, 2, 2), np.float64),
                      "p0": ((0, 2), np.float64), "p1": ((0, 2), np.float64),
                      "n_points": ((0,), np.int64)}
    # RANSAC draws from the generator given: one batch of one beam count is one
    # lines_of_ranges call with it (one sample per line: the draws show in the lines)
    rc = LinesConfig(extractor="ransac", ransac_iterations=1, min_length=0.0)
    six = Stream("scan", "/scan", "", "", "", np.arange(3) * 10**8, {
        "offsets": np.array([0, 60, 120, 180]), "angle_min": amin[[0, 0, 0]],
        "angle_increment": inc[[0, 0, 0]], "range_max": rmax[[0, 0, 0]],
        "ranges": np.concatenate([ranges[0], ranges[0][::-1], ranges[0] * 1.1])
        + 0.02 * rng.standard_normal(180)})
    R3 = np.asarray(six["ranges"]).reshape(3, 60)
    A3 = np.tile(amin[0] + inc[0] * np.arange(60), (3, 1))
    for seed in (5, 6):
        got = lines_of_scans(six, rc, np.random.default_rng(seed))
        want = lines_of_ranges(R3, A3, rmax[[0, 0, 0]], rc, np.random.default_rng(seed))
        np.testing.assert_array_equal(got.alpha, want.alpha)
        np.testing.assert_array_equal(got.n_points, want.n_points)
    other = lines_of_ranges(R3, A3, rmax[[0, 0, 0]], rc, np.random.default_rng(0))
    assert not np.array_equal(lines_of_scans(six, rc, np.random.default_rng(5)).alpha,
                              other.alpha)


@pytest.mark.parametrize("extractor, loose", [
    ("split_and_merge", {"split_distance": 10.0}), ("incremental", {"incremental_rms": 5.0}),
    ("ransac", {"ransac_inlier": 10.0})])
def test_each_extractor_runs_its_own_rule(extractor, loose):
    """A corner (walls x = 3 and y = 1 seen from the origin) is two lines for every extractor;
    loosening the extractor's own rule (split distance, RMS, inlier distance) makes it one
    line: the configured extractor is the one that runs."""
    th = np.linspace(math.atan2(-1.9, 3.0), math.atan2(1.0, 0.2), 80)
    on_x3 = 3.0 * np.tan(th) <= 1.0
    R = np.where(on_x3, 3.0 / np.cos(th), 1.0 / np.sin(th))[None]
    cfg = LinesConfig(extractor=extractor, min_length=0.0)
    two = lines_of_ranges(R, th[None], np.array([10.0]), cfg)
    assert len(two) == 2
    np.testing.assert_allclose(sorted(two.r), [1.0, 3.0], rtol=1e-3)   # a corner point may join
    one = lines_of_ranges(R, th[None], np.array([10.0]), replace_cfg(cfg, **loose))
    assert len(one) == 1


def test_fit_of_points_without_a_direction():
    """Four points at the corners of a square, (2, ±1) and (4, ±1), have no preferred
    direction (s_xx = s_yy, s_xy = 0): α = ½ atan2(0, 0) = 0, r = mean x = 3, ∂α = 0, and
    var r = σ_ρ² Σ cos²θᵢ / n² (r = x̄ with α held), all finite."""
    from loctool.pipeline.lines import _fit_points

    x, y = np.array([2.0, 2.0, 4.0, 4.0]), np.array([-1.0, 1.0, 1.0, -1.0])
    th = np.arctan2(y, x)
    alpha, r, cov, _, _ = _fit_points(x, y, th, np.arange(4), np.zeros(4, np.int64), 1,
                                      LinesConfig(sigma_range=0.01))
    assert alpha[0] == 0.0 and r[0] == pytest.approx(3.0, rel=1e-15)
    np.testing.assert_allclose(cov[0], [[0.0, 0.0], [0.0, 1e-4 * np.sum(np.cos(th) ** 2) / 16]],
                               rtol=1e-12, atol=0)


def test_merge_gap_is_between_the_facing_end_points():
    """_merge measures the gap from the last point of one segment to the first of the next:
    points k = 0…21 on y = x/2 at x = 0.1k, beams 10 and 11 (between the segments [0, 10)
    and [12, 22)) far away at (50, 50); the facing ends (0.9, 0.45) and (1.2, 0.6) are
    hypot(0.3, 0.15) = 0.33541 m apart: joined with merge_gap 0.34, apart with 0.33."""
    from loctool.pipeline.lines import _merge

    x = 0.1 * np.arange(22.0)
    y = 0.5 * x
    x[10:12] = y[10:12] = 50.0
    args = (np.full(2, 0.3), np.full(2, 1.0), np.tile(np.eye(2) * 1e-4, (2, 1, 1)),
            np.zeros(2, np.int64), np.array([0, 12]), np.array([10, 22]))
    assert math.hypot(0.3, 0.15) == pytest.approx(0.33541, abs=1e-5)
    assert _merge(*args, LinesConfig(merge_gap=0.34), x, y)[2].tolist() == [0, 0]
    assert _merge(*args, LinesConfig(merge_gap=0.33), x, y)[2].tolist() == [0, 1]


def _wall_x3(n=61):
    """Bearings 0.02 k, k = −30…30 (bearing 0 exactly at beam 30), ranges to the wall x = 3."""
    th = 0.02 * np.arange(-(n // 2), n // 2 + 1)
    return 3.0 / np.cos(th), th


def test_max_range_below_one_metre():
    """max_range caps range_max also below 1 m: the wall x = 0.9 over bearings ±0.6 rad
    (ranges 0.9/cos θ up to 1.088 m) with max_range 0.95 keeps the beams with
    0.9/cos θ < 0.95 only, counted here by brute force."""
    _, th = _wall_x3()
    R = 0.9 / np.cos(th)
    cfg = LinesConfig(min_length=0.0, max_range=0.95)
    L = lines_of_ranges(R[None], th[None], np.array([10.0]), cfg)
    want = sum(1 for t in th if 0.9 / math.cos(t) < 0.95)
    assert 8 <= want < th.size
    np.testing.assert_array_equal(L.n_points, [want])
    np.testing.assert_allclose(L.r, [0.9], rtol=1e-12)


def test_zero_ranges_are_no_points():
    """A range of 0 is no return: the wall x = 3 on beams 0–23 and 37–60 with 13 zero ranges
    between them is two lines of 24 points (r = 3, the 0.78 m gap keeps them apart), even with
    min_length 0 (the zeros are no zero-length line at the origin); n_points is int64."""
    R, th = _wall_x3()
    R[24:37] = 0.0
    L = lines_of_ranges(R[None], th[None], np.array([10.0]), LinesConfig(min_length=0.0))
    np.testing.assert_array_equal(L.n_points, [24, 24])
    assert L.n_points.dtype == np.int64
    np.testing.assert_allclose(L.r, [3.0, 3.0], rtol=1e-12)


def test_no_valid_beam_no_line_even_with_min_length_zero():
    """All beams NaN and min_length 0: no line at all (not one line of no points)."""
    _, th = _wall_x3()
    L = lines_of_ranges(np.full((1, th.size), np.nan), th[None], np.array([10.0]),
                        LinesConfig(min_length=0.0))
    assert len(L) == 0 and L.n_points.size == 0 and L.p0.shape == (0, 2)


def test_infinite_ranges_raise_no_numpy_warning():
    """Lasers report no return as +inf (REP 117); inf at bearing 0 (inf · sin 0) must not
    warn: with warnings as errors the wall x = 3 with beams 25–35 at inf is the two lines of
    25 points on either side, r = 3."""
    import warnings

    R, th = _wall_x3()
    R[25:36] = np.inf
    assert th[30] == 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        L = lines_of_ranges(R[None], th[None], np.array([10.0]), LinesConfig(min_length=0.0))
    np.testing.assert_array_equal(L.n_points, [25, 25])
    np.testing.assert_allclose(L.r, [3.0, 3.0], rtol=1e-12)


def test_float32_bearings_are_taken_as_float64():
    """Bearings given as float32 give exactly the lines of their float64 values (cos and sin
    evaluated in float64), on a noisy wall x = 3."""
    R, th = _wall_x3()
    R = R + 0.01 * np.random.default_rng(3).standard_normal(R.size)
    t32 = (th + 0.001).astype(np.float32)
    cfg = LinesConfig(min_length=0.0)
    a = lines_of_ranges(R[None], t32[None], np.array([10.0]), cfg)
    b = lines_of_ranges(R[None], t32.astype(np.float64)[None], np.array([10.0]), cfg)
    assert len(b) == 1
    np.testing.assert_array_equal(a.alpha, b.alpha)
    np.testing.assert_array_equal(a.r, b.r)
    np.testing.assert_array_equal(a.cov, b.cov)


def test_ransac_without_a_generator_is_seeded():
    """RANSAC without a generator uses default_rng(0): on a noisy corner with one sample per
    line, two calls agree with each other and with default_rng(0), and default_rng(1) draws
    other lines (the draws show)."""
    th = np.linspace(math.atan2(-1.9, 3.0), math.atan2(1.0, 0.2), 80)
    R = np.where(3.0 * np.tan(th) <= 1.0, 3.0 / np.cos(th), 1.0 / np.sin(th))
    R = (R + 0.01 * np.random.default_rng(4).standard_normal(R.size))[None]
    cfg = LinesConfig(extractor="ransac", ransac_iterations=1, min_length=0.0)
    rmax = np.array([10.0])
    a, b = lines_of_ranges(R, th[None], rmax, cfg), lines_of_ranges(R, th[None], rmax, cfg)
    c = lines_of_ranges(R, th[None], rmax, cfg, np.random.default_rng(0))
    d = lines_of_ranges(R, th[None], rmax, cfg, np.random.default_rng(1))
    assert len(a) >= 1
    np.testing.assert_array_equal(a.alpha, b.alpha)
    np.testing.assert_array_equal(a.alpha, c.alpha)
    np.testing.assert_array_equal(a.n_points, c.n_points)
    assert not (a.alpha.shape == d.alpha.shape and np.array_equal(a.alpha, d.alpha))


def test_wall_lines_near_and_through_the_sensor():
    """wall_lines flips only a negative r: the wall (0.5, 1)–(0.5, −1) has the normal
    atan2(0, 2) = 0 and r = 0.5 (no flip below 1 m); drawn (0.5, −1)–(0.5, 1) it is
    atan2(0, −2) = π, r = −0.5, flipped to α = 0, r = 0.5; the wall (0, 1)–(0, −1) through the
    sensor keeps α = atan2(0, 2) = 0 with r = 0."""
    from loctool.pipeline.lines import wall_lines

    segs = np.array([[0.5, 1.0, 0.5, -1.0], [0.5, -1.0, 0.5, 1.0], [0.0, 1.0, 0.0, -1.0]])
    a, r, _, _ = wall_lines(segs, np.zeros(3))
    np.testing.assert_allclose(a, [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(r, [0.5, 0.5, 0.0], rtol=1e-12, atol=1e-15)


def _one_line(alpha, r, p0, p1):
    """Lines of one line in scan 0 with covariance 10⁻⁴ I."""
    from loctool.pipeline.lines import Lines

    return Lines(np.zeros(1, np.int64), np.array([alpha]), np.array([r]),
                 np.eye(2)[None] * 1e-4, np.array([p0], float), np.array([p1], float),
                 np.full(1, 20))


def test_score_lines_boundaries_by_hand():
    """score_lines, sensor at the origin, by hand:
    (a) the line x = 1 from (1, 0) to (1, 2) on the wall (1, −1)–(1, 1): t = 0.5 … 1.5 along
    the wall, exactly half of it on the wall: matched (“at least half”);
    (b) the wall x = 0.03 (α 0, r 0.03) and the line (π, 0.03), i.e. x = −0.03: as
    (α + π, −r) it is 0.06 m off > r_tol: unmatched; the line (π, 0.01) is 0.04 m off:
    matched with Δr = −0.01 − 0.03, |Δr| = 0.04;
    (c) walls x = 0.02 (α 0, r 0.02) and x = −0.03 (α π, r 0.03), the line (π, 0.02): 0.04 m
    from the first (through the flip), 0.01 m from the second: the second wins, |Δr| = 0.01;
    (d) the same wall twice: the first listed is credited (recall 1 with visible {0})."""
    pose = np.zeros((1, 3))
    sc = score_lines(_one_line(0.0, 1.0, (1, 0), (1, 2)), np.array([[1.0, -1.0, 1.0, 1.0]]),
                     pose, [{0}])
    assert sc.matched == 1 and sc.recall == 1.0
    w = np.array([[0.03, -1.0, 0.03, 1.0]])
    assert score_lines(_one_line(math.pi, 0.03, (-0.03, -0.5), (-0.03, 0.5)), w, pose,
                       [{0}]).matched == 0
    sc = score_lines(_one_line(math.pi, 0.01, (-0.01, -0.5), (-0.01, 0.5)), w, pose, [{0}])
    assert sc.matched == 1 and sc.mean_abs_r_error_m == pytest.approx(0.04, rel=1e-12)
    assert sc.mean_abs_alpha_error_rad == pytest.approx(0.0, abs=1e-12)
    w = np.array([[0.02, -1.0, 0.02, 1.0], [-0.03, -1.0, -0.03, 1.0]])
    sc = score_lines(_one_line(math.pi, 0.02, (-0.02, -0.5), (-0.02, 0.5)), w, pose, [{1}])
    assert sc.matched == 1 and sc.recall == 1.0
    assert sc.mean_abs_r_error_m == pytest.approx(0.01, rel=1e-9)
    w = np.array([[2.0, -1.0, 2.0, 1.0], [2.0, -1.0, 2.0, 1.0]])
    sc = score_lines(_one_line(0.0, 2.0, (2, -0.5), (2, 0.5)), w, pose, [{0}])
    assert sc.matched == 1 and sc.recall == 1.0


def test_score_lines_without_a_match_raises_no_warning():
    """No line matching any wall: the mean errors are NaN without numpy's “mean of empty
    slice” warning (warnings as errors)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sc = score_lines(_one_line(0.0, 5.0, (5, -1), (5, 1)),
                         np.array([[2.0, -1.0, 2.0, 1.0]]), np.zeros((1, 3)), [{0}])
    assert sc.matched == 0 and sc.recall == 0.0
    assert math.isnan(sc.mean_abs_alpha_error_rad) and math.isnan(sc.mean_abs_r_error_m)


def _corner_stream(nbs):
    """A Stream of corner scans (walls x = 3 and y = 1 from the origin), scan k of nbs[k]
    beams over the same arc; two lines each."""
    from loctool.pipeline.streams import Stream

    a0, a1 = math.atan2(-1.9, 3.0), math.atan2(1.0, 0.2)
    inc = np.array([(a1 - a0) / (n - 1) for n in nbs])
    rs = []
    for n, d in zip(nbs, inc):
        th = a0 + d * np.arange(n)
        rs.append(np.where(3.0 * np.tan(th) <= 1.0, 3.0 / np.cos(th), 1.0 / np.sin(th)))
    cols = {"offsets": np.concatenate([[0], np.cumsum(nbs)]).astype(np.int64),
            "angle_min": np.full(len(nbs), a0), "angle_increment": inc,
            "range_max": np.full(len(nbs), 10.0), "ranges": np.concatenate(rs)}
    return Stream("scan", "/scan", "sensor_msgs/LaserScan", "laser", "",
                  np.arange(len(nbs)) * 10**8, cols), rs, inc, a0


def test_lines_of_scans_keeps_each_scans_line_order():
    """40 corner scans of alternately 80 and 81 beams (two batches of beam counts): the lines
    come ordered by scan and, within a scan, in lines_of_ranges' order for that scan alone."""
    from loctool.pipeline.lines import lines_of_scans

    nbs = [80 + k % 2 for k in range(40)]
    st, rs, inc, a0 = _corner_stream(nbs)
    cfg = LinesConfig(min_length=0.0)
    got = lines_of_scans(st, cfg)
    want = []
    for k, n in enumerate(nbs):
        one = lines_of_ranges(rs[k][None], (a0 + inc[k] * np.arange(n))[None],
                              np.array([10.0]), cfg)
        want += one.r.tolist()
    assert len(want) == 80
    np.testing.assert_array_equal(got.scan, np.repeat(np.arange(40), 2))
    np.testing.assert_allclose(got.r, want, rtol=1e-12)


def test_lines_of_scans_batches_2048_scans_by_default(progress_log):
    """By default lines_of_scans takes 2048 scans per lines_of_ranges call: 2049 scans of one
    beam count tick the progress twice, 2048 then 1."""
    from loctool.pipeline.lines import lines_of_scans

    st, _, _, _ = _corner_stream([16] * 2049)
    lines_of_scans(st, LinesConfig(min_length=0.0, min_points=4), progress=progress_log)
    assert [t[2] for t in progress_log.ticks] == [2048, 1]


def test_float32_ranges_segment_as_their_float64_values():
    """LaserScan ranges are float32; they are compared as float64: the float32 pair
    2.402092456817627, 2.672197103500366 m at bearings 0 and 0.01 jumps by 0.27010464668 >
    0.15 + 0.05 · 2.402092456817627 = 0.27010462284 (float64 arithmetic), so with
    min_points 2 each beam is a run of one and there is no line, as for the same pair in
    float64."""
    R = np.array([[2.402092456817627, 2.672197103500366]], np.float32)
    assert float(R[0, 1]) - float(R[0, 0]) > 0.15 + 0.05 * float(R[0, 0])
    th = np.array([[0.0, 0.01]])
    cfg = LinesConfig(min_points=2, min_length=0.0)
    assert len(lines_of_ranges(R.astype(np.float64), th, np.array([10.0]), cfg)) == 0
    assert len(lines_of_ranges(R, th, np.array([10.0]), cfg)) == 0
    # a step below the threshold is one line of both points
    near = np.array([[2.4, 2.5]], np.float32)
    np.testing.assert_array_equal(lines_of_ranges(near, th, np.array([10.0]), cfg).n_points,
                                  [2])


def test_min_length_keeps_a_line_exactly_that_long():
    """min_length is the shortest line kept: the wall x = 3 over bearings ±0.6 rad is one line
    3 (tan 0.6 + tan 0.6) = 4.1052 m long; with min_length equal to its length it stays."""
    R, th = _wall_x3()
    one = lines_of_ranges(R[None], th[None], np.array([10.0]), LinesConfig(min_length=0.0))
    length = float(np.hypot(*(one.p1[0] - one.p0[0])))
    assert length == pytest.approx(6.0 * math.tan(0.6), rel=1e-12)
    same = lines_of_ranges(R[None], th[None], np.array([10.0]), LinesConfig(min_length=length))
    assert len(same) == 1


def test_merge_thresholds_of_zero_never_merge():
    """merge_chi2 = 0 (χ²₂ quantile 0: an empty region) and merge_gap = 0 (no gap is shorter)
    leave even two identical segments (d = 0, m² = 0) with coinciding facing ends (gap 0)
    apart; with the defaults they are one line."""
    from loctool.pipeline.lines import _merge

    x = np.concatenate([0.1 * np.arange(10.0), 0.1 * np.arange(9.0, 19.0)])
    y = np.zeros(20)
    args = (np.zeros(2), np.full(2, 1.0), np.tile(np.eye(2) * 1e-4, (2, 1, 1)),
            np.zeros(2, np.int64), np.array([0, 10]), np.array([10, 20]))
    assert chi2.ppf(0.0, 2) == 0.0
    assert _merge(*args, LinesConfig(), x, y)[2].tolist() == [0, 0]
    assert _merge(*args, LinesConfig(merge_chi2=0.0), x, y)[2].tolist() == [0, 1]
    assert _merge(*args, LinesConfig(merge_gap=0.0), x, y)[2].tolist() == [0, 1]


def test_a_jump_of_exactly_the_threshold_is_no_break():
    """A new segment starts where the range jumps by more than discontinuity + 5 % of the
    range: 2.0 → 2.25 m jumps by 0.25 = 0.15 + 0.05 · 2.0 exactly (all in binary: 0.15 + 0.1
    rounds to 0.25): one line of both points with min_points 2; 2.0 → 2.2500000000000004 (one
    ulp more) is two runs of one beam, no line."""
    assert 2.25 - 2.0 == 0.15 + 0.05 * 2.0
    th = np.array([[0.0, 0.01]])
    cfg = LinesConfig(min_points=2, min_length=0.0)
    same = lines_of_ranges(np.array([[2.0, 2.25]]), th, np.array([10.0]), cfg)
    np.testing.assert_array_equal(same.n_points, [2])
    apart = lines_of_ranges(np.array([[2.0, np.nextafter(2.25, 3.0)]]), th, np.array([10.0]), cfg)
    assert len(apart) == 0


def test_fit_points_with_lines_without_points():
    """_fit_points over nseg line ids, some of them (every odd one, the last included) without
    points: it returns nseg rows, the six walls' (α, r) are eigh's TLS lines of their points
    and their covariances and end points are those of the fit without the empty ids; the
    empty lines' α, r and covariance are finite (no 0/0)."""
    from loctool.pipeline.lines import _fit_points
    from tests.oracles import wrap

    x, y, th, _, sid = _wall_points(np.random.default_rng(8))
    cfg = LinesConfig(sigma_bearing=0.003)
    idx = np.arange(x.size)
    k = len(_WALLS)
    alpha, r, cov, p0, p1 = _fit_points(x, y, th, idx, 2 * sid, 2 * k, cfg)
    a1, r1, c1, q0, q1 = _fit_points(x, y, th, idx, sid, k, cfg)
    assert alpha.shape == r.shape == (2 * k,) and cov.shape == (2 * k, 2, 2)
    assert p0.shape == p1.shape == (2 * k, 2)
    np.testing.assert_array_equal(cov[::2], c1)
    np.testing.assert_array_equal(np.stack([p0[::2], p1[::2]]), np.stack([q0, q1]))
    for j in range(k):
        a_k, r_k, _ = _tls(x[sid == j], y[sid == j])
        assert wrap(alpha[2 * j] - a_k) == pytest.approx(0.0, abs=1e-12)
        assert r[2 * j] == pytest.approx(r_k, rel=1e-12)
    assert np.isfinite(alpha[1::2]).all() and np.isfinite(r[1::2]).all()
    assert np.isfinite(cov[1::2]).all()


def test_wall_sigma_covariance_matches_monte_carlo():
    """lines.wall_sigma w: walls that are no straight lines (each redraw of the wall moved
    along its normal by N(0, w²) and tilted about the middle of the part seen by
    N(0, 12 w² / L²)) give fits whose spread the propagated covariance predicts, with the
    laser's own noise on top; without it the prediction is far too small."""
    w, sig = 0.02, 0.01
    ang = np.linspace(-0.3, 0.7, 60)           # symmetric about the wall's normal, 0.2
    L_seen = 2 * 3.0 * np.tan(0.5)
    rng = np.random.default_rng(5)
    n = 4000
    d = w * rng.standard_normal(n)
    tau = np.sqrt(12) * w / L_seen * rng.standard_normal(n)
    a_true, r_true = 0.2 + tau, 3.0 + d
    R = r_true[:, None] / np.cos(ang[None, :] - a_true[:, None])
    R = R + sig * rng.standard_normal(R.shape)
    A = np.broadcast_to(ang, R.shape)
    for ws, ok in ((w, True), (0.0, False)):
        cfg = LinesConfig(sigma_range=sig, min_length=0.0, wall_sigma=ws, split_distance=0.2)
        L = lines_of_ranges(R, A, np.full(n, 20.0), cfg)
        single = np.bincount(L.scan, minlength=n)[L.scan] == 1
        whole = single & (L.n_points >= 55)
        assert whole.sum() >= 0.95 * n
        emp = np.cov(np.stack([L.alpha[whole], L.r[whole]]))
        pred = L.cov[whole].mean(axis=0)
        close = np.allclose(np.diag(emp), np.diag(pred), rtol=0.15)
        assert close is ok, (ws, emp, pred)
