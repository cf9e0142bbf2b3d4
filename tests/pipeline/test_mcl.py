"""Unit tests of pipeline/mcl.py against independent yardsticks (the office runs are in
test_multihyp.py)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy import stats
from scipy.special import softmax

from loctool.pipeline.errors import DataError
from loctool.pipeline.gridmap import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from loctool.pipeline.mapfit import ConvergenceConfig
from loctool.pipeline.mcl import (
    FreeSpace,
    MclConfig,
    SensorModel,
    _kld_prefix,
    _kld_size,
    cluster_resample,
    kld_count,
    low_variance,
    odometry_decomposition,
    run_mcl,
    sample_motion,
    tempered_weights,
    weighted_estimate,
)
from tests.oracles import wrap

Z99 = 2.3263478740408408          # the standard normal's 0.99 quantile (tables)


# -- KLD-sampling ------------------------------------------------------------------------

def test_kld_count_is_fox_wilson_hilferty_bound():
    """kld_count against Fox (2003), eq. 12, evaluated by hand for k = 2 and k = 11 and
    with scipy's normal quantile for others; within 0.2 % of the exact χ² quantile
    χ²_{k−1, 1−δ} / (2ε) for k ≥ 20; k below 2 counts as 2."""
    # k = 2: (1/(2·0.05)) · (1 − 2/9 + sqrt(2/9)·z)³ = 10 · (0.77778 + 1.09665)³
    b2 = 10.0 * (1.0 - 2.0 / 9.0 + math.sqrt(2.0 / 9.0) * Z99) ** 3
    assert b2 == pytest.approx(65.8577, abs=1e-3)
    assert float(kld_count(2, 0.05, 0.99)) == pytest.approx(b2, rel=1e-12)
    # k = 11, ε = 0.2, z(0.95) = 1.6448536…: 10/0.4 · (1 − 2/90 + sqrt(2/90) · z)³
    z95 = 1.6448536269514722
    b11 = 25.0 * (1.0 - 2.0 / 90.0 + math.sqrt(2.0 / 90.0) * z95) ** 3
    assert float(kld_count(11, 0.2, 0.95)) == pytest.approx(b11, rel=1e-12)
    got = kld_count(np.array([0, 1, 2, 50]), 0.05, 0.99)
    np.testing.assert_allclose(got[:2], [b2, b2], rtol=1e-12)
    for k in (20, 200, 2000):
        assert float(kld_count(k, 0.03, 0.995)) == pytest.approx(
            stats.chi2.ppf(0.995, k - 1) / 0.06, rel=2e-3)


class _FixedU:
    """A generator stand-in whose one uniform draw is chosen (low_variance draws once)."""

    def __init__(self, u: float):
        self.u = u

    def random(self) -> float:
        return self.u


def test_low_variance_is_thruns_table_4_4():
    """Systematic resampling against a loop written as table 4.4 (one r, pointers
    r + m/M walked along the cumulative weights), on unnormalised weights, for several
    draws r; each index is drawn ⌊M w⌋ or ⌈M w⌉ times."""
    w = np.array([0.5, 3.0, 0.0, 1.5, 2.0, 0.25, 0.75])    # sum 8
    M = 16
    for r in (0.03, 0.31, 0.4999, 0.77, 0.99):    # r = 0.5 would land on a boundary
        got = low_variance(w, M, _FixedU(r))
        want, i, c = [], 0, w[0] / w.sum()
        for m in range(M):
            U = (r + m) / M
            while U > c:
                i += 1
                c += w[i] / w.sum()
            want.append(i)
        assert got.tolist() == want
        counts = np.bincount(got, minlength=w.size)
        assert np.all(np.abs(counts - M * w / w.sum()) < 1.0)
    # a real generator: one draw, reproducible
    a = low_variance(w, 5, np.random.default_rng(3))
    u = np.random.default_rng(3).random()
    assert a.tolist() == low_variance(w, 5, _FixedU(u)).tolist()
    assert low_variance(w, 0, _FixedU(0.5)).size == 0


def test_low_variance_never_returns_past_the_last_index():
    """A draw that rounds onto the top of the cumulative sum still picks the last particle."""
    w = np.array([0.1, 0.2, 0.3])
    got = low_variance(w, 3, _FixedU(1.0))       # U = 1/3, 2/3, 1 (the top)
    assert got.tolist() == [1, 2, 2]


def _cfg(**kw) -> MclConfig:
    base = dict(particles_min=10, particles_max=5000, kld_err=0.05, kld_z=0.99,
                kld_bin=(0.5, 0.5, 0.1745))
    base.update(kw)
    return MclConfig(**base)


def _kld_brute(p, w, cfg, rng, nmax):
    """The KLD stopping point by a loop: draw, add the draw's bin to a set, stop at the
    first n with n ≥ (k−1)/(2ε) (1 − 2/(9(k−1)) + sqrt(2/(9(k−1))) z)³, k ≥ 2."""
    draws = rng.choice(len(p), size=nmax, p=w)
    z = stats.norm.ppf(cfg.kld_z)
    bins = set()
    for n, d in enumerate(draws, start=1):
        bins.add(tuple(math.floor(v / b) for v, b in zip(p[d], cfg.kld_bin)))
        k = max(len(bins), 2)
        if n >= (k - 1) / (2 * cfg.kld_err) * (1 - 2 / (9 * (k - 1))
                                                + math.sqrt(2 / (9 * (k - 1))) * z) ** 3:
            return n
    return nmax


def test_kld_prefix_one_bin_stops_at_66():
    """All particles in one bin: k = 1 counts as 2, the bound 65.858 (hand value above),
    so KLD-sampling stops at the 66th draw; a limit below that returns the limit."""
    p = np.column_stack([np.full(40, 0.2), np.full(40, 0.3), np.full(40, 0.05)])
    w = np.full(40, 1 / 40)
    cfg = _cfg()
    assert _kld_prefix(p, w, cfg, np.random.default_rng(0), 500) == 66
    assert _kld_prefix(p, w, cfg, np.random.default_rng(0), 50) == 50
    assert _kld_size(p, w, cfg, np.random.default_rng(0)) == 66
    assert _kld_size(p, w, _cfg(particles_min=100), np.random.default_rng(0)) == 100
    assert _kld_size(p, w, _cfg(particles_max=60, particles_min=10),
                     np.random.default_rng(0)) == 60


def test_kld_prefix_matches_a_loop_over_draws():
    """Particles spread over many bins (negative coordinates too, each axis's bin size
    distinct): the stopping point is the brute-force loop's, for the same draws."""
    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(-6, 6, 300), rng.uniform(-3, 9, 300),
                         rng.uniform(-np.pi, np.pi, 300)])
    w = rng.uniform(0.1, 1.0, 300)
    w /= w.sum()
    cfg = _cfg(kld_bin=(0.7, 1.3, 0.4), kld_err=0.08, kld_z=0.95)
    for seed in (1, 2):
        want = _kld_brute(p, w, cfg, np.random.default_rng(seed), 4000)
        got = _kld_prefix(p, w, cfg, np.random.default_rng(seed), 4000)
        assert 66 < want < 4000 and got == want


def test_kld_size_second_pass_with_particles_max():
    """Ten particles in ten bins need k = 10's bound (about 217) draws, more than the first
    pass's 8 × 10 = 80: the count comes from a second pass of particles_max draws (the
    loop replays both passes' draws from the same generator)."""
    p = np.column_stack([np.arange(10) * 2.0 + 0.1, np.full(10, 0.1), np.full(10, 0.1)])
    w = np.full(10, 0.1)
    cfg = _cfg(particles_min=10, particles_max=1000)
    rng = np.random.default_rng(9)
    rng2 = copy.deepcopy(rng)
    assert _kld_brute(p, w, cfg, rng2, 80) == 80            # the first pass falls short
    want = _kld_brute(p, w, cfg, rng2, 1000)
    assert 200 < want < 1000
    assert _kld_size(p, w, cfg, rng) == want
    # a first pass long enough (8 × particles_min = 800) decides alone
    cfg = _cfg(particles_min=100, particles_max=1000)
    rng = np.random.default_rng(9)
    want = _kld_brute(p, w, cfg, copy.deepcopy(rng), 800)
    assert _kld_size(p, w, cfg, rng) == want


# -- motion --------------------------------------------------------------------------------

