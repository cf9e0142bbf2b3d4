"""Unit tests of pipeline/markov.py against independent yardsticks (the office runs are in
test_multihyp.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage, stats

from loctool.pipeline.errors import DataError
from loctool.pipeline.gridmap import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from loctool.pipeline.mapfit import ConvergenceConfig
from loctool.pipeline.markov import (
    GridMarkov,
    Window,
    _add_shifted,
    _kernel,
    _taps,
    gm_snapshot,
    run_grid,
)
from tests.oracles import wrap


def GridMarkovConfig(**kw):
    """The config with σ_hit = 0.2 m unless given: the hand computations below (fields
    capped at 3σ + a cell = 0.75 m, their floors and scales) were written for it, the
    default before it became 0.1 m."""
    from loctool.pipeline.markov import GridMarkovConfig as Config
    return Config(**{"sigma_hit": 0.2, **kw})


RES = 0.15


def _box(h=14, w=18, origin=(0.0, 0.0)):
    """A room: a wall ring, a pillar, an unknown corner; 0.15 m cells."""
    cells = np.full((h, w), FREE, np.int8)
    cells[0, :] = cells[-1, :] = cells[:, 0] = cells[:, -1] = OCCUPIED
    cells[5:7, 7:9] = OCCUPIED
    cells[h - 4:h - 1, w - 4:w - 1] = UNKNOWN
    return OccupancyGrid(cells, RES, (origin[0], origin[1], 0.0))


def _gm(grid=None, range_max=3.0, **kw) -> GridMarkov:
    kw.setdefault("angular_resolution", 10.0)
    return GridMarkov(grid or _box(), GridMarkovConfig(**kw), range_max)


# -- kernels -------------------------------------------------------------------------------

@pytest.mark.parametrize("s, sigma, lo, hi", [
    (0.3, 1.2, -4, 4),     # [⌊0.3 − 3.6⌋, ⌈0.3 + 3.6⌉]; e^{−(4.3/1.2)²/2} = 1.6e-3 kept
    (0.0, 0.4, -1, 1),     # ±2 cells: e^{−12.5} < 1e-3 of the peak, dropped
    (-0.45, 3.0, -10, 9),  # 3σ = 9 cells; the range's end, 9.55 away (3.18σ), still kept
    (2.6, 0.7, 0, 5),      # [⌊0.5⌋, ⌈4.7⌉] = [0, 5]; e^{−(2.6/0.7)²/2} = 1.0098e-3: kept
])
def test_taps_are_a_sampled_gaussian(s, sigma, lo, hi):
    """_taps: integer offsets lo…hi and weights ∝ the normal density N(o; s, σ) (scipy)
    at them, normalised; offsets below 1e-3 of the peak or past 3σ (rounded out) left off."""
    o, w = _taps(s, sigma)
    assert o.tolist() == list(range(lo, hi + 1))
    assert w.dtype == np.float32
    want = stats.norm.pdf(o, s, sigma)
    np.testing.assert_allclose(w, want / want.sum(), rtol=2e-6)


def test_taps_keep_a_weight_just_above_one_thousandth():
    """σ chosen so the neighbours at ±1 weigh 1.0005e-3 of the peak: kept (1e-3 is the
    threshold), ±2 are dropped."""
    sigma = math.sqrt(0.5 / -math.log(1.0005e-3))     # e^{−1/(2σ²)} = 1.0005e-3
    o, w = _taps(0.0, sigma)
    assert o.tolist() == [-1, 0, 1]
    np.testing.assert_allclose(w, np.array([1.0005e-3, 1, 1.0005e-3]) / (1 + 2.001e-3),
                               rtol=1e-6)


def test_kernel_moves_mass_by_its_offsets():
    """_kernel as ndimage.convolve1d uses it: a unit mass at i ends at i + o with weight w,
    for offsets on one side (the kernel centred by zero padding) or both."""
    for off, wt in (([-1, 2], [0.25, 0.75]), ([1, 2, 3], [0.2, 0.3, 0.5]), ([-2], [1.0])):
        k = _kernel(np.array(off), np.array(wt, np.float32))
        assert k.dtype == np.float32 and k.size == 2 * max(abs(x) for x in off) + 1
        x = np.zeros(15, np.float32)
        x[7] = 1.0
        y = ndimage.convolve1d(x, k, mode="constant")
        want = np.zeros(15)
        want[7 + np.array(off)] = wt
        np.testing.assert_allclose(y, want, atol=1e-7)
    np.testing.assert_array_equal(_kernel(np.array([-1, 2]), np.array([0.25, 0.75],
                                                                      np.float32)),
                                  [0, 0.25, 0, 0, 0.75])


def test_add_shifted_against_a_loop():
    """dst[dy + i, dx + j] += wgt · src[i, j] for every pair inside both arrays, against a
    double loop, for shifts inside, across each edge and wholly outside, 2D and 3D."""
    rng = np.random.default_rng(0)
    src = rng.random((4, 5)).astype(np.float32)
    for dy, dx in ((0, 0), (2, 3), (-2, 1), (1, -3), (-1, -1), (5, 0), (0, 7), (-4, 0),
                   (0, -5), (6, 2), (3, 5)):
        for wgt in (1.0, 0.375):
            dst = rng.random((6, 7)).astype(np.float32)
            want = dst.astype(float).copy()
            for i in range(4):
                for j in range(5):
                    if 0 <= dy + i < 6 and 0 <= dx + j < 7:
                        want[dy + i, dx + j] += wgt * src[i, j]
            _add_shifted(dst, src, dy, dx, wgt)
            np.testing.assert_allclose(dst, want, rtol=1e-6)
    src3 = rng.random((2, 3, 3)).astype(np.float32)
    dst3 = np.zeros((2, 4, 4), np.float32)
    _add_shifted(dst3, src3, 1, 2, 2.0)
    want3 = np.zeros((2, 4, 4))
    want3[:, 1:4, 2:4] = 2.0 * src3[:, :3, :2]
    np.testing.assert_allclose(dst3, want3, rtol=1e-6)


# -- set-up, priors ------------------------------------------------------------------------

def test_grid_markov_set_up():
    """θ bins of 10° centred at −175° … 175°; the padded field holds the likelihood field
    inside and its minimum in a border of ⌈range_max / res⌉ + 2 cells; the documented
    refusals: another resolution, no free cell, too many cells."""
    from loctool.pipeline.gridmap import log_likelihood_field

    g = _box()
    cfg = GridMarkovConfig(angular_resolution=10.0)
    gm = GridMarkov(g, cfg, 3.0)
    assert (gm.H, gm.W, gm.T) == (14, 18, 36)
    np.testing.assert_allclose(gm.theta, np.radians(np.arange(-175, 180, 10)), rtol=1e-12)
    assert gm.res_t == pytest.approx(np.radians(10), rel=1e-12)
    assert gm.pad == 22                                   # ⌈3 / 0.15⌉ + 2
    llf = log_likelihood_field(g, cfg.sigma_hit, cfg.z_hit, cfg.z_rand, 3.0)
    assert gm.llpad.shape == (14 + 44, 18 + 44)
    np.testing.assert_array_equal(gm.llpad[22:36, 22:40], llf)
    border = np.ones(gm.llpad.shape, bool)
    border[22:36, 22:40] = False
    # off the map: the field at 3σ + a cell (0.75 m), by hand
    floor = math.log(cfg.z_hit * math.exp(-0.5 * (0.75 / cfg.sigma_hit) ** 2) + cfg.z_rand / 3.0)
    assert np.all(gm.llpad[border] == np.float32(floor))
    assert gm.ll_out == pytest.approx(floor, rel=1e-6)
    assert GridMarkov(g, GridMarkovConfig(angular_resolution=7.0), 3.0).T == 51   # 360/7
    with pytest.raises(DataError, match="resolution"):
        GridMarkov(OccupancyGrid(g.cells, 0.1), cfg, 3.0)
    GridMarkov(OccupancyGrid(g.cells, 0.15 + 5e-10), cfg, 3.0)
    walls = np.where(g.cells == FREE, UNKNOWN, g.cells).astype(np.int8)
    with pytest.raises(DataError, match="no free cell"):
        GridMarkov(OccupancyGrid(walls, RES), cfg, 3.0)
    import loctool.pipeline.markov as mk

    big = OccupancyGrid(np.zeros((2000, 2000), np.int8), RES)
    big.cells[0, 0] = OCCUPIED
    with pytest.raises(DataError, match="belief is more than"):
        GridMarkov(big, GridMarkovConfig(angular_resolution=1.0), 3.0)
    assert 2000 * 2000 * 360 > mk.MAX_BELIEF_CELLS >= 2000 * 2000 * 36


def test_uniform_prior_is_uniform_over_free_cells():
    """Every free cell of every θ slice holds 1 / (T · free cells), the rest 0."""
    gm = _gm()
    win = gm.uniform()
    assert (win.t0, win.r0, win.c0) == (0, 0, 0) and win.p.shape == (36, 14, 18)
    nfree = int((gm.grid.cells == FREE).sum())
    want = np.where(gm.grid.cells == FREE, 1.0 / (36 * nfree), 0.0)
    for k in (0, 17, 35):
        np.testing.assert_allclose(win.p[k], want, rtol=1e-5)
    assert win.p.flags.writeable and win.p.dtype == np.float32


def test_gaussian_prior_by_hand():
    """The Gaussian prior's window (4σ either way, whole cells, plus one) and its values
    ∝ N(x) N(y) N(θ − θ0 wrapped) at the cell centres (scipy.stats.norm), zero on walls; a
    pose off the free space is refused."""
    g = _box(origin=(-1.0, 0.5))
    gm = _gm(g)
    pose = np.array([0.32, 1.41, 3.05])          # cell (row ⌊0.91/0.15⌋ = 6, col 8)
    sigma = np.array([0.1, 0.15, 0.2])
    win = gm.gaussian(pose, sigma)
    # r = ⌈4 · 0.15 / 0.15⌉ + 1 = 5 cells: rows 1 … 11, cols 3 … 13; θ: ⌈4 · 0.2 / (π/18)⌉ = 5,
    # 11 slices centred on the bin of 3.05 rad (bin ⌊(3.05 + π)/(π/18)⌋ = 35), wrapping
    assert (win.r0, win.c0) == (1, 3) and win.p.shape == (11, 11, 11)
    assert win.t0 == (35 - 5) % 36
    xs, ys = g.centres()
    th = gm.theta[(win.t0 + np.arange(11)) % 36]
    assert th[5] == pytest.approx(np.radians(175))
    want = (stats.norm.pdf(wrap(th - pose[2]), 0, 0.2)[:, None, None]
            * stats.norm.pdf(ys[1:12], pose[1], 0.15)[None, :, None]
            * stats.norm.pdf(xs[3:14], pose[0], 0.1)[None, None, :])
    want *= (g.cells[1:12, 3:14] == FREE)[None]
    np.testing.assert_allclose(win.p, want / want.sum(), rtol=1e-5, atol=1e-12)
    # at the grid's edge the window is clipped; a θ spread wider than the circle is all of it
    # (slice k is θ bin k, as in the uniform prior)
    edge = gm.gaussian(np.array([-0.8, 0.7, 1.0]), np.array([0.2, 0.2, 3.0]))
    assert (edge.r0, edge.c0, edge.t0) == (0, 0, 0) and edge.p.shape == (36, 9, 9)   # 1+7+1
    assert int(edge.p.sum(axis=(1, 2)).argmax()) == 23        # ⌊(1 + π) / (π/18)⌋
    # the window's half width is 4 × the larger of σx and σy: ⌈4 · 0.3 / 0.15⌉ + 1 = 9
    wide = gm.gaussian(pose, np.array([0.3, 0.1, 0.1]))
    assert (wide.r0, wide.c0) == (0, 0) and wide.p.shape[1:] == (14, 18)
    assert wide.p.shape[0] == 2 * math.ceil(0.4 / gm.res_t) + 1
    assert edge.p.sum() == pytest.approx(1.0, rel=1e-5)
    with pytest.raises(DataError, match="free space"):
        gm.gaussian(np.array([-1.0 + 7.5 * RES, 0.5 + 5.5 * RES, 0.0]),
                    np.array([0.01, 0.01, 0.1]))                 # in the pillar


# -- action update -------------------------------------------------------------------------

def _moments(gm, win):
    """Means and variances of the window's x, y (m) and θ (rad, about the circular mean)."""
    p = win.p.astype(float) / win.p.sum()
    n, h, w = p.shape
    xs, ys = gm.grid.centres()
    xs, ys = xs[win.c0:win.c0 + w], ys[win.r0:win.r0 + h]
    th = gm.theta[(win.t0 + np.arange(n)) % gm.T]
    px, py, pt = p.sum(axis=(0, 1)), p.sum(axis=(0, 2)), p.sum(axis=(1, 2))
    mx, my = px @ xs, py @ ys
    mt = np.angle(pt @ np.exp(1j * th))
    return (np.array([mx, my, mt]),
            np.array([px @ (xs - mx) ** 2, py @ (ys - my) ** 2, pt @ wrap(th - mt) ** 2]))


