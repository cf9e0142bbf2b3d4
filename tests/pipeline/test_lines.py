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


def test_lines_progress_ticks_every_scan():
    """lines_of_scans ticks the progress bar per batch until every scan is counted."""
    import contextlib

    from loctool.formats import load_dataset
    from loctool.pipeline.lines import lines_of_scans

    ticks: list[tuple[str, int | None, int, dict]] = []

    @contextlib.contextmanager
    def record(label, total=None):
        yield lambda n=1, **c: ticks.append((label, total, n, c))

    scans = load_dataset(REPO / "samples/office/run_000/log.mcap").require("scan")
    L = lines_of_scans(scans, LinesConfig(), batch=100, progress=record)
    assert {t[0] for t in ticks} == {"lines"} and ticks[0][1] == len(scans)
    assert sum(t[2] for t in ticks) == len(scans) and ticks[-1][3]["lines"] == len(L)