@pytest.mark.parametrize("delta, want", [
    ((1.0, 1.0, math.pi / 2), (math.pi / 4, math.sqrt(2), math.pi / 4)),
    ((0.0, 2.0, 0.0), (math.pi / 2, 2.0, -math.pi / 2)),          # 90°: still forwards
    ((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)),                           # straight back
    ((-1.0, -1.0, 0.0), (math.pi / 4, -math.sqrt(2), -math.pi / 4)),
    ((-0.5, 0.5, 3.0), (-math.pi / 4, -math.sqrt(0.5), 3.0 + math.pi / 4 - 2 * math.pi)),
    ((5e-7, 5e-7, 0.3), (0.0, math.hypot(5e-7, 5e-7), 0.3)),      # no heading of its own
    ((0.0, 0.0, -2.5), (0.0, 0.0, -2.5)),
])
def test_odometry_decomposition_hand_cases(delta, want):
    """δrot1, δtrans, δrot2 worked out by hand (backwards: δtrans < 0, δrot1 within
    ±π/2); recomposed, δtrans (cos δrot1, sin δrot1), δrot1 + δrot2 give the motion back."""
    got = odometry_decomposition(np.array(delta))
    assert all(isinstance(v, float) for v in got)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    r1, t, r2 = got
    if abs(t) > 1e-6:
        np.testing.assert_allclose([t * math.cos(r1), t * math.sin(r1)], delta[:2],
                                   atol=1e-15)
    assert wrap(r1 + r2 - delta[2]) == pytest.approx(0.0, abs=1e-12)


def test_sample_motion_backwards_moments():
    """Driving backwards: the sampled δtrans read back have mean −|δ| and the variance
    α3 δtrans² + α4 (δrot1² + δrot2²) of table 5.6 (δrot1 = −0.2, δtrans = −0.8 by
    hand); headings wrapped into (−π, π]."""
    rng = np.random.default_rng(2)
    n = 100_000
    p = np.tile([1.0, -2.0, 3.0], (n, 1))
    delta = np.array([-0.8 * math.cos(0.2), 0.8 * math.sin(0.2), 0.5])
    a = (0.04, 0.03, 0.02, 0.01)
    q = sample_motion(p, delta, a, rng)
    assert np.all(np.abs(q[:, 2]) <= np.pi)
    d = q[:, :2] - p[:, :2]
    h = 3.0 - 0.2                                   # the heading of the (backward) travel
    assert np.all(d @ [math.cos(h), math.sin(h)] < 0)      # every sample went backwards
    tr = -np.hypot(d[:, 0], d[:, 1])
    var = 0.02 * 0.64 + 0.01 * (0.04 + 0.7 ** 2)   # δrot2 = 0.5 + 0.2
    assert abs(tr.mean() + 0.8) < 5 * math.sqrt(var / n)
    assert abs(tr.var() - var) < 5 * var * math.sqrt(2 / n)


# -- sensor models -------------------------------------------------------------------------

def _room(res=0.1, origin=(-0.35, 0.4)):
    """A 20 × 30 grid: a wall ring, one pillar, an unknown corner outside."""
    cells = np.full((20, 30), FREE, np.int8)
    cells[0, :] = cells[-1, :] = cells[:, 0] = cells[:, -1] = OCCUPIED
    cells[8:11, 12:14] = OCCUPIED
    cells[15:19, 25:29] = UNKNOWN
    return OccupancyGrid(cells, res, (origin[0], origin[1], 0.0))


def _field_by_hand(grid, sigma, z_hit, z_rand, zmax):
    """log(z_hit exp(−d²/2σ²) + z_rand/z_max), d by brute force over the occupied cell
    centres (unknown cells too), capped at 3σ + one cell."""
    H, W = grid.shape
    rr, cc = np.nonzero(grid.occupied)
    R, C = np.mgrid[0:H, 0:W]
    d = grid.resolution * np.sqrt((R[..., None] - rr) ** 2 + (C[..., None] - cc) ** 2
                                  ).min(axis=-1)
    cap = 3 * sigma + grid.resolution
    d = np.minimum(d, cap)
    return np.log(z_hit * np.exp(-0.5 * (d / sigma) ** 2) + z_rand / zmax)


def test_likelihood_field_loglik_against_world_end_points():
    """Σ_b log p(z_b | pose): each beam's end point pose ⊕ mount ⊕ (r cos a, r sin a) in the
    map frame, in float64, looked up in a field computed by brute force (outside the grid:
    the farthest distance's value); non-finite ranges are not counted."""
    g = _room()
    cfg = MclConfig(sigma_hit=0.12, z_hit=0.7, z_rand=0.3)
    zmax = 5.0
    mount = (0.13, -0.07)
    sm = SensorModel(g, cfg, zmax, mount)
    llf = _field_by_hand(g, 0.12, 0.7, 0.3, zmax)
    floor = math.log(0.7 * math.exp(-0.5 * ((0.36 + g.resolution) / 0.12) ** 2) + 0.3 / zmax)
    rng = np.random.default_rng(8)
    ang = np.array([-2.5, -1.0, -0.3, 0.0, 0.4, 1.2, 2.0, 3.0, 0.7, 1.7])
    rngs = np.array([0.5, 1.1, 2.7, 0.8, 4.5, 0.35, 1.9, 0.9, np.nan, np.inf])
    poses = np.column_stack([rng.uniform(-0.5, 3.0, 200), rng.uniform(0.2, 2.6, 200),
                             rng.uniform(-np.pi, np.pi, 200)])
    got, nb = sm.loglik(poses, ang, rngs)
    assert nb == 8
    want = np.zeros(len(poses))
    near_border = np.zeros(len(poses), bool)
    for i, (x, y, th) in enumerate(poses):
        sx = x + math.cos(th) * mount[0] - math.sin(th) * mount[1]
        sy = y + math.sin(th) * mount[0] + math.cos(th) * mount[1]
        for a, r in zip(ang[:8], rngs[:8]):
            u = (sx + r * math.cos(th + a) - g.origin[0]) / g.resolution
            v = (sy + r * math.sin(th + a) - g.origin[1]) / g.resolution
            near_border[i] |= min(u % 1, 1 - u % 1, v % 1, 1 - v % 1) < 1e-4
            c, rr = math.floor(u), math.floor(v)
            inside = 0 <= rr < g.shape[0] and 0 <= c < g.shape[1]
            want[i] += llf[rr, c] if inside else floor
    ok = ~near_border                          # float32 end points: a cell either side
    assert ok.sum() > 190
    np.testing.assert_allclose(got[ok], want[ok], rtol=1e-5)
    assert sm.ll_out == pytest.approx(floor, rel=1e-6)
    # beams with no finite range: a zero log-likelihood over no beams
    z, nb = sm.loglik(poses[:3], ang[:2], np.array([np.nan, np.inf]))
    assert nb == 0 and z.tolist() == [0.0, 0.0, 0.0]


def _wall_grid():
    """Origin (0, 0), 0.1 m cells, 40 × 40: column 30 occupied (its face towards the
    robot at x = 3.05, the cell's centre) from row 5 to row 34 (y 0.5 … 3.5)."""
    cells = np.zeros((40, 40), np.int8)
    cells[5:35, 30] = OCCUPIED
    return OccupancyGrid(cells, 0.1)


def _thick_walls():
    """Origin (0, 0), 0.1 m cells, 40 × 40: a wall two cells thick (columns 30-31, rows 5-34)
    and one along the grid's bottom edge (rows 0-1, columns 5-20)."""
    cells = np.zeros((40, 40), np.int8)
    cells[5:35, 30:32] = OCCUPIED
    cells[0:2, 5:21] = OCCUPIED
    return OccupancyGrid(cells, 0.1)


#: the faces of _thick_walls' occupied cells towards free (or outside) cells, by hand:
#: through the cells' centres, spanning the cells (x0, y0, x1, y1)
_FACES = np.array([
    [3.05, 0.5, 3.05, 3.5], [3.15, 0.5, 3.15, 3.5],      # the wall's west and east sides
    [3.0, 0.55, 3.2, 0.55], [3.0, 3.45, 3.2, 3.45],      # its south and north ends
    [0.5, 0.05, 2.1, 0.05], [0.5, 0.15, 2.1, 0.15],      # the bottom wall's south (outside
    [0.55, 0.0, 0.55, 0.2], [2.05, 0.0, 2.05, 0.2],      # the grid) and north sides, ends
])