def _point(gm, k, i, j):
    """A window holding all the mass in slice k, row i, column j."""
    p = np.zeros((1, 1, 1), np.float32)
    p[0, 0, 0] = 1.0
    return Window(p, k, i, j)


@pytest.mark.parametrize("delta, alpha", [
    ((0.5, 0.3, 1.2), (0.05, 0.02, 0.3, 0.08)),      # along-track spread the larger
    ((0.55, -0.25, -0.9), (0.4, 0.5, 0.01, 0.02)),   # cross-track spread the larger
    ((-0.45, 0.1, 0.35), (0.2, 0.1, 0.15, 0.05)),    # backwards
])
def test_predict_moves_a_point_mass_by_the_motion_model(delta, alpha):
    """One cell of mass moved by the odometry motion: the mean lands at the cell ⊕ motion
    (x, y to within the sampled Gaussian's bias, θ in whole bins of the turn); the mass is
    kept; the x and y variances are both the larger of Thrun's along-track variance
    α3 δtrans² + α4 (δrot1² + δrot2²) and the cross-track δtrans² (α1 δrot1² + α2 δtrans²)
    (table 5.6 linearised), the θ variance α1 (δrot1² + δrot2²) + 2 α2 δtrans² (the sum of
    the two rotations' variances), each plus the cell's own quantisation."""
    gm = _gm(_box(30, 30), alpha=alpha, angular_resolution=2.0)
    k, i, j = 40, 14, 15
    win = _point(gm, k, i, j)
    xs, ys = gm.grid.centres()
    start = np.array([xs[j], ys[i], gm.theta[k]])
    dx, dy, dth = delta
    trans = math.hypot(dx, dy)
    rot1 = math.atan2(dy, dx)
    if dx < 0:                                   # backwards: the heading of the travel
        rot1, trans = wrap(rot1 - math.pi), -trans
    rot2 = dth - rot1
    a1, a2, a3, a4 = alpha
    v_along = a3 * trans ** 2 + a4 * (rot1 ** 2 + rot2 ** 2)
    v_cross = trans ** 2 * (a1 * rot1 ** 2 + a2 * trans ** 2)
    v_xy = max(v_along, v_cross, (0.4 * RES) ** 2)
    v_t = max(a1 * (rot1 ** 2 + rot2 ** 2) + 2 * a2 * trans ** 2, (0.4 * gm.res_t) ** 2)
    out = gm.predict(win, np.array(delta))
    assert out.p.sum() == pytest.approx(1.0, abs=2e-5)
    m, v = _moments(gm, out)
    c, s = math.cos(start[2]), math.sin(start[2])
    end = start[:2] + [c * dx - s * dy, s * dx + c * dy]
    np.testing.assert_allclose(m[:2], end, atol=2e-3)
    turn = round((rot1 + rot2) / gm.res_t) * gm.res_t
    assert wrap(m[2] - start[2] - (rot1 + rot2)) == pytest.approx(0.0, abs=0.3 * gm.res_t)
    assert abs(wrap(m[2] - start[2] - turn)) < gm.res_t
    np.testing.assert_allclose(v[:2], v_xy, rtol=0.02)
    assert v[2] == pytest.approx(v_t, rel=0.03)
    # the window grows by the shift and 3σ (plus a cell) and holds all of the mass
    assert out.p.shape[1] <= 2 * (math.sqrt(v_xy) * 3 + abs(trans)) / RES + 5


def test_predict_small_noise_takes_the_least_blur():
    """Without motion noise the blur is min_blur cells in x, y and θ: the mass moves by whole
    cells (0.3 m = 2 cells east at heading 0) and spreads as a Gaussian of 0.4 cells
    sampled at the integers (scipy.stats.norm) in each axis."""
    gm = _gm(_box(20, 20), alpha=(0.0, 0.0, 0.0, 0.0), angular_resolution=10.0)
    k = 18                                         # θ = 5°: a heading of 5°
    win = _point(gm, k, 9, 6)
    out = gm.predict(win, np.array([0.3, 0.0, 0.0]))
    p = out.p / out.p.sum()
    n, h, w = p.shape
    # the motion in the heading of 5°: (0.2989, 0.0261) m = (1.993, 0.174) cells
    sx, sy = 0.3 * math.cos(math.radians(5)) / RES, 0.3 * math.sin(math.radians(5)) / RES
    cols = out.c0 + np.arange(w) - 6
    rows = out.r0 + np.arange(h) - 9
    slices = (out.t0 + np.arange(n) - k) % 36
    def g(o, mu):
        q = stats.norm.pdf(o, mu, 0.4)
        q = np.where(q >= 1e-3 * q.max(), q, 0)
        return q / q.sum()
    np.testing.assert_allclose(p.sum(axis=(0, 1)), g(cols, sx - round(sx)
                                                        + round(sx)), atol=2e-6)
    np.testing.assert_allclose(p.sum(axis=(0, 2)), g(rows, sy), atol=2e-6)
    np.testing.assert_allclose(p.sum(axis=(1, 2)), g(np.where(slices > 18, slices - 36,
                                                               slices), 0.0), atol=2e-6)


def test_predict_is_linear_and_shift_invariant():
    """The action update is a convolution: moving the mass one cell (or one slice) moves
    the result the same, and two cells' masses add (a brute-force sum of single cells)."""
    gm = _gm(_box(30, 30), alpha=(0.1, 0.05, 0.1, 0.05), angular_resolution=5.0)
    delta = np.array([0.4, 0.1, 0.3])
    a = gm.predict(_point(gm, 10, 12, 11), delta)
    a = Window(a.p.copy(), a.t0, a.r0, a.c0)
    b = gm.predict(_point(gm, 10, 13, 9), delta)
    assert (b.r0 - a.r0, b.c0 - a.c0, b.t0 - a.t0) == (1, -2, 0)
    np.testing.assert_allclose(b.p, a.p, atol=1e-8)
    # two cells of one slice at once: the sum of each alone
    p = np.zeros((1, 2, 3), np.float32)
    p[0, 0, 0], p[0, 1, 2] = 0.25, 0.75
    both = gm.predict(Window(p, 10, 12, 11), delta)
    both = Window(both.p.copy(), both.t0, both.r0, both.c0)   # predict reuses its buffer
    full = np.zeros((gm.T, 30, 30))
    for w_, (i, j) in ((0.25, (12, 11)), (0.75, (13, 13))):
        one = gm.predict(_point(gm, 10, i, j), delta)
        n, h, w = one.p.shape
        idx = (one.t0 + np.arange(n)) % gm.T
        full[idx, one.r0:one.r0 + h, one.c0:one.c0 + w] += w_ * one.p
    n, h, w = both.p.shape
    got = np.zeros_like(full)
    got[(both.t0 + np.arange(n)) % gm.T, both.r0:both.r0 + h, both.c0:both.c0 + w] = both.p
    np.testing.assert_allclose(got, full, atol=1e-7)
    # two slices: the turn and its blur on each, summed
    p = np.zeros((2, 1, 1), np.float32)
    p[:, 0, 0] = 0.5, 0.5
    two = gm.predict(Window(p, 71, 12, 11), delta)       # slices 71 and 0 (wrapping)
    two = Window(two.p.copy(), two.t0, two.r0, two.c0)
    full[:] = 0
    for k in (71, 0):
        one = gm.predict(_point(gm, k, 12, 11), delta)
        n, h, w = one.p.shape
        full[(one.t0 + np.arange(n)) % gm.T, one.r0:one.r0 + h, one.c0:one.c0 + w] += \
            0.5 * one.p
    n, h, w = two.p.shape
    got[:] = 0
    got[(two.t0 + np.arange(n)) % gm.T, two.r0:two.r0 + h, two.c0:two.c0 + w] = two.p
    np.testing.assert_allclose(got, full, atol=1e-7)


def test_predict_a_full_circle_of_slices_wraps():
    """A window holding every θ slice (a uniform prior) keeps every slice after the turn:
    the mass of slice k goes to slice k + turn (mod T) and the circle stays whole."""
    gm = _gm(_box(16, 16), alpha=(0.0, 0.0, 0.0, 0.0), angular_resolution=10.0)
    p = np.zeros((36, 1, 1), np.float32)
    p[:, 0, 0] = np.arange(36) + 1.0
    out = gm.predict(Window(p / p.sum(), 0, 8, 8), np.array([0.0, 0.0, math.radians(30)]))
    assert out.p.shape[0] == 36 and out.t0 == 0
    pt = out.p.sum(axis=(1, 2))
    # a turn of 3 whole bins and a blur of 0.4 bins: slice k + 3 holds mostly slice k
    q = stats.norm.pdf([-1, 0, 1], 0, 0.4)
    q /= q.sum()
    src = (np.arange(36) + 1.0) / p.sum()
    want = sum(qq * np.roll(src, 3 + o) for qq, o in zip(q, (-1, 0, 1)))
    np.testing.assert_allclose(pt, want, rtol=1e-5)


def test_predict_clips_mass_at_the_grid_edge():
    """Mass moved off the grid is lost (no wrapping in x and y), the window stays in it."""
    gm = _gm(_box(12, 12), alpha=(0.0, 0.0, 0.0, 0.0), angular_resolution=10.0)
    win = _point(gm, 18, 5, 10)                 # θ = 5°, near the east edge (column 11)
    out = gm.predict(win, np.array([0.45, 0.0, 0.0]))     # 3 cells east: off the grid
    assert out.c0 + out.p.shape[2] <= 12 and out.r0 >= 0
    assert out.p.sum() < 0.01
    west = gm.predict(_point(gm, 0, 5, 1), np.array([0.45, 0.0, 0.0]))   # θ = −175°
    assert west.c0 == 0 and west.p.sum() < 0.01


# -- perception update ---------------------------------------------------------------------

def test_offsets_by_hand():
    """End point cells of beams (ex, ey) turned into each heading, rounded to whole cells:
    at 90° (0.3, 0) m is 2 cells up, (0, 0.45) m 3 cells left."""
    gm = _gm()
    ox, oy = gm._offsets(np.array([math.pi / 2, 0.0, math.pi]), np.array([0.3, 0.0]),
                         np.array([0.0, 0.45]))
    assert ox.tolist() == [[0, -3], [2, 0], [-2, 0]]
    assert oy.tolist() == [[2, 0], [0, 3], [0, -3]]
    assert ox.dtype == np.int64 and oy.dtype == np.int64


