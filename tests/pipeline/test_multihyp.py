"""Grid Markov localization, MCL and topological localization: global localization,
kidnap recovery, the corridor run, the map files they read."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from loctool.cli.main import run
from loctool.formats.gridmap import read_grid_map, write_grid_map
from loctool.formats.maps import map_kind
from loctool.pipeline.gridmap import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    OccupancyGrid,
    rasterise_segments,
    resample_grid,
)
from loctool.pipeline.mcl import kld_count, low_variance

REPO = Path(__file__).resolve().parents[2]

SAMPLE = REPO / "samples" / "office"


def _status(folder):
    with open(folder / "status.csv") as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([int(r["stamp_ns"]) for r in rows]) * 1e-9
    e = np.array([float(r["error_m"]) for r in rows])
    a = np.array([float(r["error_rad"]) for r in rows])
    return t - t[0], e, a


def _travelled_when_within(folder, metrics):
    return metrics["within_20cm_5deg_after_m"]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["grid", "mcl"])
def test_global_localization_in_the_office(loctool, tmp_path, method):
    """Unknown start: within 20 cm and 5° before 10 m of travel, ATE after convergence
    below 10 cm (the second sample run, through the world of the first)."""
    out = tmp_path / method
    r = loctool("localize", SAMPLE / "run_001" / "log.mcap", "--method", method, "--map",
                SAMPLE / "world.yaml", "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["within_20cm_5deg_after_m"] is not None and m["within_20cm_5deg_after_m"] < 10.0
    assert m["ate_rmse_m"] < 0.10
    assert m["recoveries"] == 0
    assert list(out.glob("belief_*.png")) and (out / "trajectory.tum").is_file()
    t, e, a = _status(out)
    assert e[t > 20].max() < 0.3          # and it stays there


@pytest.fixture(scope="module")
def kidnap_sim(tmp_path_factory):
    sim = tmp_path_factory.mktemp("kidnap") / "sim"
    assert run(["-q", "simulate", "kidnap", "-o", str(sim)]) == 0
    truth = yaml.safe_load((sim / "run_000" / "truth.yaml").read_text())
    stamp = next(e["stamp_ns"] for e in truth["events"] if e["type"] == "kidnap")
    return sim, stamp


@pytest.mark.slow
@pytest.mark.parametrize("method", ["grid", "mcl"])
def test_recovers_from_kidnapping_within_15_s(loctool, tmp_path, kidnap_sim, method):
    sim, kidnap_ns = kidnap_sim
    out = tmp_path / method
    r = loctool("localize", sim / "run_000" / "log.mcap", "--method", method, "--map",
                sim / "world.yaml", "-o", out, "--snapshots", "")
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["recoveries"] >= 1
    with open(out / "status.csv") as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([int(x["stamp_ns"]) for x in rows])
    bad = np.array([float(x["error_m"]) > 0.2 or float(x["error_rad"]) > np.radians(5)
                    for x in rows])
    after = t > kidnap_ns
    assert bad[after][:5].all()            # the kidnapping did throw it off
    last_bad = t[after][bad[after]].max()
    assert (last_bad - kidnap_ns) * 1e-9 < 15.0
    assert not bad[(t > t[0] + 20e9) & (t < kidnap_ns)].any()   # tracked until then


@pytest.mark.slow
def test_topological_corridor(loctool, tmp_path):
    """Dervish's corridor there and back: the most likely node is the true one at ≥ 95% of
    the percept events after the first three."""
    sim = tmp_path / "sim"
    assert loctool("-q", "simulate", "corridor", "-o", sim).code == 0
    assert map_kind(sim / "topological.yaml") == "topological"
    out = tmp_path / "topo"
    r = loctool("localize", sim / "run_000" / "log.mcap", "--method", "topological", "--map",
                sim / "topological.yaml", "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["events_at_a_node"] >= 16        # 9 nodes there, 9 back
    assert m["correct_share_after_3"] >= 0.95
    assert (out / "topological.png").is_file()


def test_wrong_map_kind_is_a_usage_error(loctool, tmp_path):
    sim = SAMPLE
    r = loctool("localize", sim / "run_001" / "log.mcap", "--method", "topological", "--map",
                sim / "world.yaml", "-o", tmp_path / "x")
    assert r.code == 2 and "needs a topological map" in r.err
    topo = tmp_path / "t.yaml"
    topo.write_text("nodes:\n  - {name: a, left: wall, right: open_door}\n")
    r = loctool("localize", sim / "run_001" / "log.mcap", "--method", "grid", "--map", topo,
                "-o", tmp_path / "y")
    assert r.code == 2 and "needs an occupancy grid" in r.err
    assert not (tmp_path / "y").exists()


def test_map_server_round_trip_and_conventions(tmp_path):
    g = rasterise_segments(np.array([[0, 0, 4, 0], [4, 0, 4, 2], [4, 2, 0, 2], [0, 2, 0, 0.]]),
                           0.1, margin=0.5)
    write_grid_map(tmp_path / "map.yaml", g)
    doc = yaml.safe_load((tmp_path / "map.yaml").read_text())
    assert doc["image"] == "map.pgm" and doc["mode"] == "trinary"
    back = read_grid_map(tmp_path / "map.yaml")
    assert np.array_equal(back.cells, g.cells) and back.origin == g.origin
    assert map_kind(tmp_path / "map.yaml") == "grid"
    # the image's first row is the top of the map: a wall cell near y = 2 m
    from PIL import Image
    img = np.asarray(Image.open(tmp_path / "map.pgm"))
    r, c = g.to_cell(2.0, 2.0)
    assert img[g.shape[0] - 1 - r, c] == 0 and g.cells[r, c] == OCCUPIED
    r, c = g.to_cell(2.0, 1.0)
    assert g.cells[r, c] == FREE and g.cells[0, 0] == UNKNOWN
    # negate and thresholds as map_server reads them
    doc.update(negate=1)
    (tmp_path / "neg.yaml").write_text(yaml.safe_dump(doc))
    neg = read_grid_map(tmp_path / "neg.yaml")
    assert (neg.cells[g.cells == FREE] == OCCUPIED).all()


def test_bad_grid_map_files(loctool, tmp_path):
    (tmp_path / "m.yaml").write_text("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    r = loctool("localize", SAMPLE / "run_001" / "log.mcap", "--method", "mcl", "--map",
                tmp_path / "m.yaml", "-o", tmp_path / "o")
    assert r.code == 1 and "missing.pgm does not exist" in r.err
    (tmp_path / "n.yaml").write_text("image: m.pgm\norigin: [0, 0, 0]\n")
    r = loctool("localize", SAMPLE / "run_001" / "log.mcap", "--method", "mcl", "--map",
                tmp_path / "n.yaml", "-o", tmp_path / "o")
    assert r.code == 1 and "needs `resolution`" in r.err


def test_resample_keeps_walls():
    """5 cm to 15 cm: every 3 × 3 block from the origin (the last ones padded) becomes one
    cell, occupied if any of its cells is, else free if any is, else unknown: a numpy block
    reduction of the original."""
    box = np.array([[0, 0, 3, 0], [3, 0, 3, 2.1], [3, 2.1, 0, 2.1], [0, 2.1, 0, 0],
                    [1, 0.5, 2, 1.3]])
    g = rasterise_segments(box, 0.05, margin=0.3)
    k = 3
    H, W = g.shape
    assert H % k and W % k                      # the padded last blocks are exercised
    c = resample_grid(g, 0.15)
    assert c.resolution == 0.15 and c.origin == g.origin
    Hc, Wc = -(-H // k), -(-W // k)
    pad = np.full((Hc * k, Wc * k), UNKNOWN, np.int8)
    pad[:H, :W] = g.cells
    blocks = pad.reshape(Hc, k, Wc, k)
    want = np.full((Hc, Wc), UNKNOWN, np.int8)
    want[(blocks == FREE).any(axis=(1, 3))] = FREE
    want[(blocks == OCCUPIED).any(axis=(1, 3))] = OCCUPIED
    assert c.shape == (Hc, Wc)
    np.testing.assert_array_equal(c.cells, want)
    # a free point of the room stays free, a wall point stays occupied
    for x, y, kind in ((0.5, 1.5, FREE), (2.5, 0.6, FREE), (1.5, 0.0, OCCUPIED),
                       (3.0, 1.0, OCCUPIED)):
        assert g.cells[g.to_cell(x, y)] == kind and c.cells[c.to_cell(x, y)] == kind


def test_low_variance_and_kld():
    rng = np.random.default_rng(0)
    w = np.array([0.1, 0.2, 0.7])
    idx = low_variance(w, 1000, rng)
    assert np.allclose(np.bincount(idx, minlength=3) / 1000, w, atol=0.002)
    # Fox's bound grows with the occupied bins, about (k-1)/(2 eps) chi-square quantile
    from scipy.stats import chi2
    for k in (10, 100, 1000):
        assert kld_count(k, 0.05, 0.99) == pytest.approx(chi2.ppf(0.99, k - 1) / 0.1, rel=0.02)


def test_grid_cells_rows_are_y_columns_are_x():
    """An (H, W) grid's shape, cell centres and to_cell: rows count up y from the origin,
    columns x; every centre falls in its own cell."""
    g = OccupancyGrid(np.zeros((2, 3), np.int8), 0.1, (1.0, -2.0, 0.0))
    assert g.shape == (2, 3)
    xs, ys = g.centres()
    np.testing.assert_allclose(xs, [1.05, 1.15, 1.25])
    np.testing.assert_allclose(ys, [-1.95, -1.85])
    X, Y = np.meshgrid(xs, ys)
    row, col = g.to_cell(X, Y)
    assert np.array_equal(row, [[0, 0, 0], [1, 1, 1]])
    assert np.array_equal(col, [[0, 1, 2], [0, 1, 2]])


def test_likelihood_field_is_amcls_unnormalised_gaussian():
    """log(z_hit · exp(−d²/2σ²) + z_rand / z_max) at distance d from the one occupied cell,
    without Thrun's 1/(σ√2π) (AMCL's field); capped at 3σ + one cell, unknown cells
    as the cap."""
    from loctool.pipeline.gridmap import log_likelihood_field

    res, sigma, z_hit, z_rand, z_max = 0.05, 0.1, 0.8, 0.2, 10.0
    cells = np.zeros((5, 12), np.int8)
    cells[2, 1] = OCCUPIED
    cells[4, 11] = UNKNOWN
    ll = log_likelihood_field(OccupancyGrid(cells, res), sigma, z_hit, z_rand, z_max)
    d = np.minimum(res * np.arange(11), 3 * sigma + res)        # along row 2 from the wall
    want = np.log(z_hit * np.exp(-0.5 * (d / sigma) ** 2) + z_rand / z_max)
    np.testing.assert_allclose(ll[2, 1:], want, rtol=1e-6)
    assert ll[4, 11] == pytest.approx(want[-1], rel=1e-6)


def test_sample_motion_has_the_moments_of_thruns_table_5_6():
    """mcl.sample_motion: the δrot1, δtrans, δrot2 read back from many sampled poses have
    the means of the odometry motion and the variances α1δrot1² + α2δtrans²,
    α3δtrans² + α4(δrot1² + δrot2²), α1δrot2² + α2δtrans² (Thrun et al., table 5.6),
    independently drawn; without noise the motion is the odometry's exactly."""
    from loctool.pipeline.geometry import wrap_angle
    from loctool.pipeline.mcl import sample_motion

    rng = np.random.default_rng(7)
    n = 200_000
    p = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n),
                         rng.uniform(-np.pi, np.pi, n)])
    delta = np.array([1.0, 0.2, 0.9])           # odometry from (0, 0, 0) to this pose
    rot1 = math.atan2(delta[1], delta[0])
    trans = math.hypot(delta[0], delta[1])
    rot2 = delta[2] - rot1
    a1, a2, a3, a4 = 0.1, 0.01, 0.02, 0.01
    q = sample_motion(p, delta, (a1, a2, a3, a4), rng)
    dx, dy = q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]
    got = np.column_stack([wrap_angle(np.arctan2(dy, dx) - p[:, 2]), np.hypot(dx, dy)])
    got = np.column_stack([got, wrap_angle(q[:, 2] - p[:, 2] - got[:, 0])])
    var = np.array([a1 * rot1 ** 2 + a2 * trans ** 2,
                    a3 * trans ** 2 + a4 * (rot1 ** 2 + rot2 ** 2),
                    a1 * rot2 ** 2 + a2 * trans ** 2])
    assert trans > 6 * math.sqrt(var[1])       # δtrans stays positive: hypot reads it back
    # 5 standard errors: the mean's σ/√n, the variance's σ²·√(2/n), a correlation's 1/√n
    np.testing.assert_array_less(np.abs(got.mean(axis=0) - [rot1, trans, rot2]),
                                 5 * np.sqrt(var / n))
    np.testing.assert_array_less(np.abs(got.var(axis=0) - var), 5 * var * math.sqrt(2 / n))
    corr = np.corrcoef(got.T)[np.triu_indices(3, 1)]
    assert np.all(np.abs(corr) < 5 / math.sqrt(n))
    exact = sample_motion(p[:5], delta, (0.0, 0.0, 0.0, 0.0), rng)
    c, s = np.cos(p[:5, 2]), np.sin(p[:5, 2])
    np.testing.assert_allclose(exact[:, 0], p[:5, 0] + c * delta[0] - s * delta[1])
    np.testing.assert_allclose(exact[:, 1], p[:5, 1] + s * delta[0] + c * delta[1])
    np.testing.assert_allclose(wrap_angle(exact[:, 2] - p[:5, 2] - delta[2]), 0, atol=1e-12)