def test_expected_ranges_against_the_faces_by_exact_ray_casting():
    """open3d's ray casting against the occupied cells' faces agrees with exact ray-segment
    intersection (simulate.raycast) on the faces listed by hand: from either side of a
    thick wall, past its ends, and from outside the grid onto its edge; range_max when
    nothing is hit."""
    from loctool.pipeline.simulate import raycast
    from loctool.pipeline.worlds import World

    sm = SensorModel(_thick_walls(), MclConfig(model="beam"), 6.0)
    poses = np.array([[1.0, 2.0, 0.0], [3.7, 2.0, math.pi], [3.1, 0.25, math.pi / 2],
                      [3.1, 3.8, -math.pi / 2], [1.3, -0.4, math.pi / 2], [1.3, 0.6, 0.1]])
    ang = np.linspace(-1.2, 1.2, 41) + 0.0123
    got = sm.expected_ranges(poses, ang)
    assert got.dtype == np.float32 and got.shape == (6, 41)
    want, _ = raycast(World(_FACES), poses[:, :2], poses[:, 2:3] + ang[None], 6.0)
    want = np.minimum(want, 6.0)
    assert (want < 6.0).mean() > 0.5 and (want == 6.0).any()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_beam_model_is_the_four_part_mixture():
    """log p(z | pose) of the beam model for ranges below, at and past the expected one
    and a no-return, by hand: z_hit N(z; z*, σ) (scipy.stats.norm) + z_short λ e^{−λz} for
    z < z* + z_max at z = z_max + z_rand / z_max; NaN ranges dropped."""
    cfg = MclConfig(model="beam", sigma_hit=0.2, z_hit=0.6, z_short=0.15, z_max=0.1,
                    z_rand=0.15, lambda_short=0.7)
    zmax = 6.0
    sm = SensorModel(_wall_grid(), cfg, zmax)
    pose = np.array([[1.0, 2.0, 0.0]])
    ang = np.array([0.0, 0.0, 0.0, 0.0, np.pi, 0.0, 0.0])
    z = np.array([1.2, 2.05, 2.4, np.inf, np.inf, np.nan, 5.5])   # z* = 2.05 ahead, 6 behind
    got, nb = sm.loglik(pose, ang, z)
    assert nb == 6
    zs = np.array([2.05, 2.05, 2.05, 2.05, 6.0, 2.05])
    zz = np.array([1.2, 2.05, 2.4, 6.0, 6.0, 5.5])
    p = (0.6 * stats.norm.pdf(zz, zs, 0.2) + 0.15 * stats.expon.pdf(zz, scale=1 / 0.7)
         * (zz < zs) + 0.1 * (zz >= zmax) + 0.15 / zmax)
    assert got[0] == pytest.approx(np.log(p).sum(), rel=1e-5)
    one, nb1 = sm.loglik(pose, ang[2:3], z[2:3])                  # a single beam
    assert nb1 == 1 and one[0] == pytest.approx(np.log(p[2]), rel=1e-5)
    # the mount offset moves the sensor: 0.25 m forward, the wall 0.25 m nearer
    sm2 = SensorModel(_wall_grid(), cfg, zmax, (0.25, 0.0))
    a, _ = sm2.loglik(pose, ang[:1], np.array([1.8]))
    b, _ = sm.loglik(pose + [0.25, 0.0, 0.0], ang[:1], np.array([1.8]))
    assert a[0] == pytest.approx(b[0], rel=1e-6)
    z0, nb0 = sm.loglik(pose, ang[:1], np.array([np.nan]))
    assert nb0 == 0 and z0.tolist() == [0.0]


# -- weights -------------------------------------------------------------------------------

def test_tempered_weights_without_tempering_is_a_softmax():
    """min_ess = 0, or an ESS already above it: w · p^β normalised, as scipy's softmax of
    log w + β ll."""
    rng = np.random.default_rng(1)
    w = rng.uniform(0.1, 1, 50)
    w /= w.sum()
    ll = rng.normal(-40, 3, 50)
    want = softmax(np.log(w) + 0.2 * ll)
    np.testing.assert_allclose(tempered_weights(w, ll, 0.2, 0.0), want, rtol=1e-10)
    assert 1 / np.sum(want ** 2) > 0.05 * 50
    np.testing.assert_allclose(tempered_weights(w, ll, 0.2, 0.05), want, rtol=1e-10)


def test_tempered_weights_bisects_to_the_target_ess():
    """An ESS below min_ess · N at β = power: β is lowered to where the ESS meets the target,
    found here by scipy's brentq on the softmax's ESS; never below it."""
    rng = np.random.default_rng(5)
    N = 200
    w = np.full(N, 1 / N)
    w[:10] *= 1e-302                       # a prior weight the 1e-300 floor lifts
    w /= w.sum()
    ll = rng.normal(-100, 30, N)
    lw = np.log(np.maximum(w, 1e-300))

    def ess(beta):
        q = softmax(lw + beta * ll)
        return 1 / np.sum(q ** 2)

    target = 0.3 * N
    assert ess(1.0) < target
    beta = optimize_brentq(lambda b: ess(b) - target, 0.0, 1.0)
    got = tempered_weights(w, ll, 1.0, 0.3)
    np.testing.assert_allclose(got, softmax(lw + beta * ll), rtol=1e-5)
    assert 1 / np.sum(got ** 2) >= target
    assert got.sum() == pytest.approx(1.0, rel=1e-12)


def optimize_brentq(f, a, b):
    from scipy.optimize import brentq

    return brentq(f, a, b, xtol=1e-14)


# -- estimates and free space ---------------------------------------------------------------

def test_weighted_estimate_picks_the_heaviest_bin_not_the_heaviest_cluster():
    """Three particles of 0.2 in three neighbouring 0.5 m bins against one of 0.4 alone: the
    estimate is the lone one's pose (the heaviest 0.5 m × 0.5 m × 30° bin), its covariance
    zero; the spread is the whole set's: sqrt(var x + var y) and the wrapped heading's
    standard deviation about the circular mean (numpy's weighted moments)."""
    p = np.array([[0.1, 0.1, 0.0], [0.6, 0.1, 0.0], [1.1, 0.1, 0.0], [5.2, -3.3, 3.0]])
    w = np.array([2.0, 2.0, 2.0, 4.0])        # unnormalised
    mean, cov, spread = weighted_estimate(p, w)
    np.testing.assert_allclose(mean, [5.2, -3.3, 3.0], rtol=1e-12)
    np.testing.assert_allclose(cov, np.zeros((3, 3)), atol=1e-20)
    wn = w / w.sum()
    c = np.cov(p[:, :2].T, aweights=wn, bias=True)
    mt = np.angle(wn @ np.exp(1j * p[:, 2]))
    vt = wn @ wrap(p[:, 2] - mt) ** 2
    np.testing.assert_allclose(spread, [math.sqrt(c[0, 0] + c[1, 1]), math.sqrt(vt)],
                               rtol=1e-12)


def test_weighted_estimate_heading_bins_and_the_cluster_radius():
    """Bins split by heading (30° from −π) and a cluster around the heaviest bin: the mean
    and covariance are those of the particles within 1 m and 0.5 rad of that bin's mean,
    by numpy's weighted moments and the circular mean, headings across ±π."""
    p = np.array([
        [2.1, 2.1, 3.10], [2.2, 2.3, -3.12], [2.3, 2.2, 3.00], [2.4, 2.4, 3.05],
        [2.9, 2.2, 2.80],               # 0.63 m from the seed, in the cluster
        [3.2, 2.2, 2.90],               # 0.93 m from the seed, in the cluster
        [3.25, 2.2, 2.20],              # heading 0.85 rad off: not in it
        [2.2, 3.4, -3.00],              # 1.17 m away: not in it
        [-4.2, 2.0, 0.10], [-4.3, 2.0, 0.15],
    ])
    # bins (⌊x/0.5⌋, ⌊y/0.5⌋, ⌊(θ+π)/0.5236⌋), by hand: (4, 4, 11) for particles 0, 2, 3,
    # (4, 4, 0) for 1 (−3.12 is across ±π), (5, 4, 11), (6, 4, 11), (6, 4, 10), (4, 6, 0),
    # and (−9, 4, 6) for the last two
    assert math.floor((-3.12 + math.pi) / 0.5236) == 0
    assert math.floor((3.10 + math.pi) / 0.5236) == 11
    w = np.array([1.0, 1.0, 1.0, 1.0, 1.5, 0.5, 1.0, 1.0, 1.7, 1.7])
    mean, cov, _ = weighted_estimate(p, w)
    # the heaviest bin is (−9, 4, 6), 1.7 + 1.7 = 3.4 against 3.0: its two particles alone
    m = np.array([8, 9])
    wn = w[m] / w[m].sum()
    np.testing.assert_allclose(mean[:2], wn @ p[m, :2], rtol=1e-12)
    assert mean[2] == pytest.approx(np.angle(wn @ np.exp(1j * p[m, 2])), rel=1e-12)
    # lighter: bin (4, 4, 11) wins and its cluster takes every particle within 1 m, 0.5 rad
    w[8:] = 0.5
    mean, cov, _ = weighted_estimate(p, w)
    seed_m = np.array([0, 2, 3])
    sw = w[seed_m] / w[seed_m].sum()
    seed = np.array([*(sw @ p[seed_m, :2]), np.angle(sw @ np.exp(1j * p[seed_m, 2]))])
    d = np.hypot(p[:, 0] - seed[0], p[:, 1] - seed[1])
    near = (d < 1.0) & (np.abs(wrap(p[:, 2] - seed[2])) < 0.5)
    assert near.tolist() == [True] * 6 + [False] * 4
    wn = w[near] / w[near].sum()
    mt = np.angle(wn @ np.exp(1j * p[near, 2]))
    np.testing.assert_allclose(mean, [*(wn @ p[near, :2]), mt], rtol=1e-12)
    dev = np.column_stack([p[near, :2] - mean[:2], wrap(p[near, 2] - mt)])
    np.testing.assert_allclose(cov, np.einsum("n,ni,nj->ij", wn, dev, dev), rtol=1e-10,
                               atol=1e-15)
    np.testing.assert_allclose(cov[:2, :2], np.cov(p[near, :2].T, aweights=wn, bias=True),
                               rtol=1e-10)