def test_fixed_point_scale_by_hand():
    """The fixed-point field: 1024 steps a nat while nb beams fit int16 (nb · |ll_out| ·
    scale ≤ 32000), fewer as beams grow, int32 at 64 a nat once int16 would be coarser than
    1/4 nat; the table is the padded field rounded at that scale."""
    gm = _gm()
    L = -gm.ll_out            # the field's floor: d capped at 3σ + res = 0.75 m, 3.3776
    assert L == pytest.approx(-math.log(0.9 * math.exp(-0.5 * (0.75 / 0.2) ** 2) + 0.1 / 3),
                              rel=1e-6)
    t1, s1 = gm._fixed(1)
    assert s1 == 1024.0 and t1.dtype == np.int16
    np.testing.assert_array_equal(t1, np.rint(gm.llpad.astype(float) * 1024))
    t60, s60 = gm._fixed(60)
    assert s60 == pytest.approx(32000 / (60 * L), rel=1e-12) and t60.dtype == np.int16
    assert int(np.abs(t60.astype(int)).max()) * 60 <= 32000
    t_big, s_big = gm._fixed(4000)              # 32000 / (4000 L) = 2.35 < 4
    assert s_big == 64.0 and t_big.dtype == np.int32
    np.testing.assert_array_equal(t_big, np.rint(gm.llpad.astype(float) * 64))
    t_edge, s_edge = gm._fixed(int(32000 / (4 * L)))    # 2352 beams: scale just ≥ 4
    assert t_edge.dtype == np.int16 and 4.0 <= s_edge < 4.01
    assert gm._fixed(60)[0] is t60              # cached


def test_score_against_a_loop():
    """out += Σ_b table[pad + r0 + i + oy_b, pad + c0 + j + ox_b], by a loop over cells and
    beams; with assign the first beam overwrites, and no beams leave zeros."""
    gm = _gm()
    table, _ = gm._fixed(5)
    ox, oy = np.array([3, -2, 0, 7]), np.array([-1, 4, 0, -6])
    out = np.full((4, 6), 7, table.dtype)
    gm._score(out, 2, 5, ox, oy, table, assign=True)
    want = np.zeros((4, 6), int)
    for i in range(4):
        for j in range(6):
            for dx, dy in zip(ox, oy):
                want[i, j] += int(table[gm.pad + 2 + i + dy, gm.pad + 5 + j + dx])
    np.testing.assert_array_equal(out, want)
    gm._score(out, 2, 5, ox[:1], oy[:1], table)              # adds one more beam
    want += table[gm.pad + 2 - 1:gm.pad + 6 - 1, gm.pad + 5 + 3:gm.pad + 11 + 3]
    np.testing.assert_array_equal(out, want)
    gm._score(out, 2, 5, ox[:0], oy[:0], table, assign=True)
    assert not out.any()


def _endpoints(n=20, seed=3):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(0.3, 1.5, n)
    return r * np.cos(a), r * np.sin(a)


def _float_reference(gm, win, ex, ey, range_max=3.0):
    """log p(s | l) for every cell of the window, end points looked up cell by cell in the
    float field (outside the grid: its value at 3σ + a cell, by hand)."""
    from loctool.pipeline.gridmap import log_likelihood_field

    cfg, g = gm.cfg, gm.grid
    llf = log_likelihood_field(g, cfg.sigma_hit, cfg.z_hit, cfg.z_rand, range_max).astype(float)
    cap = 3 * cfg.sigma_hit + g.resolution
    floor = math.log(cfg.z_hit * math.exp(-0.5 * (cap / cfg.sigma_hit) ** 2)
                     + cfg.z_rand / range_max)
    n, h, w = win.p.shape
    ref = np.zeros((n, h, w))
    for kk in range(n):
        th = gm.theta[(win.t0 + kk) % gm.T]
        c, s = math.cos(th), math.sin(th)
        for i in range(h):
            for j in range(w):
                tot = 0.0
                for bx, by in zip(ex, ey):
                    rr = win.r0 + i + int(np.rint((s * bx + c * by) / RES))
                    cc = win.c0 + j + int(np.rint((c * bx - s * by) / RES))
                    inside = 0 <= rr < g.shape[0] and 0 <= cc < g.shape[1]
                    tot += llf[rr, cc] if inside else floor
                ref[kk, i, j] = tot
    return ref


def test_perceive_weights_a_window_and_reports_the_average_beam_likelihood():
    """A window (not the whole belief): the posterior ∝ prior · p(s|l)^β with the float
    reference's log p(s|l) (to the fixed point's rounding), and the monitor's average
    Σ p(l) p(s|l)^{1/B} / Σ p(l) (rtol of the rounding)."""
    gm = _gm(coarse_beams=0, prune=0.0)
    rng = np.random.default_rng(2)
    p = rng.random((3, 5, 6)).astype(np.float32) * (gm.grid.cells[3:8, 2:8] == FREE)
    p[1, 2, :] = 0                                # rows and slices without prior mass
    win = Window(p / p.sum(), 34, 3, 2)          # slices 34, 35, 0
    ex, ey = _endpoints()
    post, w_avg = gm.perceive(win, ex, ey)
    assert (post.t0, post.r0, post.c0) == (34, 3, 2)
    ref = _float_reference(gm, win, ex, ey)
    _, scale = gm._fixed(ex.size)
    q = win.p * np.exp(gm.cfg.likelihood_power * (ref - ref[win.p > 0].max()))
    live = win.p > 0
    bound = gm.cfg.likelihood_power * ex.size * 0.5 / scale * 2 + 1e-5
    assert np.abs(np.log(post.p[live] / q[live])).max() <= bound
    assert np.all(post.p[~live] == 0)
    assert post.p.max() <= 1.0 + 1e-6
    want = float((win.p * np.exp(ref / ex.size)).sum() / win.p.sum())
    assert w_avg == pytest.approx(want, rel=1.0 / scale)


def test_perceive_coarse_to_fine():
    """The coarse pass (a few beams first) with a margin too wide to discard anything gives
    the full posterior exactly; a narrow margin keeps the cells whose coarse log score
    β (B / b) Σ_{coarse beams} ll + log p is within margin · B / b of the best (the float
    reference with the evenly spaced beams 0, 6, 13, 19), and they keep their full
    posterior."""
    ex, ey = _endpoints()
    base = dict(coarse_beams=4, coarse_min_cells=0, prune=0.0)
    fine = _gm(coarse_beams=0, prune=0.0)
    win = fine.uniform()
    a, wa = fine.perceive(win, ex, ey)
    a_p = a.p.copy()
    wide = _gm(coarse_margin=1e6, **base)
    b, wb = wide.perceive(wide.uniform(), ex, ey)
    np.testing.assert_array_equal(b.p, a_p)
    assert wb == wa
    # cells scored: the free cells' box (rows 1-12, columns 1-16) in each of 36 slices, and
    # with the coarse pass first the whole 14 × 18 window too
    assert fine.cells_updated == 36 * 12 * 16
    assert wide.cells_updated == 36 * 14 * 18 + 36 * 12 * 16
    narrow = _gm(coarse_margin=0.5, **base)
    c, _ = narrow.perceive(narrow.uniform(), ex, ey)
    sel = [0, 6, 13, 19]
    u = narrow.uniform()
    ref = _float_reference(narrow, u, ex[sel], ey[sel])
    with np.errstate(divide="ignore"):
        score = np.log(u.p) + narrow.cfg.likelihood_power * 20 / 4 * ref
    keep = score > score.max() - 0.5 * 20 / 4
    _, scale = narrow._fixed(20)
    slack = narrow.cfg.likelihood_power * 20 / 4 * 4 * 0.5 / scale + 1e-4
    sure_in = score > score.max() - 0.5 * 20 / 4 + 2 * slack
    sure_out = score < score.max() - 0.5 * 20 / 4 - 2 * slack
    assert sure_in.sum() >= 1 and sure_out.sum() > 0.9 * keep.size - keep.sum()
    assert np.all(c.p[sure_out] == 0) and np.all(c.p[sure_in] > 0)
    ratio = c.p[c.p > 0] / a_p[c.p > 0]          # unnormalised: scaled by another top
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-6)
    # the window must be larger than coarse_min_cells, and the scan than coarse_beams
    big = _gm(coarse_margin=0.5, coarse_beams=4, coarse_min_cells=36 * 14 * 18, prune=0.0)
    d, _ = big.perceive(big.uniform(), ex, ey)
    np.testing.assert_array_equal(d.p, a_p)
    mid = _gm(coarse_margin=0.5, coarse_beams=4, coarse_min_cells=1000, prune=0.0)
    m_, _ = mid.perceive(mid.uniform(), ex, ey)                  # 36 · 14 · 18 > 1000
    np.testing.assert_array_equal(m_.p > 0, c.p > 0)
    few = _gm(coarse_margin=0.5, coarse_beams=20, coarse_min_cells=0, prune=0.0)
    e, _ = few.perceive(few.uniform(), ex, ey)
    np.testing.assert_array_equal(e.p, a_p)


def test_perceive_refuses_an_empty_window():
    """A window without mass is a data error."""
    gm = _gm(coarse_beams=0)
    ex, ey = _endpoints(5)
    with pytest.raises(DataError, match="ruled out"):
        gm.perceive(Window(np.zeros((2, 3, 3), np.float32), 0, 2, 2), ex, ey)


def test_perceive_monitor_subsamples_a_large_window():
    """A window of more than 10⁶ cells: the average per-beam likelihood is taken on a
    subsample and agrees with the full one to about a percent."""
    g = _box(60, 60)
    gm = GridMarkov(g, GridMarkovConfig(angular_resolution=1.0, coarse_beams=0), 3.0)
    ex, ey = _endpoints(6)
    win = gm.uniform()
    assert win.p.size > 10 ** 6
    post, w_avg = gm.perceive(win, ex, ey)
    # the whole window's average by the float reference's per-slice sums is costly: use the
    # full-resolution posterior's identity Σ p(l) exp(ll/B) over a 36-bin θ belief instead
    small = GridMarkov(g, GridMarkovConfig(angular_resolution=10.0, coarse_beams=0), 3.0)
    _, w10 = small.perceive(small.uniform(), ex, ey)
    assert w_avg == pytest.approx(w10, rel=0.05)


# -- pruning, mixing, estimates ------------------------------------------------------------

def _shortest_arc(ts, T):
    """The shortest run of consecutive slices mod T holding every slice in ts, by trying
    every start and length."""
    for length in range(1, T + 1):
        for start in range(T):
            if all((t - start) % T < length for t in ts):
                return start, length
    raise AssertionError


def test_prune_drops_small_cells_and_crops_circularly():
    """Cells below prune × max go; the window shrinks to the rows and columns left and to
    the shortest circular run of θ slices left (by enumeration), renormalised."""
    gm = _gm(prune=0.01)
    rng = np.random.default_rng(4)
    p = np.zeros((36, 14, 18), np.float32)
    p[35, 4, 5] = 1.0
    p[0, 6, 9] = 0.5
    p[2, 9, 6] = 0.0101
    p[3, 3, 3] = 0.0099                          # below 0.01 of the max: dropped
    p[20, 10, 12] = 0.005
    p += rng.random(p.shape).astype(np.float32) * 1e-4
    out = gm.prune(Window(p, 0, 0, 0))
    kept = p >= 0.01 * p.max()
    start, length = _shortest_arc(np.nonzero(kept.any(axis=(1, 2)))[0], 36)
    assert (out.t0, out.p.shape[0]) == (start, length) == (35, 4)
    assert (out.r0, out.c0) == (4, 5) and out.p.shape[1:] == (6, 5)
    want = np.where(kept, p, 0)[(35 + np.arange(4)) % 36][:, 4:10, 5:10]
    np.testing.assert_allclose(out.p, want / want.sum(), rtol=1e-6)
    assert out.p.flags.c_contiguous and out.p.dtype == np.float32
    # a window of part of the circle keeps its own slice order
    part = gm.prune(Window(p[[34, 35, 0, 1]], 34, 0, 0))
    assert (part.t0, part.p.shape[0]) == (35, 2)
    # the run may be the wrap-free one too
    q = np.zeros((36, 14, 18), np.float32)
    q[10, 5, 5] = q[14, 6, 6] = 1.0
    w = gm.prune(Window(q, 0, 0, 0))
    assert (w.t0, w.p.shape) == (10, (5, 2, 2))
    # prune = 0 keeps all, empty rows, columns and slices too
    p[:, 0, :] = p[:, :, 0] = p[7] = 0
    z = _gm(prune=0.0).prune(Window(p, 0, 0, 0))
    assert z.p.shape == p.shape and (z.r0, z.c0) == (0, 0)
    back = np.zeros_like(p)
    back[(z.t0 + np.arange(36)) % 36] = z.p            # the whole circle, from any slice
    np.testing.assert_allclose(back, p / p.sum(), rtol=1e-6)