#: a 6 m × 4 m room with one slanted wall inside (no symmetry maps it onto itself)
_SMALL_WORLD = np.array([[0, 0, 6, 0], [6, 0, 6, 4], [6, 4, 0, 4], [0, 4, 0, 0],
                         [2, 1, 3, 1.5]])


def _small_grid():
    return rasterise_segments(_SMALL_WORLD, 0.15, margin=0.3)


def test_grid_perception_matches_a_float_reference():
    """The fixed-point sums of shifted likelihood-field images give the posterior that
    looking the field up at every cell's exact world end points gives: the beam (ex, ey)
    from a cell centre (xc, yc) at heading θ ends at (xc + c·ex − s·ey, yc + s·ex + c·ey),
    in the cell to_cell finds (outside the grid: the field at 3σ + a cell, by hand)."""
    from loctool.pipeline.gridmap import log_likelihood_field
    from loctool.pipeline.markov import GridMarkov, GridMarkovConfig

    g = _small_grid()
    cfg = GridMarkovConfig(coarse_beams=0, prune=0.0)
    gm = GridMarkov(g, cfg, 6.0)
    win = gm.uniform()
    rng = np.random.default_rng(3)
    a = rng.uniform(-np.pi, np.pi, 25)
    r = rng.uniform(0.3, 3.0, 25)
    ex, ey = 0.1 + r * np.cos(a), r * np.sin(a)
    post, _ = gm.perceive(win, ex, ey)
    p = post.p / post.p.sum()
    # reference: every cell's world end points, looked up in the float field
    llf = log_likelihood_field(g, cfg.sigma_hit, cfg.z_hit, cfg.z_rand, 6.0).astype(float)
    assert g.cells[0, 0] == UNKNOWN
    cap = 3 * cfg.sigma_hit + g.resolution
    floor = math.log(cfg.z_hit * math.exp(-0.5 * (cap / cfg.sigma_hit) ** 2) + cfg.z_rand / 6.0)
    H, W = g.shape
    xs, ys = g.centres()
    X, Y = np.meshgrid(xs, ys)                    # (H, W) cell centres
    bx, by = ex[:, None, None], ey[:, None, None]
    ref = np.zeros(p.shape)
    for k, th in enumerate(gm.theta):
        c, s = math.cos(th), math.sin(th)
        rr, cc = g.to_cell(X + c * bx - s * by, Y + s * bx + c * by)    # (B, H, W)
        inside = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
        ref[k] = np.where(inside, llf[np.clip(rr, 0, H - 1), np.clip(cc, 0, W - 1)],
                          floor).sum(axis=0)
    free = np.broadcast_to(g.cells == FREE, p.shape)        # the uniform prior's support
    lp = np.where(free, cfg.likelihood_power * ref, -np.inf)
    q = np.exp(lp - lp.max())
    q /= q.sum()
    # the fixed point rounds each beam by at most half a step: bound the log ratio
    _, scale = gm._fixed(ex.size)
    bound = 2 * cfg.likelihood_power * ex.size * 0.5 / scale + 1e-4
    big = q > 1e-6 * q.max()
    assert np.abs(np.log(p[big] / q[big])).max() <= bound
    assert ((p > 0) == (q > 0)).all()
    assert np.unravel_index(p.argmax(), p.shape) == np.unravel_index(q.argmax(), q.shape)