def test_free_space_samples_free_cells_uniformly():
    """Uniform over the free cells (χ² test on the counts per cell), uniform within a cell
    (offset mean 1/2, variance 1/12) and in heading over [−π, π); a grid without a free
    cell is refused."""
    cells = np.full((4, 5), OCCUPIED, np.int8)
    free_rc = [(0, 1), (1, 3), (2, 0), (3, 4), (3, 2)]
    for r, c in free_rc:
        cells[r, c] = FREE
    cells[1, 1] = UNKNOWN
    g = OccupancyGrid(cells, 0.2, (1.5, -0.7, 0.0))
    n = 50_000
    s = FreeSpace(g).sample(n, np.random.default_rng(6))
    u = (s[:, 0] - 1.5) / 0.2
    v = (s[:, 1] + 0.7) / 0.2
    col, row = np.floor(u).astype(int), np.floor(v).astype(int)
    assert set(zip(row.tolist(), col.tolist())) == set(free_rc)
    counts = [np.sum((row == r) & (col == c)) for r, c in free_rc]
    assert stats.chisquare(counts).pvalue > 1e-3
    for f in (u - col, v - row, (s[:, 2] + np.pi) / (2 * np.pi)):
        assert abs(f.mean() - 0.5) < 5 * math.sqrt(1 / 12 / n)
        assert abs(f.var() - 1 / 12) < 5 * math.sqrt(1 / 180 / n)
    assert s[:, 2].min() >= -np.pi and s[:, 2].max() < np.pi
    with pytest.raises(DataError, match="no free cell"):
        FreeSpace(OccupancyGrid(np.full((2, 2), OCCUPIED, np.int8), 0.1))


# -- the filter -----------------------------------------------------------------------------

def test_config_validation():
    """The documented limits of MclConfig are enforced."""
    MclConfig(particles_min=10, particles_max=10)
    for kw in (dict(particles_min=600, particles_max=500), dict(particles_fixed=5),
               dict(particles_max=1_000_000, beams=60), dict(kld_bin=(0.5, 0.0, 0.1)),
               dict(alpha=(0.1, -0.1, 0.1, 0.1)), dict(alpha_slow=0.2, alpha_fast=0.1),
               dict(z_hit=0.0, z_rand=0.0, z_short=0.0, z_max=0.0),
               dict(initial_sigma=(0.1, -1.0, 0.1))):
        with pytest.raises(ValueError):
            MclConfig(**kw)
    MclConfig(particles_fixed=10)
    MclConfig(z_hit=0.0, z_rand=0.0, z_short=0.0, z_max=0.1)
    MclConfig(particles_max=50_000, particles_fixed=0, beams=1000)


_ROOM = np.array([[0, 0, 4.5, 0], [4.5, 0, 4.5, 3], [4.5, 3, 0, 3], [0, 3, 0, 0],
                  [1.5, 1.0, 2.1, 1.6]])


def _drive(S=16, step=(0.12, 0.0, 0.06), start=(1.0, 2.3, -0.2), beams=30, mount=(0.0, 0.0)):
    """Truth, odometry and beams ray-cast exactly on the room's walls from the sensor."""
    from loctool.pipeline.geometry import compose2
    from loctool.pipeline.simulate import raycast
    from loctool.pipeline.worlds import World

    truth = np.zeros((S, 3))
    truth[0] = start
    deltas = np.zeros((S, 3))
    deltas[1:] = step
    for k in range(1, S):
        truth[k] = compose2(truth[k - 1], deltas[k])
    sensor = compose2(truth, np.array([mount[0], mount[1], 0.0]))
    ang = np.tile(np.linspace(-np.pi, np.pi, beams, endpoint=False), (S, 1))
    r, _ = raycast(World(_ROOM), sensor[:, :2], sensor[:, 2:3] + ang, 6.0)
    return truth, deltas, ang, r


def _room_grid():
    from loctool.pipeline.gridmap import rasterise_segments

    return rasterise_segments(_ROOM, 0.05, margin=0.3)


def test_run_mcl_tracks_a_short_drive_with_a_fixed_count():
    """From a given pose, beams ray-cast from a sensor mounted off the base: the estimate
    stays within 10 cm and 3° of the truth; scans between updates are dead-reckoned from
    the last estimate (compose2); the count stays particles_fixed; the initial set is the
    given pose's Gaussian (its moments); snapshots are the particles and their weights."""
    from loctool.pipeline.geometry import compose2

    mount = (0.2, -0.05)
    truth, deltas, ang, r = _drive(mount=mount)
    r[4, :6] = np.nan
    cfg = MclConfig(particles_fixed=800, update_min_d=0.2, update_min_a=1.0,
                    alpha=(0.05, 0.05, 0.05, 0.05), map_resolution=0.05)
    sig = np.array([0.1, 0.08, 0.05])
    res = run_mcl(deltas, ang, r, 6.0, _room_grid(), cfg, np.random.default_rng(0),
                  initial=(truth[0], sig), mount_xy=mount, snapshot_at=(0, 7))
    assert res.updated.tolist() == [True, False] + [True, False] * 7
    err = np.hypot(*(res.poses[:, :2] - truth[:, :2]).T)
    assert err.max() < 0.1
    assert np.abs(wrap(res.poses[:, 2] - truth[:, 2])).max() < math.radians(3)
    for k in np.nonzero(~res.updated)[0]:
        np.testing.assert_allclose(res.poses[k], compose2(res.poses[k - 1], deltas[k]),
                                   atol=1e-12)
    assert res.count.tolist() == [800] * 16
    assert sorted(res.snapshots) == [0, 8]
    p0, w0 = res.snapshots[0]
    assert p0.shape == (800, 3) and w0.shape == (800,)
    assert w0.sum() == pytest.approx(1.0, rel=1e-12) and w0.std() > 0
    # no motion before scan 0: the initial Gaussian itself (5 standard errors)
    np.testing.assert_array_less(np.abs(p0.mean(axis=0) - truth[0]), 5 * sig / math.sqrt(800))
    np.testing.assert_array_less(np.abs(p0.std(axis=0) / sig - 1), 5 * math.sqrt(0.5 / 800))
    assert res.recoveries == []
    np.testing.assert_array_equal(res.converged,
                                  (res.spread[:, 0] < 0.3) & (res.spread[:, 1] < 0.15))
    assert res.converged[-1] and res.work_s > 0
    # without the mount the beams are read from the wrong place: the estimate is worse
    bad = run_mcl(deltas, ang, r, 6.0, _room_grid(), cfg, np.random.default_rng(0),
                  initial=(truth[0], sig))
    assert np.hypot(*(bad.poses[:, :2] - truth[:, :2]).T).mean() > 2 * err.mean()


@pytest.mark.parametrize("pmin, pmax, n0", [(100, 5000, 2000), (100, 1500, 1500),
                                            (2500, 5000, 2500)])