def test_mix_uniform_is_the_convex_combination():
    """share × uniform + (1 − share) × window / its mass, on the whole grid."""
    gm = _gm()
    rng = np.random.default_rng(9)
    p = rng.random((3, 4, 5)).astype(np.float32)
    out = gm.mix_uniform(Window(p, 35, 2, 3), 0.3)
    assert (out.t0, out.r0, out.c0) == (0, 0, 0) and out.p.shape == (36, 14, 18)
    nfree = (gm.grid.cells == FREE).sum()
    want = np.broadcast_to(np.where(gm.grid.cells == FREE, 0.3 / (36 * nfree), 0.0),
                           (36, 14, 18)).copy()
    want[[35, 0, 1], 2:6, 3:8] += 0.7 * p / p.sum()
    np.testing.assert_allclose(out.p, want / want.sum(), rtol=1e-5)
    assert out.p.sum() == pytest.approx(1.0, rel=1e-6)


def test_estimate_of_two_cells_by_hand():
    """Mass 3/4 and 1/4 in two neighbouring cells (one column, one slice apart): the mean
    pose, the marginal variances (3/16 res², 0 in y, plus res²/12), the covariance's
    x-y term 0, the heading spread sqrt(−2 ln R) with R the mean resultant length."""
    gm = _gm(_box(origin=(-1.0, 0.5)))
    p = np.zeros((2, 3, 3), np.float32)
    p[0, 1, 1], p[1, 1, 2] = 0.75, 0.25
    win = Window(p, 35, 4, 6)
    pose, cov, spread = gm.estimate(win)
    xs, ys = gm.grid.centres()
    x0, y0 = xs[7], ys[5]
    th0, th1 = math.radians(175), math.radians(-175)
    R = abs(0.75 * np.exp(1j * th0) + 0.25 * np.exp(1j * th1))
    np.testing.assert_allclose(pose[:2], [x0 + 0.25 * RES, y0], rtol=1e-7)
    assert wrap(pose[2] - np.angle(0.75 * np.exp(1j * th0) + 0.25 * np.exp(1j * th1))) == \
        pytest.approx(0.0, abs=1e-6)
    st = math.sqrt(-2 * math.log(R))
    want = np.diag([3 / 16 * RES ** 2 + RES ** 2 / 12, RES ** 2 / 12,
                    st ** 2 + gm.res_t ** 2 / 12])
    np.testing.assert_allclose(cov, want, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(spread, [math.sqrt(3 / 16) * RES, st], rtol=1e-5)


def test_estimate_refines_the_mode_locally():
    """The pose is the mean of the 5 × 5 × 5 cells around the most likely one: mass three
    columns away is left out of it, but counts in the covariance and spread (numpy's
    weighted moments); the x-y covariance term of a diagonal pair."""
    gm = _gm()
    p = np.zeros((5, 6, 8), np.float32)
    p[0, 0, 0] = 0.5                    # the mode, at the window's corner
    p[1, 1, 2] = 0.2                    # in its neighbourhood
    p[4, 4, 5] = 0.3                    # 3 slices, 4 rows, 5 columns away: outside
    win = Window(p, 10, 3, 2)
    pose, cov, spread = gm.estimate(win)
    xs, ys = gm.grid.centres()
    th = gm.theta
    x = np.array([xs[2], xs[4], xs[7]])
    y = np.array([ys[3], ys[4], ys[7]])
    t = np.array([th[10], th[11], th[14]])
    w = np.array([0.5, 0.2, 0.3])
    near = w[:2] / 0.7
    np.testing.assert_allclose(pose, [near @ x[:2], near @ y[:2],
                                      np.angle(near @ np.exp(1j * t[:2]))], rtol=1e-6)
    c = np.cov(np.vstack([x, y]), aweights=w, bias=True)
    np.testing.assert_allclose(cov[:2, :2], c + np.eye(2) * RES ** 2 / 12, rtol=1e-5)
    assert cov[0, 2] == cov[1, 2] == cov[2, 0] == cov[2, 1] == 0.0
    R = abs(w @ np.exp(1j * t))
    assert spread[0] == pytest.approx(math.sqrt(c[0, 0] + c[1, 1]), rel=1e-5)
    assert spread[1] == pytest.approx(math.sqrt(-2 * math.log(R)), rel=1e-5)
    assert cov[2, 2] == pytest.approx(spread[1] ** 2 + gm.res_t ** 2 / 12, rel=1e-6)
    # a belief spread evenly over the whole circle: R = 0, the spread is capped, not NaN
    q = np.ones((36, 1, 1), np.float32) / 36
    _, _, sp = gm.estimate(Window(q, 0, 5, 5))
    assert abs(np.exp(1j * gm.theta).mean()) < 1e-15             # R is rounding only
    assert sp[1] == pytest.approx(math.sqrt(-2 * math.log(1e-12)), rel=1e-9)


# -- the filter ----------------------------------------------------------------------------

_ROOM = np.array([[0, 0, 4.5, 0], [4.5, 0, 4.5, 3], [4.5, 3, 0, 3], [0, 3, 0, 0],
                  [1.5, 1.0, 2.1, 1.6]])


def _scans(truth, angles, range_max):
    """Ranges ray-cast exactly on the room's walls from each true pose, as end points."""
    from loctool.pipeline.simulate import raycast
    from loctool.pipeline.worlds import World

    r, _ = raycast(World(_ROOM), truth[:, :2], truth[:, 2:3] + angles[None], range_max)
    r = np.where(np.isfinite(r), r, np.nan)
    return r * np.cos(angles)[None], r * np.sin(angles)[None]


def test_run_grid_tracks_a_short_drive():
    """From a given pose, scans ray-cast on the room's walls along a straight drive with a
    turn: the estimate stays within a cell and a θ bin of the truth; scans between updates
    are dead-reckoned from the last estimate (compose2); snapshots are the belief's x-y
    marginal at the scans asked for."""
    from loctool.pipeline.geometry import compose2
    from loctool.pipeline.gridmap import rasterise_segments

    g = rasterise_segments(_ROOM, RES, margin=0.3)
    S = 14
    truth = np.zeros((S, 3))
    truth[0] = [1.0, 2.3, -0.2]
    deltas = np.zeros((S, 3))
    deltas[1:] = [0.12, 0.0, 0.05]
    for k in range(1, S):
        truth[k] = compose2(truth[k - 1], deltas[k])
    ang = np.linspace(-np.pi, np.pi, 30, endpoint=False)
    ex, ey = _scans(truth, ang, 6.0)
    ex[3, :5] = np.nan                                 # a few beams without end points
    cfg = GridMarkovConfig(angular_resolution=4.0, update_min_d=0.2, update_min_a=1.0,
                           coarse_min_cells=0, alpha=(0.02, 0.01, 0.02, 0.01))
    import time

    t = time.perf_counter()
    res = run_grid(deltas, ex, ey, 6.0, g, cfg,
                   initial=(truth[0], np.array([0.2, 0.2, 0.1])), snapshot_at=(0, 7))
    t = time.perf_counter() - t
    assert res.updated.tolist() == [True, False] + [True, False] * 6
    err = np.hypot(*(res.poses[:, :2] - truth[:, :2]).T)
    assert err.max() < 1.5 * RES
    assert np.abs(wrap(res.poses[:, 2] - truth[:, 2])).max() < math.radians(6)
    for k in np.nonzero(~res.updated)[0]:
        np.testing.assert_allclose(res.poses[k], compose2(res.poses[k - 1], deltas[k]),
                                   atol=1e-12)
        assert res.count[k] == 0
    assert np.all(res.count[res.updated] > 0)
    assert sorted(res.snapshots) == [0, 8]
    belief, shape = res.snapshots[8]
    assert shape == g.shape and belief.shape == g.shape and belief.min() >= 0
    i, j = np.unravel_index(int(belief.argmax()), g.shape)
    r, c = g.to_cell(truth[8, 0], truth[8, 1])
    assert abs(i - r) <= 1 and abs(j - c) <= 1
    assert res.recoveries == []
    assert res.converged[res.updated][-1]
    np.testing.assert_array_equal(res.converged,
                                  (res.spread[:, 0] < 0.3) & (res.spread[:, 1] < 0.15))
    assert 0 < res.work_s <= t
    assert np.all(np.linalg.eigvalsh(res.covariances) > 0)


def test_run_grid_recovers_with_uniform_mass_when_the_scans_disagree():
    """Scans of the room from a pose far from the given start: the average beam likelihood
    drops, uniform mass is mixed in (a recovery recorded) and the estimate finds the truth."""
    from loctool.pipeline.gridmap import rasterise_segments

    g = rasterise_segments(_ROOM, RES, margin=0.3)
    S = 30
    truth = np.tile([3.4, 0.8, 2.0], (S, 1))
    ang = np.linspace(-np.pi, np.pi, 30, endpoint=False)
    ex, ey = _scans(truth, ang, 6.0)
    deltas = np.zeros((S, 3))
    cfg = GridMarkovConfig(angular_resolution=6.0, update_min_d=0.0, update_min_a=0.0,
                           alpha_fast=0.5, alpha_slow=0.01,
                           convergence=ConvergenceConfig(recovery="augmented"))
    good = np.tile(_scans(np.array([[1.0, 2.3, 0.0]]), ang, 6.0), (1, 1, 1))
    ex[:5], ey[:5] = good[0], good[1]                 # the first scans agree with the start
    res = run_grid(deltas, ex, ey, 6.0, g, cfg,
                   initial=(np.array([1.0, 2.3, 0.0]), np.array([0.1, 0.1, 0.05])))
    assert len(res.recoveries) >= 1 and res.recoveries[0] >= 5
    assert np.hypot(*(res.poses[-1, :2] - truth[-1, :2])) < 2 * RES


def test_gm_snapshot_places_the_window():
    """The x-y marginal of a window, placed at its rows and columns of the whole grid."""
    gm = _gm()
    p = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    out, shape = gm_snapshot(gm, Window(p, 5, 7, 9))
    assert shape == (14, 18) and out.shape == (14, 18)
    np.testing.assert_array_equal(out[7:10, 9:13], p[0] + p[1])
    assert out.sum() == p.sum()


def test_config_validation():
    """GridMarkovConfig refuses z_hit + z_rand = 0, an α below 0, alpha_slow > alpha_fast."""
    for kw in (dict(z_hit=0.0, z_rand=0.0), dict(alpha=(0.1, -0.1, 0.1, 0.1)),
               dict(alpha_slow=0.2, alpha_fast=0.1), dict(initial_sigma=(0.1, 0.1, -0.1))):
        with pytest.raises(ValueError):
            GridMarkovConfig(**kw)
    GridMarkovConfig(z_hit=0.0, z_rand=0.1)


def test_run_grid_without_end_points_keeps_the_prior_and_moves_it(progress_log):
    """Scans without any end point (NaN; or only ey NaN): no perception update, so the
    first estimate is the Gaussian prior's (mean at the given pose, variance σ² plus the
    cell's res²/12: the first scan is not predicted), the second is moved by the odometry
    (0.3 m ahead at heading 0) and blurred; convergence needs both spreads below their
    thresholds; the progress bar is labelled, sized and ticked per scan."""
    g = _box(40, 40)
    xs, ys = g.centres()
    pose = np.array([xs[25], ys[24], math.radians(5)])     # a cell centre, a θ bin centre
    ex = np.full((3, 4), np.nan)
    ey = np.full((3, 4), np.nan)
    ex[:, :2] = 0.5                                        # x only: not an end point
    deltas = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, 0.0]])
    sig = np.array([0.3, 0.3, 0.05])
    cfg = GridMarkovConfig(angular_resolution=10.0, update_min_d=0.0, update_min_a=0.0,
                           converged_spread=0.1, converged_heading=0.1, prune=0.0)
    res = run_grid(deltas, ex, ey, 3.0, g, cfg, initial=(pose, sig), progress=progress_log)
    assert res.updated.tolist() == [True, True, True]
    np.testing.assert_allclose(res.poses[0], pose, atol=1e-6)
    assert res.covariances[0, 0, 0] == pytest.approx(0.09 + RES ** 2 / 12, rel=2e-3)
    assert res.covariances[0, 1, 1] == pytest.approx(0.09 + RES ** 2 / 12, rel=2e-3)
    np.testing.assert_allclose(res.poses[1, :2], pose[:2] + [0.3, 0.0], atol=0.02)
    assert res.covariances[1, 0, 0] > res.covariances[0, 0, 0] + 0.003    # the blur
    assert res.spread[0, 0] == pytest.approx(math.sqrt(0.18), rel=2e-3)
    # the position spread (0.42 m) is over 0.1, the heading's (0.05 rad) under: not converged
    assert res.spread[0, 1] < 0.1 and not res.converged.any()
    assert res.count.tolist() == [0, 0, 0]
    bar, = progress_log.bars
    assert (bar["label"], bar["total"], bar["done"]) == ("grid", 3, 3)
    assert bar["counters"]["cells"] == 0
    assert bar["counters"]["spread_m"] == pytest.approx(res.spread[-1, 0])
    # looser thresholds: concentrated enough, but a scan without end points says nothing of
    # the map fit (NaN), so not converged either
    loose = run_grid(deltas[:1], ex[:1], ey[:1], 3.0, g,
                     GridMarkovConfig(angular_resolution=10.0, converged_spread=0.5,
                                      converged_heading=0.1), initial=(pose, sig))
    assert loose.mode_mass[0] > 0.9 and np.isnan(loose.fit[0])
    assert loose.converged.tolist() == [False]