@pytest.mark.parametrize("pose", [(4.2, 1.1, 0.7), (1.3, 2.9, -2.0), (5.1, 3.2, -0.3),
                                  (0.8, 0.7, 1.5)])
def test_grid_perception_finds_a_ray_cast_pose(pose):
    """Global localization in one scan: 60 beams ray-cast exactly on the world's walls from a
    pose (snapped to a cell centre and a θ bin's centre, so that the belief holds it), and
    the uniform belief's posterior peaks within a cell and a θ bin of it."""
    from loctool.pipeline.markov import GridMarkov, GridMarkovConfig
    from loctool.pipeline.simulate import raycast
    from loctool.pipeline.worlds import World

    g = _small_grid()
    gm = GridMarkov(g, GridMarkovConfig(coarse_beams=0, prune=0.0), 8.0)
    xs, ys = g.centres()
    i0, j0 = g.to_cell(pose[0], pose[1])
    k0 = int((pose[2] + np.pi) // (2 * np.pi / 360))          # 1° bins from −π
    true = np.array([xs[j0], ys[i0], -np.pi + (k0 + 0.5) * np.pi / 180])
    assert g.cells[i0, j0] == FREE
    a = np.linspace(-np.pi, np.pi, 60, endpoint=False) + 0.01
    rng_, _ = raycast(World(_SMALL_WORLD), true[None, :2], true[2] + a[None], 8.0)
    assert np.isfinite(rng_).all()
    ex, ey = rng_[0] * np.cos(a), rng_[0] * np.sin(a)
    post, _ = gm.perceive(gm.uniform(), ex, ey)
    k, i, j = np.unravel_index(int(post.p.argmax()), post.p.shape)
    assert abs(i - i0) <= 1 and abs(j - j0) <= 1
    assert abs((k - k0 + 180) % 360 - 180) <= 1


def test_grid_action_update_moves_the_mass():
    """A belief concentrated in one cell moves by the odometry motion turned into its
    heading, keeps its mass, and spreads as the motion noise of mcl.sample_motion (Thrun's
    table 5.6, Monte Carlo from the cell's pose): in θ by its heading variance; in x and y
    alike (one separable blur per slice) by the larger of its along-track and cross-track
    variances, so never narrower than the motion model in either axis."""
    from loctool.pipeline.geometry import wrap_angle
    from loctool.pipeline.markov import GridMarkov, GridMarkovConfig
    from loctool.pipeline.mcl import odometry_decomposition, sample_motion

    g = _small_grid()
    cfg = GridMarkovConfig(prune=0.0)
    gm = GridMarkov(g, cfg, 6.0)
    xs, ys = g.centres()
    win = gm.gaussian(np.array([2.0, 2.5, np.radians(30.5)]), np.array([0.01, 0.01, 0.001]))
    assert (win.p > 1e-6 * win.p.max()).sum() == 1           # one cell: no spread before
    k, i, j = np.unravel_index(int(win.p.argmax()), win.p.shape)
    start = np.array([xs[win.c0 + j], ys[win.r0 + i], gm.theta[(win.t0 + k) % gm.T]])
    delta = np.array([0.9, 0.0, 0.2])
    moved = gm.predict(win, delta)
    assert moved.p.sum() == pytest.approx(1.0, abs=1e-5)
    p = moved.p / moved.p.sum()
    n, h, w = p.shape
    xs, ys = xs[moved.c0:moved.c0 + w], ys[moved.r0:moved.r0 + h]
    px, py = p.sum(axis=(0, 1)), p.sum(axis=(0, 2))
    mx, my = px @ xs, py @ ys
    vx, vy = px @ (xs - mx) ** 2, py @ (ys - my) ** 2
    cxy = ((ys - my)[:, None] * (xs - mx)[None, :] * p.sum(axis=0)).sum()
    th = gm.theta[(moved.t0 + np.arange(n)) % gm.T]
    pt = p.sum(axis=(1, 2))
    mt = np.arctan2(pt @ np.sin(th), pt @ np.cos(th))
    vt = pt @ wrap_angle(th - mt) ** 2
    # the oracle: the sampled motion model from the cell's pose
    rng = np.random.default_rng(11)
    q = sample_motion(np.tile(start, (200_000, 1)), delta, cfg.alpha, rng)
    rot1 = odometry_decomposition(delta)[0]
    u = np.array([np.cos(start[2] + rot1), np.sin(start[2] + rot1)])   # along-track
    d = q[:, :2] - q[:, :2].mean(axis=0)
    v_along, v_across = np.var(d @ u), np.var(d @ [-u[1], u[0]])
    assert v_along > 4 * v_across                  # the two models differ: the test tells
    q2, qt = g.resolution ** 2 / 12, gm.res_t ** 2 / 12
    assert mx == pytest.approx(q[:, 0].mean(), abs=0.02)
    assert my == pytest.approx(q[:, 1].mean(), abs=0.02)
    assert wrap_angle(mt - np.arctan2(np.sin(q[:, 2]).mean(), np.cos(q[:, 2]).mean())) == \
        pytest.approx(0.0, abs=0.01)
    assert vx == pytest.approx(max(v_along, v_across), rel=0.1, abs=q2)
    assert vy == pytest.approx(max(v_along, v_across), rel=0.1, abs=q2)
    assert abs(cxy) < 0.05 * vx
    assert vx > 0.9 * np.var(q[:, 0]) and vy > 0.9 * np.var(q[:, 1])
    assert vt == pytest.approx(np.var(wrap_angle(q[:, 2] - start[2])), rel=0.1, abs=qt)


def test_beam_model_ranges_match_exact_ray_casting():
    """open3d's ray casting against the grid's occupied cells agrees with exact ray-segment
    intersection on the world's walls; the rare misses graze a corner the rasterised
    cells round off."""
    from loctool.formats.worldio import read_world
    from loctool.pipeline.mcl import MclConfig, SensorModel
    from loctool.pipeline.simulate import raycast

    world = read_world(SAMPLE / "world.yaml")
    g = rasterise_segments(world.segments, 0.05)
    sm = SensorModel(g, MclConfig(model="beam"), 12.0)
    rng = np.random.default_rng(5)
    poses = np.column_stack([rng.uniform(1, 2, 50), rng.uniform(1, 11, 50),
                             rng.uniform(-np.pi, np.pi, 50)])       # the west corridor
    ang = np.linspace(-np.pi, np.pi, 36, endpoint=False)
    got = sm.expected_ranges(poses, ang)
    ref, _ = raycast(type(world)(world.segments), poses[:, :2], poses[:, 2:3] + ang[None, :],
                     12.0)
    ref = np.where(np.isfinite(ref), ref, 12.0)
    err = np.abs(got - ref)
    assert np.median(err) < 1e-3 and np.percentile(err, 95) < 0.01
    assert (err > 0.1).mean() < 0.03


@pytest.mark.slow
def test_mcl_beam_model_tracks_from_a_given_pose(loctool, tmp_path):
    out = tmp_path / "beam"
    r = loctool("localize", SAMPLE / "run_001" / "log.mcap", "--method", "mcl", "--map",
                SAMPLE / "world.yaml", "-o", out, "--initial-pose", "18.5,10.5,3.14159",
                "--set", "mcl.model=beam", "--set", "mcl.particles_fixed=1000",
                "--snapshots", "")
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["ate_rmse_m"] < 0.05 and m["converged_share"] > 0.95


@pytest.mark.slow
def test_topological_from_a_percept_topic(loctool, tmp_path):
    """Percepts read from a std_msgs/String topic instead of the laser: a log holding the
    corridor run's odometry and what a door detector would have said at each node."""
    from loctool.formats.logs import open_log
    from loctool.formats.logwriter import LogWriter
    from loctool.pipeline.worlds import _CORRIDOR

    sim = tmp_path / "sim"
    assert loctool("-q", "simulate", "corridor", "-o", sim).code == 0
    src = sim / "run_000" / "log.mcap"
    dst = tmp_path / "percepts.mcap"
    truth_t, truth_x = [], []
    with open_log(src) as r, LogWriter(dst, "mcap") as w:
        String = w.typestore.types["std_msgs/msg/String"]
        for topic, msgtype, log_ns, data, key in r.raw():
            if topic == "/scan":
                continue
            msg = r.deserialize(key, msgtype, data)
            w.write(topic, log_ns, msg)
            if topic == "/ground_truth":
                truth_t.append(log_ns)
                truth_x.append(msg.pose.position.x)
        t, x = np.array(truth_t), np.array(truth_x)
        feats = {}
        for fx, side, kind, _ in _CORRIDOR:
            feats.setdefault(fx, {"left": "nothing", "right": "nothing"})[side] = kind
        for fx, f in feats.items():
            for k in np.nonzero(np.diff(np.sign(x - fx)) != 0)[0]:   # passing the node
                east = x[k + 1] > x[k]
                pair = (f["left"], f["right"]) if east else (f["right"], f["left"])
                w.write("/percepts", int(t[k]), String(data=",".join(pair)))
        w.write("/percepts", int(t[5]), String(data="nothing,nothing"))    # ignored
    out = tmp_path / "topo"
    r = loctool("localize", dst, "--method", "topological", "--map", sim / "topological.yaml",
                "-o", out, "--set", "topological.percept_topic=/percepts")
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["events"] == 18 and m["correct_share_after_3"] >= 0.95
    # a percept the model does not know is a data error naming the topic
    bad = tmp_path / "bad.mcap"
    with LogWriter(bad, "mcap") as w:
        String = w.typestore.types["std_msgs/msg/String"]
        with open_log(src) as r:
            for topic, msgtype, log_ns, data, key in r.raw(["/odom"]):
                w.write(topic, log_ns, r.deserialize(key, msgtype, data))
        w.write("/percepts", int(t[100]), String(data="elevator,nothing"))
    r = loctool("localize", bad, "--method", "topological", "--map", sim / "topological.yaml",
                "-o", tmp_path / "b", "--set", "topological.percept_topic=/percepts")
    assert r.code == 1 and "/percepts" in r.err and "elevator" in r.err