def test_run_mcl_initial_count_and_kld_afterwards(pmin, pmax, n0):
    """A given pose starts max(particles_min, min(particles_max, 2000)) particles; after
    each update KLD-sampling's count lies within [particles_min, particles_max]."""
    truth, deltas, ang, r = _drive(S=5)
    cfg = MclConfig(particles_min=pmin, particles_max=pmax, update_min_d=0.0,
                    update_min_a=0.0)
    res = run_mcl(deltas, ang, r, 6.0, _room_grid(), cfg, np.random.default_rng(1),
                  initial=(truth[0], np.array([0.1, 0.1, 0.05])), snapshot_at=(0,))
    assert len(res.snapshots[0][0]) == n0
    assert np.all((res.count >= pmin) & (res.count <= pmax))
    assert res.count[-1] < pmax or pmax == pmin


def test_run_mcl_global_start_converges_with_kld():
    """Unknown start: particles_max particles over the free space, then fewer as the
    belief concentrates (KLD-sampling), ending within 10 cm of the truth."""
    truth, deltas, ang, r = _drive(S=24, step=(0.1, 0.0, 0.1), beams=40)
    cfg = MclConfig(particles_min=300, particles_max=20000, update_min_d=0.0,
                    update_min_a=0.0, alpha=(0.05, 0.05, 0.05, 0.05))
    g = _room_grid()
    res = run_mcl(deltas, ang, r, 6.0, g, cfg, np.random.default_rng(3), snapshot_at=(0,))
    p0, _ = res.snapshots[0]
    assert len(p0) == 20000
    rr, cc = g.to_cell(p0[:, 0], p0[:, 1])
    assert np.all(g.cells[rr, cc] == FREE)
    assert res.count[-1] < 2000
    assert np.hypot(*(res.poses[-1, :2] - truth[-1, :2])) < 0.1
    assert res.recoveries == []


def test_run_mcl_restarts_globally_when_lost():
    """Scans from a pose far from the given start: the fast average of the beam likelihood
    falls below the slow one, the injection share reaches reset_share and the filter starts
    over with particles_max particles; a recovery is recorded and the truth found."""
    truth, deltas, ang, r = _drive(S=40, step=(0.0, 0.0, 0.1), start=(3.4, 0.8, 2.0))
    good = _drive(S=1, step=(0.0, 0.0, 0.0), start=(1.0, 2.3, 0.0))[3]
    r[:3] = good[0]                          # the first scans agree with the start (roughly)
    cfg = MclConfig(particles_min=300, particles_max=8000, update_min_d=0.0,
                    update_min_a=0.0, alpha_fast=0.5, alpha_slow=0.01,
                    convergence=ConvergenceConfig(recovery="augmented"))
    res = run_mcl(deltas, ang, r, 6.0, _room_grid(), cfg, np.random.default_rng(4),
                  initial=(np.array([1.0, 2.3, 0.0]), np.array([0.05, 0.05, 0.02])))
    assert len(res.recoveries) >= 1 and res.recoveries[0] >= 1
    assert 8000 in res.count.tolist()                # the global restart
    assert res.count[-1] == 300
    assert np.hypot(*(res.poses[-1, :2] - truth[-1, :2])) < 0.05


def test_kld_size_on_weighted_spread_sets():
    """Unequal weights over many bins, where the stopping point depends on the draws: the
    count is the brute-force loop's over the first pass (8 × N draws) when that pass
    reaches the bound, else over a second pass of particles_max draws after it."""
    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(-6, 6, 300), rng.uniform(-3, 9, 300),
                         rng.uniform(-np.pi, np.pi, 300)])
    w = rng.uniform(0.1, 1.0, 300) ** 3
    w /= w.sum()
    # the first pass decides: m = 8 · 300 = 2400 < particles_max
    cfg = _cfg(kld_bin=(0.7, 1.3, 0.4), kld_err=0.15, kld_z=0.9, particles_max=5000)
    g = np.random.default_rng(21)
    want = _kld_brute(p, w, cfg, copy.deepcopy(g), 2400)
    assert 100 < want < 2400
    assert _kld_size(p, w, cfg, g) == want
    # the first pass falls short: the second, after it, decides
    cfg = _cfg(kld_bin=(0.7, 1.3, 0.4), kld_err=0.03, kld_z=0.95, particles_max=9000)
    g = np.random.default_rng(22)
    g2 = copy.deepcopy(g)
    assert _kld_brute(p, w, cfg, g2, 2400) == 2400
    want = _kld_brute(p, w, cfg, g2, 9000)
    assert 2400 < want < 9000
    assert _kld_size(p, w, cfg, g) == want


# -- survivors of the mutation run: exact cases --------------------------------------------

def test_kld_prefix_fine_bins_count_every_bin_apart():
    """Bins of 1 µm × 1 µm × 1 mrad give bin indices up to 10⁶ (x, y) and ±1500 (θ): twelve
    particles in twelve distinct bins, chosen in pairs that differ in two indices at once,
    are still twelve bins, so the stopping point is the loop's over the same draws (the set
    of index tuples), k = 12's bound (about 247), not k = 11's (about 232)."""
    u = 1e-6
    p = np.array([
        [0.5 * u, 0.5 * u, -1.4995], [0.5 * u, 1.5 * u, -0.4905],  # (0, 0, −1500), (0, 1, −491)
        [0.5 * u, 1009.5 * u, 0.0005], [0.5 * u, 0.5 * u, 0.0015],  # (0, 1009, 0), (0, 0, 1)
        [1.5 * u, 1.0000035, 0.0025], [0.5 * u, 0.5 * u, 0.0025],  # (1, 1000003, 2), (0, 0, 2)
        [1.0000035, 0.5 * u, 0.0035], [0.5 * u, 1.5 * u, 0.0035],  # (1000003, 0, 3), (0, 1, 3)
        [0.5 * u, 1.0000045, 0.0045], [1.5 * u, 0.5 * u, 0.0045],  # (0, 1000004, 4), (1, 0, 4)
        [0.5 * u, 0.5 * u, 1.0105], [0.5 * u, 1.5 * u, 0.0005],  # (0, 0, 1010), (0, 1, 0)
    ])
    cfg = _cfg(kld_bin=(u, u, 0.001))
    bins = {tuple(math.floor(v / b) for v, b in zip(q, cfg.kld_bin)) for q in p}
    assert len(bins) == 12
    w = np.full(12, 1 / 12)
    for seed in (0, 1, 2):
        want = _kld_brute(p, w, cfg, np.random.default_rng(seed), 1000)
        assert want == math.ceil(float(kld_count(12, 0.05, 0.99)))
        assert _kld_prefix(p, w, cfg, np.random.default_rng(seed), 1000) == want


def test_kld_prefix_heading_bins_wider_than_1009_apart():
    """Headings in 0.005 rad bins run from −629 to 628: bins (0, i, 600) and (0, i + 1, −409)
    are distinct, and a key packing y by a fixed 1009 heading bins took them for one (the
    count was half). Twelve particles in twelve such bins: the loop's stopping point over the
    same draws, k = 12's bound."""
    y = 0.25 + 0.5 * np.arange(6)
    p = np.concatenate([np.column_stack([np.full(6, 0.25), y, np.full(6, 600.5 * 0.005)]),
                        np.column_stack([np.full(6, 0.25), y + 0.5,
                                         np.full(6, -408.5 * 0.005)])])
    cfg = _cfg(kld_bin=(0.5, 0.5, 0.005))
    assert len({tuple(math.floor(v / b) for v, b in zip(q, cfg.kld_bin)) for q in p}) == 12
    w = np.full(12, 1 / 12)
    for seed in (0, 1):
        want = _kld_brute(p, w, cfg, np.random.default_rng(seed), 1000)
        assert want == math.ceil(float(kld_count(12, cfg.kld_err, cfg.kld_z)))
        assert _kld_prefix(p, w, cfg, np.random.default_rng(seed), 1000) == want


def test_kld_size_first_pass_of_eight_times_the_set():
    """Thirty particles (ten of them rare): the first pass has 8 × 30 = 240 draws, which fall
    short of the bound here although 9 × 30 draws would reach it (at 242); the count is
    then the loop's over a second pass of particles_max draws after the first."""
    N = 30
    p = np.column_stack([np.arange(N) * 0.6 + 0.1, np.full(N, 0.1), np.full(N, 0.05)])
    w = np.where(np.arange(N) < 20, 1.0, 0.12)
    w /= w.sum()
    cfg = _cfg(kld_err=0.1, particles_min=10, particles_max=3000)
    g = np.random.default_rng(1)
    assert _kld_brute(p, w, cfg, copy.deepcopy(g), 9 * N) == 242
    g2 = copy.deepcopy(g)
    assert _kld_brute(p, w, cfg, g2, 8 * N) == 8 * N
    want = _kld_brute(p, w, cfg, g2, 3000)
    assert want == 229
    assert _kld_size(p, w, cfg, g) == want