def _lost_scans(S, good, seed=0):
    """S scans: the first ``good`` ray-cast from (1.0, 2.3, 0) in the room, the rest end
    points scattered at random (they fit no pose)."""
    truth = np.tile([1.0, 2.3, 0.0], (S, 1))
    ang = np.linspace(-np.pi, np.pi, 24, endpoint=False)
    ex, ey = _scans(truth, ang, 6.0)
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.2, 2.0, (S - good, ang.size))
    ex[good:], ey[good:] = r * np.cos(ang), r * np.sin(ang)
    return ex, ey


def test_run_grid_records_a_recovery_at_most_every_21_scans():
    """Scans that fit nowhere after five good ones: uniform mass is mixed in at every scan
    while the fast average stays below the slow one, but a recovery is recorded only when
    more than 20 scans have passed since the last one recorded: 21 scans apart."""
    from loctool.pipeline.gridmap import rasterise_segments

    g = rasterise_segments(_ROOM, 0.3, margin=0.3)
    S = 50
    ex, ey = _lost_scans(S, 5)
    cfg = GridMarkovConfig(resolution=0.3, angular_resolution=30.0, update_min_d=0.0,
                           update_min_a=0.0, alpha_fast=0.5, alpha_slow=0.001,
                           convergence=ConvergenceConfig(recovery="augmented"))
    res = run_grid(np.zeros((S, 3)), ex, ey, 6.0, g, cfg,
                   initial=(np.array([1.0, 2.3, 0.0]), np.array([0.1, 0.1, 0.05])))
    rec = res.recoveries
    assert len(rec) == 3 and rec[0] >= 5
    assert np.diff(rec).tolist() == [21] * (len(rec) - 1)


def test_estimate_neighbourhood_is_two_cells_either_way():
    """The mode's neighbourhood reaches two cells (slices) either way in every axis, not
    three: mass at distance 2 on each side enters the pose, mass at distance 3 does not
    (weighted means by hand over the cells listed)."""
    gm = _gm(_box(20, 20))
    p = np.zeros((7, 7, 7), np.float32)
    p[3, 3, 3] = 0.4
    inside = {(1, 3, 3): 0.05, (5, 3, 3): 0.09, (3, 1, 3): 0.06, (3, 5, 3): 0.03,
              (3, 3, 1): 0.08, (3, 3, 5): 0.02}
    outside = {(0, 3, 3): 0.04, (6, 3, 3): 0.07, (3, 0, 3): 0.05, (3, 6, 3): 0.02,
               (3, 3, 0): 0.06, (3, 3, 6): 0.03}
    for cell, v in {**inside, **outside}.items():
        p[cell] = v
    win = Window(p, 20, 4, 5)
    pose, _, _ = gm.estimate(win)
    xs, ys = gm.grid.centres()
    cells = [(3, 3, 3), *inside]
    w = np.array([0.4, *inside.values()])
    w /= w.sum()
    x = np.array([xs[5 + j] for _, _, j in cells])
    y = np.array([ys[4 + i] for _, i, _ in cells])
    t = np.array([gm.theta[20 + k] for k, _, _ in cells])
    np.testing.assert_allclose(pose, [w @ x, w @ y, np.angle(w @ np.exp(1j * t))], rtol=1e-6)


def test_estimate_of_an_unnormalised_window():
    """perceive hands estimate an unnormalised window: 3.7 × the belief gives the same
    pose, covariance and spread."""
    gm = _gm()
    rng = np.random.default_rng(12)
    p = rng.random((4, 5, 6)).astype(np.float32)
    a = gm.estimate(Window(p / p.sum(), 30, 3, 4))
    b = gm.estimate(Window(p / p.sum() * np.float32(3.7), 30, 3, 4))
    for x, y in zip(a, b):
        np.testing.assert_allclose(y, x, rtol=1e-5, atol=1e-12)


@pytest.mark.parametrize("n, t0, turn", [(34, 5, 0), (35, 5, 0), (30, 5, 0), (35, 5, 36),
                                         (33, 2, 36)])