def test_kld_count_of_integer_and_float_counts():
    """Integer counts (numpy int64, Python int) and the same counts as floats give the same
    bound (hand value for k = 2 in the first test)."""
    ks = np.array([1, 2, 3, 40], np.int64)
    np.testing.assert_array_equal(kld_count(ks, 0.05, 0.99), kld_count(ks.astype(float), 0.05,
                                                                       0.99))


def test_low_variance_draw_zero_skips_a_zero_weight_particle():
    """A draw r = 0 (Generator.random() may return 0.0): pointer m at m/M takes the particle
    whose cumulative interval [c_{i−1}, c_i) holds it, so a leading particle of weight 0 is
    never drawn: w = (0, 1/4, 1/4, 1/2), c = (0, 1/4, 1/2, 1), pointers 0, 1/4, 1/2, 3/4 →
    particles 1, 2, 3, 3."""
    w = np.array([0.0, 0.25, 0.25, 0.5])
    assert low_variance(w, 4, _FixedU(0.0)).tolist() == [1, 2, 3, 3]


def test_odometry_decomposition_at_the_heading_threshold():
    """A motion of exactly 1 µm (hypot(0, 1e−6) = 1e−6) is below the threshold of a heading
    of its own (δtrans > 1e−6): δrot1 = 0, δtrans = 1e−6, δrot2 = dθ."""
    got = odometry_decomposition(np.array([0.0, 1e-6, 0.3]))
    assert got == (0.0, 1e-6, pytest.approx(0.3, rel=1e-15))


def test_sample_motion_moments_of_all_three_parts():
    """Forward motion with δrot1 = −0.5, δtrans = 0.5, δrot2 = 0.3 (by construction): the
    sampled parts read back from the poses (δrot1 from the direction of travel, δtrans its
    length, δrot2 the rest of the turn) have table 5.6's means and variances
    α1 δrot1² + α2 δtrans², α3 δtrans² + α4 (δrot1² + δrot2²), α1 δrot2² + α2 δtrans²
    (Monte Carlo, 5 standard errors)."""
    n = 100_000
    th0 = 0.7
    p = np.tile([0.3, -1.2, th0], (n, 1))
    r1, t, r2 = -0.5, 0.5, 0.3
    # the motion in the robot frame: δtrans along δrot1, then the rest of the turn
    delta = np.array([t * math.cos(r1), t * math.sin(r1), r1 + r2])
    a = (0.02, 0.01, 0.01, 0.02)
    q = sample_motion(p, delta, a, np.random.default_rng(11))
    d = q[:, :2] - p[:, :2]
    g1 = wrap(np.arctan2(d[:, 1], d[:, 0]) - th0)
    gt = np.hypot(d[:, 0], d[:, 1])
    g2 = wrap(q[:, 2] - th0 - g1)
    var = [0.02 * 0.25 + 0.01 * 0.25, 0.01 * 0.25 + 0.02 * (0.25 + 0.09),
           0.02 * 0.09 + 0.01 * 0.25]
    for g, mu, v in zip((g1, gt, g2), (r1, t, r2), var):
        assert abs(g.mean() - mu) < 5 * math.sqrt(v / n)
        assert abs(g.var() - v) < 5 * v * math.sqrt(2 / n)


def test_likelihood_field_mount_on_one_axis_and_a_single_beam():
    """A mount of exactly (1, 0) or (0, 1) moves the sensor to pose ⊕ mount (complex numbers:
    x + iy + e^{iθ}(mx + i my)), as a pose moved there reads without a mount; a single beam
    counts (nb = 1) and the beams' log-likelihoods add up."""
    g = _room()
    cfg = MclConfig(sigma_hit=0.12, z_hit=0.7, z_rand=0.3)
    rng = np.random.default_rng(3)
    poses = np.column_stack([rng.uniform(0.0, 2.0, 50), rng.uniform(0.8, 2.0, 50),
                             rng.uniform(-np.pi, np.pi, 50)])
    ang = np.array([0.3, -1.1, 2.2])
    r = np.array([0.7, 1.3, 0.45])
    plain = SensorModel(g, cfg, 5.0)
    for mount in ((1.0, 0.0), (0.0, 1.0)):
        s = poses[:, 0] + 1j * poses[:, 1] + np.exp(1j * poses[:, 2]) * complex(*mount)
        moved = np.column_stack([s.real, s.imag, poses[:, 2]])
        got, nb = SensorModel(g, cfg, 5.0, mount).loglik(poses, ang, r)
        want, _ = plain.loglik(moved, ang, r)
        assert nb == 3
        np.testing.assert_allclose(got, want, rtol=1e-12)
        assert np.abs(got - plain.loglik(poses, ang, r)[0]).max() > 1.0
    ones = [plain.loglik(poses, ang[i:i + 1], r[i:i + 1]) for i in range(3)]
    assert all(nb == 1 for _, nb in ones)
    assert all(v.max() < 0 for v, _ in ones)
    np.testing.assert_allclose(sum(v for v, _ in ones), plain.loglik(poses, ang, r)[0],
                               rtol=1e-12)


def test_config_accepts_its_boundaries():
    """Equal slow and fast rates are allowed (alpha_slow <= alpha_fast), as is any one of the
    four mixture weights alone."""
    MclConfig(alpha_slow=0.1, alpha_fast=0.1)
    MclConfig(particles_min=300, particles_max=300)
    for z in ("z_hit", "z_rand", "z_short", "z_max"):
        MclConfig(**{"z_hit": 0.0, "z_rand": 0.0, "z_short": 0.0, "z_max": 0.0, z: 0.1})
    with pytest.raises(ValueError, match="alpha_slow"):
        MclConfig(alpha_slow=0.3, alpha_fast=0.2)


def test_tempered_weights_extreme_prior_and_offset():
    """A prior weight of 1e−250 on the only likely particle, the other 1000 nats below:
    w p normalised is (1, r)/(1 + r), r = exp(−1000 + 250 ln 10) (by hand), not NaN; and a
    common offset of −10⁶ on the log-likelihoods (many beams) changes no weight beyond
    rounding (softmax of log w + β d with the offsets d, dyadic so ll − max ll is exact)."""
    got = tempered_weights(np.array([1e-250, 1.0]), np.array([0.0, -1000.0]), 1.0, 0.0)
    r = math.exp(-1000 + 250 * math.log(10))
    np.testing.assert_allclose(got, [1 / (1 + r), r / (1 + r)], rtol=1e-12)
    rng = np.random.default_rng(2)
    d = np.round(rng.normal(0, 8, 40) * 64) / 64
    d -= d.max()
    w = rng.uniform(0.2, 1.0, 40)
    want = softmax(np.log(w) + 0.3 * d)
    np.testing.assert_allclose(tempered_weights(w, -1e6 + d, 0.3, 0.0), want, rtol=1e-12)


def test_tempered_weights_bisection_from_just_below_the_target():
    """ESS at β = power = 1 between half the target and the target (30 of 50): β is lowered;
    25 halvings of [0, 1] give the largest multiple of 2^−25 below the β* where the ESS
    meets the target (scipy's brentq), exactly: the weights are softmax(log w + β ll)."""
    rng = np.random.default_rng(7)
    N = 100
    w = np.full(N, 1 / N)
    ll = rng.normal(-50, 1.6, N)

    def ess(beta):
        return 1 / np.sum(softmax(np.log(w) + beta * ll) ** 2)

    target = 0.5 * N
    assert target / 2 < ess(1.0) < target
    bstar = optimize_brentq(lambda b: ess(b) - target, 0.0, 1.0)
    beta = math.floor(bstar * 2 ** 25) / 2 ** 25
    assert math.floor(bstar * 2 ** 26) % 2 == 1          # a 26th halving would move it
    got = tempered_weights(w, ll, 1.0, 0.5)
    np.testing.assert_allclose(got, softmax(np.log(w) + beta * ll), rtol=1e-11)


def test_weighted_estimate_bins_by_y_and_heading_and_any_weight_scale():
    """The heaviest bin told apart along y (0.5 m), along the heading (30° from −π; θ = 0
    lies in bin 5, just below the edge at −π + 6 · 0.5236), and over 500 m of map: each
    case by hand, as in the x case above; weights of any scale (1e−200) give the same."""
    # y: three of 0.2 in bins y = 0, 1, 2 against one of 0.4: the lone one's pose
    p = np.array([[0.1, 0.1, 0.0], [0.1, 0.6, 0.0], [0.1, 1.1, 0.0], [-3.3, 5.2, 3.0]])
    w = np.array([2.0, 2.0, 2.0, 4.0])
    np.testing.assert_allclose(weighted_estimate(p, w)[0], [-3.3, 5.2, 3.0], rtol=1e-12)
    tiny = weighted_estimate(p, w * 1e-200)
    for a, b in zip(tiny, weighted_estimate(p, w)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300)
    # heading: 0.35 in bin 6 (θ = 0.1), 0.35 in bin 7 (0.7), 0.4 in bin 8 (1.3) alone
    p = np.array([[1.0, 1.0, 0.1], [1.0, 1.0, 0.7], [1.0, 1.0, 1.3]])
    mean, cov, _ = weighted_estimate(p, np.array([0.35, 0.35, 0.4]))
    np.testing.assert_allclose(mean, [1.0, 1.0, 1.3], rtol=1e-12)
    # θ = 0 and −0.4 share bin 5 (0.3 + 0.3) against θ = 0.4 in bin 6 (0.45): the seed is
    # at −0.2, its cluster (within 0.5 rad) the two; the mean −0.2
    assert math.floor(math.pi / 0.5236) == 5
    p = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, -0.4], [1.0, 1.0, 0.4]])
    mean, _, _ = weighted_estimate(p, np.array([0.3, 0.3, 0.45]))
    np.testing.assert_allclose(mean, [1.0, 1.0, -0.2], rtol=1e-12)
    # 504.5 m apart in y, headings in bins 6 and 5: two bins of 0.3, a third of 0.4 wins
    p = np.array([[0.1, 0.1, 0.1], [0.1, 504.6, -0.1], [50.2, 50.2, 0.0]])
    mean, _, _ = weighted_estimate(p, np.array([0.3, 0.3, 0.4]))
    np.testing.assert_allclose(mean, [50.2, 50.2, 0.0], rtol=1e-12, atol=1e-15)


def test_run_mcl_progress_timing_and_convergence_flags(progress_log):
    """One tick per scan on a bar "mcl" of S scans, each with the particle count, the
    position spread and the map fit after it; work_s is positive and within the call's
    wall time; a scan is converged exactly when its heaviest cluster holds converged_mass
    of the weight, the cluster's spreads (from its covariance) are strictly below the
    thresholds and the map explains converged_fit of the beams at the estimate (each
    threshold set to the widest scan's own value, so that scan alone is not converged)."""
    import time

    truth, deltas, ang, r = _drive(S=6)
    # plain resampling and one field: with a fixed count the flags then change nothing
    # else in the run
    base = dict(particles_fixed=300, update_min_d=0.0, update_min_a=0.0,
                cluster_min_particles=0, sigma_hit_global=MclConfig().sigma_hit)
    init = (truth[0], np.array([0.1, 0.1, 0.05]))
    ref = run_mcl(deltas, ang, r, 6.0, _room_grid(), MclConfig(**base),
                  np.random.default_rng(5), initial=init)
    assert ref.converged.all() and np.all(ref.mode_mass >= 0.9) and np.all(ref.fit >= 0.5)
    sp = np.sqrt(np.column_stack([ref.covariances[:, 0, 0] + ref.covariances[:, 1, 1],
                                  ref.covariances[:, 2, 2]]))
    k, j = int(np.argmax(sp[:, 0])), int(np.argmax(sp[:, 1]))   # the widest clusters
    cfg = MclConfig(**base, converged_spread=float(sp[k, 0]), converged_heading=3.0)
    t0 = time.perf_counter()
    res = run_mcl(deltas, ang, r, 6.0, _room_grid(), cfg, np.random.default_rng(5),
                  initial=init, progress=progress_log)
    elapsed = time.perf_counter() - t0
    np.testing.assert_array_equal(res.spread, ref.spread)      # the thresholds only flag
    assert res.converged.tolist() == [bool(s < sp[k, 0]) for s in sp[:, 0]]
    assert not res.converged[k] and res.converged.any()
    cfg = MclConfig(**base, converged_spread=5.0, converged_heading=float(sp[j, 1]))
    res2 = run_mcl(deltas, ang, r, 6.0, _room_grid(), cfg, np.random.default_rng(5),
                   initial=init)
    assert res2.converged.tolist() == [bool(s < sp[j, 1]) for s in sp[:, 1]]
    # the mass rule, from a wide start (the cluster's mass then varies from scan to scan):
    # a threshold between the two lightest masses flags exactly the heavier scans
    wide = (truth[0], np.array([0.5, 0.5, 0.4]))
    refw = run_mcl(deltas, ang, r, 6.0, _room_grid(), MclConfig(**base),
                   np.random.default_rng(5), initial=wide)
    lo, nxt = np.unique(refw.mode_mass)[:2]
    assert nxt - lo > 1e-6
    cc = ConvergenceConfig(converged_mass=float(0.5 * (lo + nxt)), converged_fit=0.0)
    res3 = run_mcl(deltas, ang, r, 6.0, _room_grid(),
                   MclConfig(**base, convergence=cc, converged_spread=5.0,
                             converged_heading=5.0), np.random.default_rng(5), initial=wide)
    assert res3.converged.tolist() == [bool(x > lo) for x in refw.mode_mass]
    assert not res3.converged.all()
    f = int(np.argmin(ref.fit))
    cc = ConvergenceConfig(converged_fit=float(ref.fit[f]) + 1e-12)
    res4 = run_mcl(deltas, ang, r, 6.0, _room_grid(), MclConfig(**base, convergence=cc),
                   np.random.default_rng(5), initial=init)
    assert res4.converged.tolist() == [bool(x > ref.fit[f]) for x in ref.fit]
    assert 0 < res.work_s <= elapsed
    assert progress_log.ticks == [("mcl", 6, 1, {"particles": int(res.count[k]),
                                                 "spread_m": float(ref.spread[k, 0]),
                                                 "fit": round(float(res.fit[k]), 2)})
                                  for k in range(6)]
    assert [(b["label"], b["total"], b["done"]) for b in progress_log.bars] == [("mcl", 6, 6)]


def test_run_mcl_scans_without_a_finite_range_keep_the_weights():
    """An update whose scan has no finite range leaves the weights as they were: the
    uniform 1/N of the initial set (N = 2000) or of the resampled one, summing to 1 (and
    KLD-sampling draws from them); a scan with ranges weights the particles."""
    truth, deltas, ang, r = _drive(S=4)
    r[0] = np.nan
    r[2] = np.nan
    cfg = MclConfig(particles_min=100, particles_max=3000, update_min_d=0.0,
                    update_min_a=0.0, cluster_min_particles=0)
    res = run_mcl(deltas, ang, r, 6.0, _room_grid(), cfg, np.random.default_rng(2),
                  initial=(truth[0], np.array([0.1, 0.1, 0.05])), snapshot_at=(0, 1, 2))
    for k, n in ((0, 2000), (2, int(res.count[1]))):
        p, w = res.snapshots[k]
        assert len(p) == n and np.all(w == 1.0 / n)
    assert res.snapshots[1][1].std() > 0
    assert np.all((res.count >= 100) & (res.count <= 3000))


def _replay_injection(res, sensor, ang, r, cfg):
    """The counts and recoveries of a run with particles_fixed by augmented MCL (Thrun et
    al., table 8.3) written out over the run's snapshots: w_avg the mean per-beam likelihood
    exp(ll/nb) over the particles not injected at the last resampling (the set's leading
    ones; ll from SensorModel), w_slow and w_fast its running averages (starting at the
    first w_avg, w_slow never below w_fast), the share max(0, 1 − w_fast/(ratio w_slow)) of
    particles_max added, or a global restart at reset_share; a recovery is noted at an
    injection more than 20 scans after the last one noted."""
    slow = fast = 0.0
    counts, rec, fresh = [], [], 0
    for k in range(len(ang)):
        p, _ = res.snapshots[k]
        ll, nb = sensor.loglik(p, ang[k], r[k])
        old = len(p) - fresh
        if nb and old:
            avg = float(np.mean(np.exp(ll[:old] / nb)))
            slow = avg if slow == 0 else (1 - cfg.alpha_slow) * slow + cfg.alpha_slow * avg
            fast = avg if fast == 0 else (1 - cfg.alpha_fast) * fast + cfg.alpha_fast * avg
            slow = max(slow, fast)
        share = max(0.0, 1 - fast / (cfg.recovery_ratio * slow)) if slow > 0 else 0.0
        if share >= cfg.reset_share:
            kept, fresh, slow, fast = 0, cfg.particles_max, 0.0, 0.0
        else:
            kept, fresh = cfg.particles_fixed, round(share * cfg.particles_max)
        counts.append(kept + fresh)
        if fresh and (not rec or k - rec[-1] > 20):
            rec.append(k)
    return counts, rec