def test_predict_window_never_holds_more_than_the_circle(n, t0, turn):
    """A window of n slices blurred over ±1 slice: n + 2 slices while that is less than the
    circle, else the whole circle from slice 0 (as the uniform prior lays it out), each
    θ bin holding the mass turned into it (a loop over the slices). A turn of 36° = 3.6
    bins scatters each slice's mass onto the bins 3, 4, 5 ahead as N(o; 3.6, 0.4) (o = 2
    is below 1e-3 of the peak, o = 5 at 3.6e-3 above)."""
    gm = _gm(_box(16, 16), alpha=(0.0, 0.0, 0.0, 0.0), angular_resolution=10.0)
    rng = np.random.default_rng(n)
    p = np.zeros((n, 1, 1), np.float32)
    p[:, 0, 0] = rng.uniform(0.5, 1.0, n)
    p /= p.sum()
    out = gm.predict(Window(p, t0, 8, 8), np.array([0.0, 0.0, math.radians(turn)]))
    taps = ((-1, 0, 1), stats.norm.pdf([-1, 0, 1], 0, 0.4)) if turn == 0 else \
        ((3, 4, 5), stats.norm.pdf([3, 4, 5], 3.6, 0.4))
    want_n = min(n + taps[0][-1] - taps[0][0], 36)
    assert out.p.shape[0] == want_n
    if want_n == 36:
        assert out.t0 == 0
    q = np.array(taps[1]) / np.sum(taps[1])
    want = np.zeros(36)
    for k in range(n):
        for o, qq in zip(taps[0], q):
            want[(t0 + k + o) % 36] += qq * p[k, 0, 0]
    got = np.zeros(36)
    np.add.at(got, (out.t0 + np.arange(out.p.shape[0])) % 36, out.p.sum(axis=(1, 2)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-9)


def test_predict_blur_loses_the_mass_past_the_grid_edge():
    """A cell of mass in the last column (row) without motion: the blur's tap past the
    edge is lost, not folded back: 1 − N(1; 0, 0.4) / Σ_{o=−1..1} N(o; 0, 0.4) is kept."""
    gm = _gm(_box(12, 12), alpha=(0.0, 0.0, 0.0, 0.0), angular_resolution=10.0)
    q = stats.norm.pdf([-1, 0, 1], 0, 0.4)
    kept = 1 - q[2] / q.sum()
    east = gm.predict(_point(gm, 18, 5, 11), np.zeros(3))
    assert east.p.sum() == pytest.approx(kept, rel=1e-5)
    north = gm.predict(_point(gm, 18, 11, 5), np.zeros(3))
    assert north.p.sum() == pytest.approx(kept, rel=1e-5)


def test_predict_keeps_mass_moved_into_row_and_column_zero():
    """Mass moved to the grid's first row or column stays (the window may start there)."""
    gm = _gm(_box(12, 12), alpha=(0.0, 0.0, 0.0, 0.0), angular_resolution=10.0)
    south = gm.predict(_point(gm, 9, 2, 6), np.array([0.3, 0.0, 0.0]))    # θ = −85°
    assert south.r0 == 0 and south.p.sum() > 0.9
    west = gm.predict(_point(gm, 0, 6, 2), np.array([0.3, 0.0, 0.0]))     # θ = −175°
    assert west.c0 == 0 and west.p.sum() > 0.9


# -- boundaries, messages, work arrays, the monitor's sample -------------------------------

def test_config_errors_are_one_line_and_name_the_key():
    """GridMarkovConfig's cross-field errors: one line each, naming the keys (the messages
    written out by hand); alpha_slow equal to alpha_fast is allowed (<=, not <)."""
    cases = (
        (dict(z_hit=0.0, z_rand=0.0),
         "z_hit + z_rand must be > 0 (the likelihood of every scan would be 0)"),
        (dict(alpha=(0.1, -0.1, 0.1, 0.1)), "alpha values must be >= 0, got [0.1, -0.1, 0.1, 0.1]"),
        (dict(initial_sigma=(0.1, 0.1, -0.1)),
         "initial_sigma values must be >= 0, got [0.1, 0.1, -0.1]"),
        (dict(alpha_slow=0.2, alpha_fast=0.1),
         "alpha_slow (0.2) must be <= alpha_fast (0.1); raise alpha_fast or lower alpha_slow"),
    )
    for kw, msg in cases:
        with pytest.raises(ValueError) as err:
            GridMarkovConfig(**kw)
        assert str(err.value) == msg and "\n" not in msg
    cfg = GridMarkovConfig(alpha_slow=0.05, alpha_fast=0.05)
    assert cfg.alpha_slow == cfg.alpha_fast == 0.05


def test_grid_markov_limits_are_inclusive():
    """The resolution check's tolerance 1e-9 m is inclusive: cells of 2e-9 m against a belief
    of 1e-9 m differ by exactly the double 1e-9 (2d − d = d) and are accepted. A belief of
    exactly MAX_BELIEF_CELLS cells (250 × 400 × 2500, 0.144°) is accepted, one row more
    (251 × 400 × 2500) refused. The padded field is float32 like the belief (memory)."""
    import loctool.pipeline.markov as mk

    tiny = np.full((3, 3), FREE, np.int8)
    tiny[0, 0] = OCCUPIED
    assert 2e-9 - 1e-9 == 1e-9
    gm = GridMarkov(OccupancyGrid(tiny, 2e-9), GridMarkovConfig(resolution=1e-9), 1e-8)
    assert gm.pad == 7                                    # ⌈1e-8 / 2e-9⌉ + 2
    with pytest.raises(DataError, match="resolution"):
        GridMarkov(OccupancyGrid(tiny, 3e-9), GridMarkovConfig(resolution=1e-9), 1e-8)
    cfg = GridMarkovConfig(angular_resolution=0.144)
    assert 250 * 400 * 2500 == mk.MAX_BELIEF_CELLS
    cells = np.full((250, 400), FREE, np.int8)
    cells[0, 0] = OCCUPIED
    gm = GridMarkov(OccupancyGrid(cells, RES), cfg, 3.0)
    assert gm.T == 2500 and gm.llpad.dtype == np.float32
    cells = np.full((251, 400), FREE, np.int8)
    cells[0, 0] = OCCUPIED
    with pytest.raises(DataError, match="belief is more than"):
        GridMarkov(OccupancyGrid(cells, RES), cfg, 3.0)


def _one_wall_cell(h, w, r, c, range_max=3.0, **kw):
    """A grid of free cells but one wall cell at (r, c)."""
    cells = np.full((h, w), FREE, np.int8)
    cells[r, c] = OCCUPIED
    return GridMarkov(OccupancyGrid(cells, RES), GridMarkovConfig(**kw), range_max)


def test_fixed_point_scale_of_shallow_and_flat_fields():
    """The fixed-point scale 32000 / (nb L) with L the field's spread about 0, by hand for
    fields below 1 nat deep: z_rand / range_max = 0.5 gives a floor −ln(0.9 e^{−(0.75/0.2)²/2}
    + 0.5) = −0.6914 and a top ln(0.9 + 0.5) = 0.3365 on the walls, L = 1.0279 and 518.8
    steps a nat at 60 beams; a flat field (z_hit = 0, z_rand /
    range_max = 1: L = 0) keeps 1024. A floor of exactly −4 nats (z_hit = 0, z_rand =
    3 e^{−4}, range_max 3) at 2000 beams is a scale of exactly 4: still int16 (≥ 4)."""
    shallow = GridMarkov(_box(), GridMarkovConfig(angular_resolution=10.0, z_rand=0.5), 1.0)
    L = -math.log(0.9 * math.exp(-0.5 * (0.75 / 0.2) ** 2) + 0.5)
    assert -shallow.ll_out == pytest.approx(L, rel=1e-6)
    t, s = shallow._fixed(60)
    assert s == pytest.approx(32000 / (60 * (L + math.log(1.4))), rel=1e-6)
    assert t.dtype == np.int16
    flat = _one_wall_cell(5, 5, 0, 0, 0.3, z_hit=0.0, z_rand=0.3, angular_resolution=10.0)
    assert flat.ll_out == 0.0
    t, s = flat._fixed(60)
    assert s == 1024.0 and t.dtype == np.int16 and not t.any()
    four = _one_wall_cell(5, 5, 0, 0, z_hit=0.0, z_rand=3 * math.exp(-4.0),
                          angular_resolution=10.0)
    assert four.ll_out == -4.0
    t, s = four._fixed(2000)
    assert s == 4.0 and t.dtype == np.int16
    np.testing.assert_array_equal(t, np.full(four.llpad.shape, -16))


def test_work_arrays_are_reused():
    """_work hands out one array per name, reused while it is large enough and of the same
    dtype (np.shares_memory), a new one otherwise; so a window returned by perceive or
    predict lives in its work array until the next call of the same method."""
    gm = _gm()
    a = gm._work("x", (3, 4), np.float32)
    assert a.shape == (3, 4) and a.dtype == np.float32
    b = gm._work("x", (3, 4), np.float32)                # the same size: the same memory
    assert np.shares_memory(a, b)
    c = gm._work("x", (2, 5), np.float32)                # smaller: a view of it
    assert c.shape == (2, 5) and np.shares_memory(a, c)
    d = gm._work("x", (4, 4), np.float32)                # larger: a new array
    assert d.shape == (4, 4) and not np.shares_memory(a, d)
    e = gm._work("x", (2, 2), np.int16)                  # another dtype: a new one of it
    assert e.dtype == np.int16 and not np.shares_memory(d, e)
    f = gm._work("y", (2, 2), np.int16)                  # another name: another array
    assert not np.shares_memory(e, f)
    assert np.shares_memory(e, gm._work("x", (4,), np.int16))
    one = gm._work("z", (1,), np.float32)                # a 1-cell array: too small for 2
    assert not np.shares_memory(one, gm._work("z", (2,), np.float32))
    ex, ey = _endpoints(8)
    w1 = gm.perceive(gm.uniform(), ex, ey)[0]
    w2 = gm.perceive(gm.uniform(), ex, ey)[0]
    assert np.shares_memory(w1.p, w2.p) and w2.p.dtype == np.float32
    u = gm.predict(_point(gm, 3, 6, 4), np.zeros(3))
    v = gm.predict(_point(gm, 3, 6, 4), np.zeros(3))
    assert np.shares_memory(u.p, v.p)


def test_perceive_counts_cells_on_top_of_the_caller_s_count():
    """cells_updated is a running count the caller resets (run_grid, per scan): two coarse
    to fine updates of the whole 14 × 18 × 36 belief add twice the cells of one (the coarse
    pass's 36 · 14 · 18 plus the fine pass's 36 · 12 · 16, the free cells' box)."""
    gm = _gm(coarse_beams=4, coarse_min_cells=0, coarse_margin=1e6, prune=0.0)
    ex, ey = _endpoints()
    gm.perceive(gm.uniform(), ex, ey)
    gm.perceive(gm.uniform(), ex, ey)
    assert gm.cells_updated == 2 * (36 * 14 * 18 + 36 * 12 * 16)


def test_perceive_clips_the_scores_of_cells_without_prior():
    """Two cells of prior mass whose 100 beams all end 7 and 8 cells from the only wall cell
    (the field's floor, the same for both), and between them (the box scored) a cell
    without prior whose beams all end on the wall: it scores β · 100 · 3.31 = 99 nats above
    the top, past float32's exp (88.7). The posterior is 0.5 at both prior cells (exp(0)
    × 0.5, by hand) and exactly 0 elsewhere, not exp(99) × 0 = NaN."""
    gm = _one_wall_cell(24, 24, 12, 16, angular_resolution=10.0, coarse_beams=0)
    th = gm.theta[18]                                     # 5°
    ex = np.full(100, 9 * RES * math.cos(th))             # 9 cells east in the map frame
    ey = np.full(100, -9 * RES * math.sin(th))
    p = np.zeros((1, 24, 24), np.float32)
    p[0, 12, 0] = p[0, 4, 7] = 0.5                      # end points (12, 9), (4, 16)
    hit = math.log(0.9 + 0.1 / 3)                         # the cell (12, 7): on the wall
    floor = math.log(0.9 * math.exp(-0.5 * (0.75 / 0.2) ** 2) + 0.1 / 3)
    assert gm.cfg.likelihood_power * 100 * (hit - floor) > 89.0
    post, w_avg = gm.perceive(Window(p, 18, 0, 0), ex, ey)
    want = np.zeros_like(p)
    want[0, 12, 0] = want[0, 4, 7] = 0.5
    np.testing.assert_array_equal(post.p, want)
    assert post.p.dtype == np.float32
    _, scale = gm._fixed(100)
    assert w_avg == pytest.approx(math.exp(floor), rel=1.0 / scale)


def test_perceive_monitor_sample_is_every_4th_slice_3rd_row_3rd_column():
    """The monitor's average Σ p(l) p(s|l)^{1/B} / Σ p(l) over a window of more than 10⁶ cells
    is taken on the cells of every 4th slice, 3rd row and 3rd column; at 10⁶ cells exactly,
    on all of them. One zero-length beam: p(s|l) is the likelihood field at the cell, by
    brute-force nearest-obstacle distance over 60 wall cells. The prior is 1 on the sampled
    cells and 6 elsewhere where the field is above its median, so any other sample shifts
    the average by over 60 % (fixed point: rtol 1e-3)."""
    rng = np.random.default_rng(5)
    cells = np.full((200, 200), FREE, np.int8)
    walls = rng.integers(0, 200, (60, 2))
    cells[walls[:, 0], walls[:, 1]] = OCCUPIED
    gm = GridMarkov(OccupancyGrid(cells, RES),
                    GridMarkovConfig(angular_resolution=10.0, coarse_beams=0), 3.0)
    ii, jj = np.mgrid[0:200, 0:200]
    d = np.full((200, 200), np.inf)
    for r, c in np.argwhere(cells == OCCUPIED):
        d = np.minimum(d, np.hypot(ii - r, jj - c) * RES)
    f = 0.9 * np.exp(-0.5 * (np.minimum(d, 0.75) / 0.2) ** 2) + 0.1 / 3.0
    high = f > np.median(f)
    for n in (25, 26):                                    # 10⁶ cells, 1.04 · 10⁶
        k, i, j = np.meshgrid(np.arange(n), np.arange(200), np.arange(200), indexing="ij")
        sample = (k % 4 == 0) & (i % 3 == 0) & (j % 3 == 0)
        q = np.where(sample, 1.0, 1.0 + 5.0 * high[None]).astype(np.float32)
        _, w_avg = gm.perceive(Window(q, 7, 0, 0), np.zeros(1), np.zeros(1))
        F = np.broadcast_to(f, q.shape)
        want = F[sample].mean() if n == 26 else (q * F).sum() / q.sum()
        assert w_avg == pytest.approx(want, rel=1e-3)


def test_prune_threshold_is_relative_and_a_partial_window_is_not_circular():
    """prune × the maximum, not prune / it: of a window whose maximum is 0.25, cells of
    0.004 stay (≥ 0.0025) and 0.002 go. A window of 30 of the 36 slices with mass in its
    first and last slice only keeps all 30 in order (its slices do not wrap: the gap of 28
    inside is not skipped)."""
    gm = _gm(prune=0.01)
    p = np.zeros((2, 3, 4), np.float32)
    p[0, 0, 0], p[1, 2, 3], p[0, 1, 1] = 0.25, 0.004, 0.002
    out = gm.prune(Window(p, 5, 2, 3))
    assert (out.t0, out.r0, out.c0) == (5, 2, 3) and out.p.shape == (2, 3, 4)
    want = np.zeros((2, 3, 4))
    want[0, 0, 0], want[1, 2, 3] = 0.25 / 0.254, 0.004 / 0.254
    np.testing.assert_allclose(out.p, want, rtol=1e-6)
    q = np.zeros((30, 2, 2), np.float32)
    q[0, 0, 0], q[29, 1, 1] = 0.6, 0.4
    part = gm.prune(Window(q, 3, 4, 5))
    assert (part.t0, part.r0, part.c0) == (3, 4, 5) and part.p.shape == (30, 2, 2)
    np.testing.assert_allclose(part.p, q, rtol=1e-6)


def test_run_grid_from_the_uniform_prior_localizes_globally():
    """Without an initial pose the belief starts uniform over the free cells: the first
    estimate's spread is that of the free cells' centres (np.var, plus the heading spread's
    cap for R = 0) before any scan, and scans ray-cast in the room with its pillar (no
    symmetry) from (3.4, 0.8, 2.0) put the estimate within a cell and a θ bin of it."""
    from loctool.pipeline.gridmap import rasterise_segments

    g = rasterise_segments(_ROOM, RES, margin=0.3)
    cfg = GridMarkovConfig(angular_resolution=6.0, update_min_d=0.0, update_min_a=0.0,
                           prune=0.0)
    nan = np.full((1, 4), np.nan)
    blind = run_grid(np.zeros((1, 3)), nan, nan, 6.0, g, cfg)
    xs, ys = g.centres()
    r, c = np.nonzero(g.cells == FREE)
    assert blind.spread[0, 0] == pytest.approx(math.sqrt(xs[c].var() + ys[r].var()), rel=1e-6)
    assert blind.spread[0, 1] == pytest.approx(math.sqrt(-2 * math.log(1e-12)), rel=1e-9)
    truth = np.tile([3.4, 0.8, 2.0], (3, 1))
    ex, ey = _scans(truth, np.linspace(-np.pi, np.pi, 30, endpoint=False), 6.0)
    res = run_grid(np.zeros((3, 3)), ex, ey, 6.0, g, cfg)
    assert np.hypot(*(res.poses[:, :2] - truth[:, :2]).T).max() < RES
    assert np.abs(wrap(res.poses[:, 2] - truth[:, 2])).max() < math.radians(6)


def test_perceive_of_a_field_above_zero_does_not_wrap():
    """z_rand 1 over range_max 1 m lifts the field to log(z_hit e^{−d²/2σ²} + 1) ∈ [0,
    0.64]: 60 end points on a wall sum to 38.5 nats, past int16 at the flat field's 1024
    steps a nat (39,420 > 32,767). The fixed point is sized by the field's spread, and the
    posterior is the float reference's to its rounding, as for a field below 0."""
    gm = _gm(range_max=1.0, z_rand=1.0, coarse_beams=0, prune=0.0)
    assert gm.ll_out >= 0.0 and gm.ll_span == pytest.approx(math.log(1.9), rel=1e-6)
    table, scale = gm._fixed(60)
    assert table.dtype == np.int16 and 60 * int(np.abs(table).max()) <= 32767
    p = (gm.grid.cells[1:13, 1:17] == FREE).astype(np.float32)
    win = Window(np.repeat(p[None], 3, axis=0) / (3 * p.sum()), 0, 1, 1)
    ex, ey = np.full(60, 0.6), np.zeros(60)        # 4 cells ahead: on the wall for some
    post, _ = gm.perceive(win, ex, ey)
    ref = _float_reference(gm, win, ex, ey, range_max=1.0)
    assert ref.max() > 38.0                        # the case that wrapped
    live = win.p > 0
    q = win.p * np.exp(gm.cfg.likelihood_power * (ref - ref[live].max()))
    q /= q[live].max()
    got = post.p / post.p[live].max()
    bound = gm.cfg.likelihood_power * 60 * 0.5 / scale * 2 + 1e-5
    assert np.abs(np.log(got[live] / q[live])).max() <= bound


# -- the pyramid of a big map (BeliefPyramid, make_belief) ---------------------------------

def _pyramid(grid=None, range_max=3.0, **kw):
    """A BeliefPyramid on ``grid`` (default: a 30 × 34-cell room, 10° bins), whatever its
    size."""
    from loctool.pipeline.markov import BeliefPyramid

    kw.setdefault("angular_resolution", 10.0)
    return BeliefPyramid(grid or _box(30, 34), GridMarkovConfig(**kw), range_max)


def _placed(win, T, shape):
    """A window placed in the whole (T, H, W) belief of its level."""
    out = np.zeros((T,) + shape)
    n, h, w = win.p.shape
    out[(win.t0 + np.arange(n)) % T, win.r0:win.r0 + h, win.c0:win.c0 + w] = win.p
    return out


def test_make_belief_keeps_one_dense_belief_on_small_maps():
    """make_belief: a plain GridMarkov while the full-resolution belief has at most
    pyramid_above_cells cells (14 × 18 × 36 = 9072: inclusive), a BeliefPyramid above
    and for 0; the default sends the 30 m square of the dense benchmark (14.4 M cells) and
    the office sample to the plain filter (their results stay), a 60 × 90 m building
    (86 M cells) to the pyramid."""
    from loctool.pipeline.markov import BeliefPyramid, make_belief

    g = _box()
    for above, kind in ((9072, GridMarkov), (9071, BeliefPyramid), (0, BeliefPyramid)):
        gm = make_belief(g, GridMarkovConfig(angular_resolution=10.0,
                                             pyramid_above_cells=above), 3.0)
        assert type(gm) is kind
    above = GridMarkovConfig().pyramid_above_cells
    assert 200 * 200 * 360 > above > 150 * 100 * 360 and 400 * 600 * 360 > above


def test_pyramid_levels_by_hand():
    """The coarse level: f = 4 fine cells in x and y, g = the largest divisor of the fine
    bins' count up to pyramid_angular_factor (36 bins, 5: 4; 51 bins, 4: 3), its θ bins the
    unions of g fine ones; its likelihood field bounds the fine one: each coarse cell holds
    the highest fine value within half a coarse cell of it (a loop over the fine cells; off
    the map the off-map value), which no end point from a pose inside the robot's coarse
    cell can beat; a coarse cell is occupied if one of its fine cells is (resample_grid)
    and holds belief if one of them is free; the fine level is built without the
    whole-belief size limit."""
    import loctool.pipeline.markov as mk
    from loctool.pipeline.gridmap import resample_grid

    pm = _pyramid(pyramid_angular_factor=5)
    assert (pm.f, pm.g, pm.coarse.T, pm.coarse.res) == (4, 4, 9, pytest.approx(0.6))
    np.testing.assert_allclose(pm.coarse.theta, pm.theta.reshape(9, 4).mean(axis=1),
                               atol=1e-12)
    assert pm.coarse.cfg.sigma_hit == pm.fine.cfg.sigma_hit == 0.2
    fine, coarse, out = pm.fine.field, pm.coarse.field, pm.fine.ll_out
    for R in range(8):
        for C in range(9):
            vals = [fine[r, c] if 0 <= r < 30 and 0 <= c < 34 else out
                    for r in range(4 * R - 2, 4 * R + 6) for c in range(4 * C - 2, 4 * C + 6)]
            assert coarse[R, C] == max(vals)
    np.testing.assert_array_equal(pm.coarse.grid.cells, resample_grid(pm.grid, 0.6).cells)
    cells = pm.grid.cells
    pad = np.zeros((32, 36), bool)
    pad[:30, :34] = cells == FREE
    for R in range(8):
        for C in range(9):
            assert pm.nfree[R, C] == pad[4 * R:4 * R + 4, 4 * C:4 * C + 4].sum()
    np.testing.assert_array_equal(pm.coarse.free, pm.nfree > 0)
    assert (pm.coarse.free & (pm.coarse.grid.cells == OCCUPIED)).any()   # walls and room
    assert _pyramid(angular_resolution=360 / 51).g == 3
    cells = np.full((1500, 1200), FREE, np.int8)                # 648 M fine cells
    cells[0, 0] = OCCUPIED
    big = OccupancyGrid(cells, RES)
    with pytest.raises(DataError, match="belief is more than"):
        GridMarkov(big, GridMarkovConfig(), 3.0)
    coarse = mk.BeliefPyramid(big, GridMarkovConfig(), 3.0).coarse          # 10 M cells
    assert (coarse.H, coarse.W, coarse.T) == (375, 300, 90)


def test_pyramid_uniform_and_refine_against_a_loop():
    """The uniform belief is coarse, each coarse cell holding its share of the free fine
    cells; refining it gives the fine uniform belief. Refining a coarse window spreads each
    coarse cell's mass evenly over its g θ bins and its free fine cells (a loop over the
    fine cells), clipped at the grid's edge (30 rows = 7.5 coarse rows)."""
    pm = _pyramid(prune=0.0)
    u = pm.uniform()
    assert u.level == 1 and u.p.shape == (9, 8, 9) and u.p.sum() == pytest.approx(1.0)
    fine_u = pm.refine(u)
    free = pm.grid.cells == FREE
    want = np.broadcast_to(free / (36.0 * free.sum()), (36, 30, 34))
    assert fine_u.level == 0
    np.testing.assert_allclose(_placed(fine_u, 36, (30, 34)), want, rtol=1e-5, atol=1e-12)
    rng = np.random.default_rng(21)
    p = rng.random((3, 3, 4)).astype(np.float32) * pm.coarse.free[5:8, 4:8]
    win = Window(p / p.sum(), 8, 5, 4, level=1)                 # slices 8, 0, 1: wrapping
    got = _placed(pm.refine(win), 36, (30, 34))
    want = np.zeros((36, 30, 34))
    for t in range(36):
        for r in range(30):
            for c in range(34):
                k, i, j = (t // 4 - 8) % 9, r // 4 - 5, c // 4 - 4
                if k < 3 and 0 <= i < 3 and 0 <= j < 4 and free[r, c]:
                    want[t, r, c] = win.p[k, i, j] / (4 * pm.nfree[r // 4, c // 4])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-12)


@pytest.mark.parametrize("t0, n, r0, c0, h, w", [(6, 7, 5, 9, 11, 13), (3, 36, 1, 2, 6, 5),
                                                 (0, 36, 0, 0, 30, 34), (34, 4, 26, 30, 4, 4)])
def test_pyramid_coarsen_against_add_at(t0, n, r0, c0, h, w):
    """A fine window summed into the coarse cells holding its cells (np.add.at over every
    cell), for windows off the coarse cells' corners, a whole circle starting inside a coarse
    bin (its first and last fine bins fall in one coarse bin), and one across the last
    (partial) coarse row and column; the mass is kept."""
    pm = _pyramid()
    rng = np.random.default_rng(n + r0)
    p = rng.random((n, h, w)).astype(np.float32)
    out = pm.coarsen(Window(p, t0, r0, c0))
    assert out.level == 1
    want = np.zeros((9, 8, 9))
    t, r, c = np.meshgrid((t0 + np.arange(n)) % 36, r0 + np.arange(h), c0 + np.arange(w),
                          indexing="ij")
    np.add.at(want, (t // 4, r // 4, c // 4), p.astype(float))
    np.testing.assert_allclose(_placed(out, 9, (8, 9)), want, rtol=1e-5)
    assert out.p.shape[0] <= 9


def test_pyramid_refines_a_small_coarse_window_and_coarsens_a_big_fine_one():
    """prune: a coarse window goes to full resolution once it covers at most
    pyramid_refine_cells fine cells (2 slices × 2 × 3 coarse cells = 8 × 8 × 12 fine:
    inclusive); a fine window of more than 4 × that goes back to coarse, mass kept."""
    p = np.zeros((2, 2, 3), np.float32)
    p[0, 0, 0], p[1, 1, 2] = 0.75, 0.25
    for cells, level in ((768, 0), (767, 1)):
        pm = _pyramid(pyramid_refine_cells=cells, prune=0.0)
        out = pm.prune(Window(p.copy(), 3, 2, 3, level=1))
        assert out.level == level and out.p.sum() == pytest.approx(1.0, rel=1e-6)
        if level == 0:
            assert (out.t0, out.r0, out.c0) == (12, 8, 12) and out.p.shape == (8, 8, 12)
    pm = _pyramid(pyramid_refine_cells=100, prune=0.0)
    q = np.ones((4, 10, 10), np.float32) / 400
    assert pm.prune(Window(q.copy(), 0, 5, 5)).level == 0          # 400 = 4 × 100 cells
    big = pm.prune(Window(np.ones((4, 10, 11), np.float32) / 440, 0, 5, 5))
    assert big.level == 1 and big.p.sum() == pytest.approx(1.0, rel=1e-6)


def test_pyramid_mix_uniform_goes_coarse():
    """A recovery's mix_uniform: share × the coarse uniform belief + (1 − share) × the
    window summed into coarse cells, whether the window is fine or coarse."""
    pm = _pyramid()
    rng = np.random.default_rng(8)
    p = rng.random((5, 6, 7)).astype(np.float32)
    fine = Window(p, 34, 9, 13)
    out = pm.mix_uniform(fine, 0.3)
    assert out.level == 1 and out.p.shape == (9, 8, 9) and out.t0 == 0
    c = pm.coarsen(fine)
    want = 0.3 * _placed(pm.uniform(), 9, (8, 9)) + 0.7 * _placed(c, 9, (8, 9)) / p.sum()
    np.testing.assert_allclose(out.p, want, rtol=1e-5, atol=1e-9)
    again = pm.mix_uniform(c, 0.3)
    np.testing.assert_allclose(again.p, want, rtol=1e-5, atol=1e-9)


def test_pyramid_monitor_is_the_fine_field_at_the_coarse_centres():
    """At the coarse level perceive hands the recovery monitor Σ p(l) p(s|l)^(1/B) / Σ p(l)
    with p(s|l) the fine field's (float, by a loop over cells and beams) at each coarse cell's
    centre fine cell (4R + 2, 4C + 2) and the coarse bin's heading, not the wider coarse
    field's; the posterior is the coarse GridMarkov's."""
    pm = _pyramid(coarse_beams=0)
    rng = np.random.default_rng(4)
    p = rng.random((3, 4, 5)).astype(np.float32) * pm.coarse.free[2:6, 3:8]
    win = Window(p / p.sum(), 7, 2, 3, level=1)
    ex, ey = _endpoints(12)
    post, w_avg = pm.perceive(win, ex, ey)
    assert post.level == 1
    got = post.p.copy()                       # perceive's work array: the next call reuses it
    ref, _ = pm.coarse.perceive(Window(win.p.copy(), 7, 2, 3), ex, ey)
    np.testing.assert_array_equal(got, ref.p)
    fine = pm.fine
    tot = 0.0
    for k in range(3):
        th = pm.coarse.theta[(7 + k) % 9]
        cth, sth = math.cos(th), math.sin(th)
        for i in range(4):
            for j in range(5):
                r, c = 4 * (2 + i) + 2, 4 * (3 + j) + 2
                ll = [fine.llpad[fine.pad + r + int(np.rint((sth * bx + cth * by) / RES)),
                                 fine.pad + c + int(np.rint((cth * bx - sth * by) / RES))]
                      for bx, by in zip(ex, ey)]
                tot += win.p[k, i, j] * math.exp(np.mean(ll))
    assert w_avg == pytest.approx(tot / float(win.p.sum()), rel=1e-5)
    fpost, fw = pm.perceive(Window(np.full((2, 3, 3), 1 / 18, np.float32), 0, 10, 10), ex, ey)
    assert fpost.level == 0 and 0 < fw <= 1


def _brute_mode_mass(gm, win, pose, radius_m, radius_rad):
    """Σ of the window's cells whose centre is within radius_m and radius_rad of pose (strictly,
    as GridMarkov.mode_mass), by a loop, over the window's mass."""
    xs, ys = gm.grid.centres()
    n, h, w = win.p.shape
    inner = 0.0
    for k in range(n):
        th = gm.theta[(win.t0 + k) % gm.T]
        if abs(wrap(th - pose[2])) >= radius_rad:
            continue
        for i in range(h):
            for j in range(w):
                if math.hypot(xs[win.c0 + j] - pose[0], ys[win.r0 + i] - pose[1]) < radius_m:
                    inner += float(win.p[k, i, j])
    return inner / float(win.p.sum(dtype=np.float64))


@pytest.mark.parametrize("radius_m, radius_rad", [(1.0, 0.5), (0.4, 0.2), (3.0, 3.2)])
def test_mode_mass_against_a_brute_force_sum(radius_m, radius_rad):
    """mode_mass, GridMarkov's and the pyramid's at either level (the coarse one by the
    coarse cells' centres), against a loop over every cell, on an unnormalised window
    whose slices wrap past θ = ±π."""
    gm = _gm(_box(30, 34))
    pm = _pyramid()
    rng = np.random.default_rng(int(radius_m * 10))
    pose = np.array([2.3, 1.9, 3.0])
    p = rng.random((8, 20, 22)).astype(np.float32) * 3.0
    fine = Window(p, 32, 4, 5)
    want = _brute_mode_mass(gm, fine, pose, radius_m, radius_rad)
    assert 0 < want < 1 or radius_rad > math.pi
    assert gm.mode_mass(fine, pose, radius_m, radius_rad) == pytest.approx(want, rel=1e-6)
    assert pm.mode_mass(fine, pose, radius_m, radius_rad) == pytest.approx(want, rel=1e-6)
    coarse = Window(rng.random((4, 5, 6)).astype(np.float32), 7, 1, 2, level=1)
    want_c = _brute_mode_mass(pm.coarse, coarse, pose, radius_m, radius_rad)
    assert pm.mode_mass(coarse, pose, radius_m, radius_rad) == pytest.approx(want_c, rel=1e-6)


def test_pyramid_snapshot_and_cell_count():
    """gm_snapshot of a coarse window is the fine grid's (H, W) marginal, each coarse cell's
    mass spread evenly over its free fine cells; the cell count sums both levels and a reset
    clears both."""
    pm = _pyramid()
    u = pm.uniform()
    out, shape = gm_snapshot(pm, u)
    free = pm.grid.cells == FREE
    assert shape == (30, 34) and out.shape == (30, 34)
    np.testing.assert_allclose(out, free / free.sum(), rtol=1e-5)
    fine = Window(np.ones((2, 3, 4), np.float32), 0, 5, 6)
    np.testing.assert_array_equal(gm_snapshot(pm, fine)[0][5:8, 6:10], np.full((3, 4), 2.0))
    ex, ey = _endpoints(6)
    pm.perceive(u, ex, ey)
    pm.perceive(fine, ex, ey)
    assert pm.coarse.cells_updated > 0 and pm.fine.cells_updated > 0
    assert pm.cells_updated == pm.coarse.cells_updated + pm.fine.cells_updated
    pm.cells_updated = 0
    assert pm.cells_updated == 0 == pm.coarse.cells_updated


def _building(w=42.0, h=30.0, seed=7):
    """A 42 × 30 m floor: outer walls, four inner walls with doorways, 30 boxes of 0.3 to
    1.5 m placed at random (none on the drive), as wall segments."""
    rng = np.random.default_rng(seed)
    s = [[0, 0, w, 0], [w, 0, w, h], [w, h, 0, h], [0, h, 0, 0]]
    for x, gap in ((11.0, 6.0), (22.0, 21.0), (31.0, 12.0)):
        s += [[x, 0, x, gap - 1.0], [x, gap + 1.0, x, h]]
    s += [[0, 15.0, 4.0, 15.0], [6.0, 15.0, 11.0, 15.0], [31.0, 20.0, 37.0, 20.0]]
    boxes = 0
    while boxes < 30:
        x, y = rng.uniform(1.0, w - 3.0), rng.uniform(1.0, h - 3.0)
        a, b = rng.uniform(0.3, 1.5, 2)
        if x < 20 and x + a > 13 and y < 12 and y + b > 6:
            continue
        s += [[x, y, x + a, y], [x + a, y, x + a, y + b], [x + a, y + b, x, y + b],
              [x, y + b, x, y]]
        boxes += 1
    return np.array(s, float)


def test_pyramid_localizes_globally_on_a_building():
    """From the uniform belief on a 42 × 30 m floor at 15 cm and 1° (21 M cells: the
    pyramid), 12 scans of 60 beams over 180° ray-cast along a 3.3 m drive with a turn: the
    belief starts coarse, is refined to full resolution on the way, and ends within 1.5
    cells and 1° of the truth, all its mass within 1 m and 0.5 rad and 95 % within 0.3 m
    and 2° of it (mode_mass).
    run_grid, through make_belief, ends there too."""
    from loctool.pipeline.geometry import compose2
    from loctool.pipeline.gridmap import rasterise_segments
    from loctool.pipeline.markov import BeliefPyramid, make_belief
    from loctool.pipeline.simulate import raycast
    from loctool.pipeline.worlds import World

    seg = _building()
    cfg = GridMarkovConfig()
    g = rasterise_segments(seg, cfg.resolution, margin=0.3)
    pm = make_belief(g, cfg, 10.0)
    assert isinstance(pm, BeliefPyramid) and g.shape[0] * g.shape[1] * 360 > 2e7
    S = 12
    truth = np.zeros((S, 3))
    truth[0] = [14.0, 8.0, 0.3]
    deltas = np.zeros((S, 3))
    deltas[1:] = [0.3, 0.0, 0.06]
    for k in range(1, S):
        truth[k] = compose2(truth[k - 1], deltas[k])
    ang = np.linspace(-np.pi / 2, np.pi / 2, 60)
    r, _ = raycast(World(seg), truth[:, :2], truth[:, 2:3] + ang[None], 10.0)
    r = np.where(np.isfinite(r), r, np.nan)
    ex, ey = r * np.cos(ang)[None], r * np.sin(ang)[None]
    win = pm.uniform()
    levels = []
    for k in range(S):
        if k:
            win = pm.predict(win, deltas[k])
        ok = np.isfinite(ex[k])
        win, _ = pm.perceive(win, ex[k][ok], ey[k][ok])
        est, _, _ = pm.estimate(win)
        levels.append(win.level)
        win = pm.prune(win)
    assert levels[0] == 1 and levels[-1] == 0 and win.level == 0
    assert math.hypot(*(est[:2] - truth[-1, :2])) < 1.5 * RES
    assert abs(wrap(est[2] - truth[-1, 2])) < math.radians(1.0)
    assert pm.mode_mass(win, truth[-1]) > 0.999
    assert pm.mode_mass(win, truth[-1], 0.3, math.radians(2)) > 0.95
    res = run_grid(deltas, ex, ey, 10.0, g, cfg)
    assert math.hypot(*(res.poses[-1, :2] - truth[-1, :2])) < 1.5 * RES
    assert abs(wrap(res.poses[-1, 2] - truth[-1, 2])) < math.radians(1.0)


def test_pyramid_gaussian_prior_is_fine_unless_its_box_is_too_big():
    """gaussian: GridMarkov's prior at full resolution while its 4σ box fits 4 ×
    pyramid_refine_cells fine cells, else the coarse level's."""
    pm = _pyramid(pyramid_refine_cells=2000)
    pose, sigma = np.array([2.0, 2.2, 0.4]), np.array([0.1, 0.1, 0.05])
    win = pm.gaussian(pose, sigma)          # (2·4 + 1)² cells × 3 bins = 243 ≤ 8000
    assert win.level == 0
    np.testing.assert_array_equal(win.p, pm.fine.gaussian(pose, sigma).p)
    wide = pm.gaussian(pose, np.array([1.0, 1.0, 0.5]))
    assert wide.level == 1 and wide.p.sum() == pytest.approx(1.0, rel=1e-6)
    assert pm.estimate(wide)[0][:2] == pytest.approx(pose[:2], abs=0.3)


def test_pyramid_monitor_reads_past_the_last_coarse_row():
    """With f = 8 the centre of the last coarse row of a 25-row grid is fine row 28, past the
    grid, and a beam of 2.85 m ends 19 cells further, past the field's pad (22 cells): the
    monitor reads the field's floor there (the table has f more cells of pad) and agrees
    with a beam that ends inside."""
    pm = _pyramid(_box(25, 34), pyramid_factor=8, coarse_beams=0)
    assert pm.coarse.H == 4 and pm.fine.pad == 22
    assert pm.fine.pad + 3 * 8 + 8 // 2 + 19 >= pm.fine.llpad.shape[0]    # past the field's pad
    win = Window(np.ones((1, 1, 2), np.float32), 0, 3, 1, level=1)
    th = pm.coarse.theta[0]
    ex = np.array([2.85 * math.sin(th)])                  # 19 cells north at heading th
    ey = np.array([2.85 * math.cos(th)])
    _, w_avg = pm.perceive(win, ex, ey)
    assert w_avg == pytest.approx(math.exp(pm.fine.ll_out), rel=1e-6)