@pytest.mark.parametrize("reset_share", [1.0, 0.2])
def test_run_mcl_injection_bookkeeping(reset_share):
    """Three scans that fit, then 27 that fit nowhere (0.3 m all round): the counts
    (particles_fixed + the injected) and the recoveries are those of augmented MCL replayed
    over the snapshots (_replay_injection); without a restart the injection goes on and a
    recovery is noted at its start and 21 scans later; with reset_share 0.2 a global
    restart puts particles_max particles exactly."""
    S = 30
    truth, deltas, ang, r = _drive(S=S, step=(0.05, 0.0, 0.05))
    r[3:] = 0.3
    cfg = MclConfig(particles_fixed=200, particles_min=10, particles_max=400,
                    update_min_d=0.0, update_min_a=0.0, alpha_slow=0.001, alpha_fast=0.5,
                    reset_share=reset_share, convergence=ConvergenceConfig(recovery="augmented"),
                    cluster_min_particles=0, global_candidates=0, sigma_hit_global=0.08,
                    slip_share=0.0)
    grid = _room_grid()
    res = run_mcl(deltas, ang, r, 6.0, grid, cfg, np.random.default_rng(6),
                  initial=(truth[0], np.array([0.05, 0.05, 0.02])),
                  snapshot_at=tuple(range(S)))
    counts, rec = _replay_injection(res, SensorModel(grid, cfg, 6.0), ang, r, cfg)
    assert res.count.tolist() == counts
    assert res.recoveries == rec
    if reset_share == 1.0:
        assert np.all(res.count[3:] > 200) and rec == [3, 24]
    else:
        assert 400 in counts and len(set(counts)) > 2


def test_weighted_estimate_cluster_bounds_are_strict():
    """The cluster is the particles strictly within 1 m and 0.5 rad of the seed: a particle
    exactly 1 m away (hypot(1, 0)) and one exactly 0.5 rad off (dyadic values, exact in
    floats) are left out, so the estimate is the seed particle itself."""
    p = np.array([[0.25, 0.25, 0.0], [1.25, 0.25, 0.0], [0.25, 0.25, 0.5]])
    mean, cov, _ = weighted_estimate(p, np.array([0.5, 0.25, 0.25]))
    assert mean.tolist() == [0.25, 0.25, 0.0]
    assert np.all(cov == 0.0)


def test_run_mcl_kld_count_draws_by_the_weights():
    """A wide initial set (0.6 m, 0.6 rad) weighted by one sharp scan (power 1, no
    tempering): KLD-sampling's count after the update draws by the weights (the loop over
    the snapshot's weights stops below 200 draws for every seed), far below the count of
    uniform draws over the same particles (over 5000)."""
    truth, deltas, ang, r = _drive(S=1)
    cfg = MclConfig(particles_min=50, particles_max=20000, likelihood_power=1.0,
                    min_ess=0.0)
    res = run_mcl(deltas, ang, r, 6.0, _room_grid(), cfg, np.random.default_rng(3),
                  initial=(truth[0], np.array([0.6, 0.6, 0.6])), snapshot_at=(0,))
    p, w = res.snapshots[0]
    by_w = [_kld_brute(p, w, cfg, np.random.default_rng(s), 20000) for s in range(5)]
    flat = np.full(len(p), 1 / len(p))
    uniform = [_kld_brute(p, flat, cfg, np.random.default_rng(s), 20000) for s in range(2)]
    assert max(by_w) < 200 and min(uniform) > 5000
    assert res.count[0] < 200


def test_expected_ranges_do_not_depend_on_reused_memory():
    """The scene's every vertex is written: built right after float32 buffers of the
    vertex array's size (100 faces × 4 vertices × 3) holding −5 are freed (so the allocator
    hands that memory back), the ranges are still exact ray-segment intersections with the
    faces listed by hand (simulate.raycast)."""
    from loctool.pipeline.simulate import raycast
    from loctool.pipeline.worlds import World

    poses = np.array([[1.0, 2.0, 0.0], [3.7, 2.0, math.pi], [1.3, 0.6, 0.1]])
    ang = np.linspace(-1.2, 1.2, 41) + 0.0123
    want, _ = raycast(World(_FACES), poses[:, :2], poses[:, 2:3] + ang[None], 6.0)
    for _ in range(3):
        junk = [np.full(1200, -5.0, np.float32) for _ in range(50)]
        del junk
        sm = SensorModel(_thick_walls(), MclConfig(model="beam"), 6.0)
        np.testing.assert_allclose(sm.expected_ranges(poses, ang), np.minimum(want, 6.0),
                                   rtol=1e-5, atol=1e-5)


def test_cluster_resample_keeps_every_live_cluster_and_its_mass():
    """Four clusters of 2 m × 2 m × 90° cells holding 0.7, 0.2999, 1e-4 and 1e-9 of the
    weight (the last below cluster_drop × the heaviest): the first three keep their mass
    exactly (the weights of their new particles, renormalised over the live ones), the
    light ones get at least cluster_min_particles, the heavy one n × its mass; every index
    drawn belongs to its own cluster (a loop over the particles' cells), the dead one is
    gone."""
    rng = np.random.default_rng(0)
    centres = np.array([[1.0, 1.0, 0.8], [5.0, 1.0, 0.8], [1.0, 5.0, 2.0], [9.0, 9.0, -2.0]])
    mass = np.array([0.7, 0.2999, 1e-4, 1e-9])
    sizes = [400, 300, 200, 100]
    p = np.concatenate([c + rng.uniform(-0.4, 0.4, (k, 3)) for c, k in zip(centres, sizes)])
    w = np.concatenate([rng.random(k) for k in sizes])
    label = np.repeat(np.arange(4), sizes)
    for c in range(4):
        w[label == c] *= mass[c] / w[label == c].sum()
    cfg = MclConfig(cluster_min_particles=50, cluster_drop=1e-6)
    idx, nw = cluster_resample(p, w, 1000, cfg, np.random.default_rng(1))
    cell = [tuple(np.floor(x / np.array(cfg.cluster_bin)).astype(int)) for x in p]
    assert len({cell[i] for i in range(len(p)) if label[i] == 0}) == 1   # one cell each
    live = mass[:3] / mass[:3].sum()
    assert nw.sum() == pytest.approx(1.0, rel=1e-12)
    for c in range(4):
        mine = label[idx] == c
        if c == 3:
            assert not mine.any()
            continue
        assert nw[mine].sum() == pytest.approx(live[c], rel=1e-9)
        assert mine.sum() == max(50, round(1000 * live[c]))
    assert all(cell[i] == cell[j] for i, j in zip(idx, idx))   # drawn within its cluster


def test_informed_sample_draws_where_the_scan_fits():
    """A global start from 200,000 candidates weighed by 12 beams of a scan from (1.0, 2.3,
    −0.2): over five times as many of the 5,000 particles lie within 0.5 m and 0.3 rad of the
    truth as uniform draws put there (5.7 % against 0.7 % with these seeds; the weights
    are tempered to an effective sample size of 2 × 5,000, so the draw stays wide), every
    one in a free cell; without candidates the draw is uniform."""
    from loctool.pipeline.mcl import FreeSpace, informed_sample
    truth, _, ang, r = _drive(S=1, beams=60)
    g = _room_grid()
    cfg = MclConfig(global_candidates=200_000, global_beams=12)
    sensor = SensorModel(g, cfg, 6.0)
    p = informed_sample(FreeSpace(g), sensor, 5000, ang[0], r[0], cfg,
                        np.random.default_rng(2))
    near = (np.hypot(p[:, 0] - truth[0, 0], p[:, 1] - truth[0, 1]) < 0.5) & (
        np.abs(wrap(p[:, 2] - truth[0, 2])) < 0.3)
    rr, cc = g.to_cell(p[:, 0], p[:, 1])
    assert np.all(g.cells[rr, cc] == FREE)
    u = FreeSpace(g).sample(5000, np.random.default_rng(2))
    near_u = (np.hypot(u[:, 0] - truth[0, 0], u[:, 1] - truth[0, 1]) < 0.5) & (
        np.abs(wrap(u[:, 2] - truth[0, 2])) < 0.3)
    assert near.mean() > 5 * near_u.mean() and near.mean() > 0.03
    flat = informed_sample(FreeSpace(g), sensor, 5000, ang[0], r[0],
                           MclConfig(global_candidates=0), np.random.default_rng(2))
    np.testing.assert_array_equal(flat, u)
