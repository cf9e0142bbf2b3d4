"""pipeline/mapfit.py: the map-fit score against ray-cast scans (simulate.raycast) and the
grid's own cells, the recovery-on-evidence rule over hand-made fit sequences, and what MCL
and grid Markov localization do with them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from loctool.pipeline.gridmap import (
    UNKNOWN,
    OccupancyGrid,
    log_likelihood_field,
    rasterise_segments,
)
from loctool.pipeline.mapfit import (
    ConvergenceConfig,
    FitMonitor,
    MapFit,
    RivalCheck,
    fit_metrics,
)
from loctool.pipeline.markov import GridMarkovConfig, run_grid
from loctool.pipeline.mcl import MclConfig, run_mcl
from loctool.pipeline.simulate import raycast
from loctool.pipeline.worlds import World

#: an L-shaped room 6 × 4 m with a box and a partition: no pose looks like another
_ROOM = np.array([[0, 0, 6, 0], [6, 0, 6, 2.5], [6, 2.5, 4, 2.5], [4, 2.5, 4, 4],
                  [4, 4, 0, 4], [0, 4, 0, 0], [1.0, 1.0, 1.6, 1.0], [1.6, 1.0, 1.6, 1.5],
                  [1.6, 1.5, 1.0, 1.5], [1.0, 1.5, 1.0, 1.0], [2.5, 4, 2.5, 3.0]], float)
ANG = np.linspace(-np.pi, np.pi, 90, endpoint=False)


def _scan(pose, mount=(0.0, 0.0), range_max=8.0):
    """Ranges of ANG from the laser at ``mount`` on the robot at ``pose`` (raycast)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    o = np.array([[pose[0] + c * mount[0] - s * mount[1], pose[1] + s * mount[0] + c * mount[1]]])
    r, _ = raycast(World(_ROOM), o, (pose[2] + ANG)[None, :], range_max)
    return r[0]


@pytest.fixture(scope="module")
def grid():
    return rasterise_segments(_ROOM, 0.05, margin=0.5)


def test_fit_is_one_at_the_true_pose_and_falls_away_from_it(grid):
    """Ray-cast beams from the true pose all end on a wall cell (share 1); the same scan
    read 0.5 m or 20° off explains far fewer; a range cut short by 1 m (a person) is not
    explained; the mean log-likelihood is the field's own value at the end cells."""
    pose = np.array([3.0, 1.8, 0.4])
    r = _scan(pose)
    fit = MapFit(grid, 0.2, 8.0)
    share, ll = fit.score(pose, ANG, r)
    assert share == 1.0
    llf = log_likelihood_field(grid, 0.15, 0.9, 0.1, 8.0)
    ex, ey = pose[0] + r * np.cos(pose[2] + ANG), pose[1] + r * np.sin(pose[2] + ANG)
    rows, cols = grid.to_cell(ex, ey)
    assert ll == pytest.approx(float(llf[rows, cols].mean()), rel=1e-6)
    for off in ([0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, math.radians(20)]):
        assert fit.score(pose + off, ANG, r)[0] < 0.6
    short = r.copy()
    short[:30] -= 1.0
    assert fit.score(pose, ANG, short)[0] == pytest.approx(60 / 90, abs=0.02)


def test_fit_counts_mounting_unknown_space_and_missing_returns(grid):
    """A laser 0.3 m ahead and 0.1 m left: scored with its mounting the fit is 1, without it
    not; beams without a return (inf, NaN) are left out of the share; with half the map
    unknown an end point is explained exactly when its cell lies within 0.2 m of an
    occupied cell (brute force over the cells), an unknown cell inside a wall included;
    off the map nothing is explained; a scan with no end point scores NaN."""
    pose = np.array([2.0, 2.0, -0.7])
    mount = (0.3, 0.1)
    r = _scan(pose, mount)
    assert MapFit(grid, 0.2, 8.0, mount).score(pose, ANG, r)[0] == 1.0
    assert MapFit(grid, 0.2, 8.0).score(pose, ANG, r)[0] < 0.9
    r2 = r.copy()
    r2[:45] = np.inf
    r2[45:50] = np.nan
    assert MapFit(grid, 0.2, 8.0, mount).score(pose, ANG, r2)[0] == 1.0
    cells = grid.cells.copy()
    cells[:, : grid.shape[1] // 2] = UNKNOWN        # the left half of the map unknown
    half = OccupancyGrid(cells, grid.resolution, grid.origin)
    ox = pose[0] + math.cos(pose[2]) * mount[0] - math.sin(pose[2]) * mount[1]
    oy = pose[1] + math.sin(pose[2]) * mount[0] + math.cos(pose[2]) * mount[1]
    ok = np.isfinite(r)
    ex = ox + r[ok] * np.cos(pose[2] + ANG[ok])
    ey = oy + r[ok] * np.sin(pose[2] + ANG[ok])
    share = MapFit(half, 0.2, 8.0, mount).score(pose, ANG, r)[0]
    # brute force: an end point's cell centre within 0.2 m of an occupied cell's centre
    xs, ys = half.centres()
    rows, cols = np.nonzero(half.occupied)
    occ = np.column_stack([xs[cols], ys[rows]])
    er, ec = half.to_cell(ex, ey)
    cen = np.column_stack([xs[ec], ys[er]])
    # (a cell exactly 4 cells away, 0.2 m, is explained: 1e-9 of rounding allowed)
    near = np.array([np.min(np.hypot(*(occ - c).T)) <= 0.2 + 1e-9 for c in cen])
    assert share < 1.0 and share == pytest.approx(float(near.mean()), abs=1e-12)
    # the inside of a thick wall is unknown on a map_server map: 5 cm into it is a hit
    wall = np.array([[3.0, -0.05]])             # 5 cm below the south wall (y = 0)
    inner = grid.cells.copy()
    wr, wc = grid.to_cell(wall[:, 0], wall[:, 1])
    inner[wr, wc] = UNKNOWN
    g2 = OccupancyGrid(inner, grid.resolution, grid.origin)
    assert MapFit(g2, 0.2, 8.0).score_points(np.array([3.0, 1.0, 0.0]), np.array([0.0]),
                                             np.array([-1.05]))[0] == 1.0
    far = np.full(90, 50.0)                                  # every end point off the map
    assert MapFit(grid, 0.2, 8.0).score(pose, ANG, far)[0] == 0.0
    assert all(math.isnan(v) for v in MapFit(grid, 0.2, 8.0).score(pose, ANG,
                                                                    np.full(90, np.inf)))


def test_tolerance_is_the_distance_to_the_nearest_wall(grid):
    """End points placed 0.1 m and 0.3 m from the room's south wall (y = 0, far from the
    rest): explained with a 0.2 m tolerance at 0.1 m only; with 0.35 m at both."""
    pose = np.array([3.0, 1.0, 0.0])
    ex = np.array([0.0, 0.5])
    for d, want in ((0.1, 1.0), (0.3, 0.0)):
        ey = np.full(2, -(1.0 - d))
        assert MapFit(grid, 0.2, 8.0).score_points(pose, ex, ey)[0] == want
        assert MapFit(grid, 0.35, 8.0).score_points(pose, ex, ey)[0] == 1.0


def test_shares_of_many_poses_are_each_poses_own_fit(grid):
    """MapFit.shares over a batch (poses inside, beside and off the map) is, pose by pose,
    the share score_points gives for that pose alone."""
    pose = np.array([3.0, 1.8, 0.4])
    r = _scan(pose)
    fit = MapFit(grid, 0.2, 8.0)
    ex, ey = fit.end_points(ANG, r)
    rng = np.random.default_rng(2)
    poses = np.column_stack([rng.uniform(-3, 9, 200), rng.uniform(-3, 7, 200),
                             rng.uniform(-np.pi, np.pi, 200)])
    poses[0] = pose
    got = fit.shares(poses, ex, ey)
    assert got[0] == 1.0
    assert got.tolist() == [fit.score_points(q, ex, ey)[0] for q in poses]


#: a 6 × 4 m room with two boxes, each the other's image under a half turn about (3, 2)
_SYM = np.array([[0, 0, 6, 0], [6, 0, 6, 4], [6, 4, 0, 4], [0, 4, 0, 0],
                 [1.0, 1.0, 1.6, 1.0], [1.6, 1.0, 1.6, 1.5], [1.6, 1.5, 1.0, 1.5],
                 [1.0, 1.5, 1.0, 1.0],
                 [5.0, 3.0, 4.4, 3.0], [4.4, 3.0, 4.4, 2.5], [4.4, 2.5, 5.0, 2.5],
                 [5.0, 2.5, 5.0, 3.0]], float)


def _history(segments, S=20):
    """A short drive's odometry poses and their ray-cast end points in base_link."""
    truth, _, _, _ = _drive((2.2, 0.6, 0.3), S, step=(0.08, 0.0, 0.04))
    world = World(segments)
    out = []
    for p in truth:
        r, _ = raycast(world, p[None, :2], (p[2] + ANG)[None, :], 8.0)
        out.append((p, r[0] * np.cos(ANG), r[0] * np.sin(ANG)))
    return truth, out


@pytest.mark.parametrize("symmetric", [True, False])
def test_a_mode_with_a_mirror_image_has_a_rival(symmetric):
    """In a room symmetric under a half turn, the true pose's image explains the last
    scans as well as the truth does: neither the truth nor its image is unique, and the
    rival found explains them within rival_margin. In the L-shaped room (no pose looks like
    another) the truth is unique. With rival_candidates 0 there is no check."""
    segs = _SYM if symmetric else _ROOM
    grid = rasterise_segments(segs, 0.05, margin=0.5)
    truth, hist = _history(segs)
    cfg = ConvergenceConfig()
    fit = MapFit(grid, cfg.fit_tolerance, 8.0)
    image = np.array([6.0 - truth[-1][0], 4.0 - truth[-1][1], truth[-1][2] + np.pi])
    for est in (truth[-1], image) if symmetric else (truth[-1],):
        rc = RivalCheck(fit, cfg, seed=3)
        for odo, ex, ey in hist:
            rc.push(odo, ex, ey)
        assert rc.unique(est) is not symmetric
        assert rc.last_rival is not None
        if symmetric:
            assert rc.last_rival >= 1.0 - cfg.rival_margin
        else:
            assert rc.last_rival < 0.9
    rc = RivalCheck(fit, ConvergenceConfig(rival_candidates=0))
    for odo, ex, ey in hist:
        rc.push(odo, ex, ey)
    assert rc.unique(truth[-1]) and rc.last_rival is None


def _feed(mon, fits, conc=True):
    return [mon.update(f, conc) for f in fits]


def test_recovery_needs_a_sustained_drop_below_the_converged_fit():
    """Converged at 0.95: a fall to 0.65 (0.3 below) starts a recovery, but not before
    recovery_updates (10) updates of it, and one good update among the bad ones does not
    restart the count; a fit wavering between 0.6 and 0.8 (a wrong pose that half fits)
    is a drop too; a short dip (5 updates) and a fall of 0.15 (within recovery_drop 0.2)
    never start one; NaN fits are skipped; meanwhile `dropped` says the filter is not to
    count as converged."""
    cfg = ConvergenceConfig()
    mon = FitMonitor(cfg)
    assert not any(_feed(mon, [0.95] * 20))
    base = mon.baseline
    assert base == pytest.approx(0.95)
    assert not mon.dropped
    first = next(i for i in range(30) if mon.update(0.65, True))
    assert cfg.recovery_updates <= first < 2 * cfg.recovery_updates
    assert mon.baseline is None and not mon.dropped            # starts afresh
    mon = FitMonitor(cfg)
    _feed(mon, [0.95] * 20)
    out = _feed(mon, [0.65] * 12 + [0.95] + [0.65] * 6)
    assert True in out and out.index(True) < first + 2         # the good one did not reset
    mon = FitMonitor(cfg)
    _feed(mon, [0.95] * 20)
    assert True in _feed(mon, [0.6, 0.8] * 15)                 # wavering about 0.75
    mon = FitMonitor(cfg)
    _feed(mon, [0.95] * 20)
    assert not any(_feed(mon, [0.3] * 5 + [0.95] * 30))        # a short occlusion
    assert not any(_feed(mon, [float("nan")] * 5))
    mon = FitMonitor(cfg)
    _feed(mon, [0.95] * 20)
    out = _feed(mon, [0.65] * 8)
    assert mon.dropped and not any(out)
    assert mon.baseline == pytest.approx(base)                 # not pulled down by a drop
    assert not any(_feed(mon, [float("nan")] * 5))
    twin = FitMonitor(cfg)
    _feed(twin, [0.95] * 20 + [0.65] * 8)
    out = _feed(mon, [0.65] * 10)
    assert True in out and out == _feed(twin, [0.65] * 10)     # NaN left the run unbroken
    mon = FitMonitor(cfg)
    _feed(mon, [0.95] * 20)
    assert not any(_feed(mon, [0.8] * 100))                    # 0.15 below: no evidence


def test_the_baseline_rises_quickly_and_falls_slowly():
    """What the converged filter saw rises at baseline_rate and falls ten times slower: a
    fit that half holds after a kidnapping does not drag it down to its own level."""
    cfg = ConvergenceConfig()
    mon = FitMonitor(cfg)
    _feed(mon, [0.7] + [1.0] * 20)
    up = mon.baseline
    assert up == pytest.approx(1.0 - 0.3 * (1 - cfg.baseline_rate) ** 20, rel=1e-9)
    _feed(mon, [0.8] * 20)
    assert mon.baseline == pytest.approx(0.8 + (up - 0.8) * (1 - cfg.baseline_rate / 10) ** 20,
                                         rel=1e-9)


def test_recovery_when_committed_where_the_map_does_not_fit():
    """Never converged, but concentrated on a pose the map explains at 0.4 (< converged_fit):
    recovery after recovery_updates in a row; spread out (not concentrated) it waits; off
    and augmented never start one here."""
    cfg = ConvergenceConfig(recovery_updates=5)
    assert _feed(FitMonitor(cfg), [0.4] * 5) == [False] * 4 + [True]
    assert not any(_feed(FitMonitor(cfg), [0.4] * 50, conc=False))
    for mode in ("off", "augmented"):
        mon = FitMonitor(ConvergenceConfig(recovery=mode, recovery_updates=5))
        assert not any(_feed(mon, [0.95] * 10 + [0.1] * 20))


def test_fit_metrics():
    fit = np.array([np.nan, 0.9, 0.2, 0.8, 0.7, np.nan])
    conv = np.array([False, True, False, True, True, True])
    upd = np.array([True, True, True, True, False, True])
    m = fit_metrics(fit, conv, upd)
    assert m == pytest.approx({"map_fit_median": 0.8, "map_fit_converged_median": 0.85,
                               "map_fit_low_share": 1 / 3}, rel=1e-12)
    assert fit_metrics(np.full(3, np.nan), conv[:3], upd[:3])["map_fit_median"] is None


def _drive(start, S, step=(0.1, 0.0, 0.03)):
    """S poses from ``start`` by a constant body-frame step, their odometry and scans."""
    poses = [np.asarray(start, float)]
    for _ in range(S - 1):
        x, y, t = poses[-1]
        poses.append(np.array([x + step[0] * math.cos(t), y + step[0] * math.sin(t),
                               t + step[2]]))
    truth = np.array(poses)
    deltas = np.zeros((S, 3))
    deltas[1:] = step
    r = np.array([_scan(p) for p in truth])
    return truth, deltas, np.tile(ANG, (S, 1)), r


def test_mcl_recovers_on_evidence_not_on_a_passing_occlusion(grid):
    """Tracking from the true pose: half the beams cut short for 5 updates (a passing
    crowd) start no recovery; scans from 2 m away for 15 updates (a kidnapping) start one,
    and the filter ends within 15 cm of the new truth, converged."""
    truth, deltas, ang, r = _drive((1.0, 2.5, 0.0), 40, step=(0.05, 0.0, 0.02))
    cfg = MclConfig(particles_min=300, particles_max=20000, particles_unconverged=3000,
                    update_min_d=0.0, update_min_a=0.0)
    init = (truth[0], np.array([0.05, 0.05, 0.02]))
    occl = r.copy()
    occl[10:15, ::2] = 0.4
    res = run_mcl(deltas, ang, occl, 8.0, grid, cfg, np.random.default_rng(1), init)
    assert res.recoveries == [] and res.converged[-1]
    assert np.all(res.fit[10:15] < 0.7) and np.nanmin(res.fit[20:]) > 0.9
    far, fd, _, fr = _drive((4.5, 1.2, 2.0), 25, step=(0.05, 0.0, 0.02))
    kid = r.copy()
    kid[15:] = fr
    truth2 = truth.copy()
    truth2[15:] = far
    res = run_mcl(deltas, ang, kid, 8.0, grid, cfg, np.random.default_rng(1), init)
    assert len(res.recoveries) == 1 and 15 <= res.recoveries[0] < 15 + 12
    assert res.converged[-1]
    assert np.hypot(*(res.poses[-1, :2] - truth2[-1, :2])) < 0.15


def test_grid_recovers_on_evidence_and_mass_decides_convergence():
    """Grid Markov: the same kidnapping starts one recovery and ends at the new truth; a
    belief that spreads over two poses (mode mass below converged_mass) is not converged
    however small each mode is."""
    g = rasterise_segments(_ROOM, 0.15, margin=0.5)
    truth, deltas, ang, r = _drive((1.0, 2.5, 0.0), 40, step=(0.05, 0.0, 0.02))
    far, _, _, fr = _drive((4.5, 1.2, 2.0), 25, step=(0.05, 0.0, 0.02))
    r[15:] = fr
    ex, ey = r * np.cos(ang), r * np.sin(ang)
    ex[~np.isfinite(r)] = np.nan
    ey[~np.isfinite(r)] = np.nan
    cfg = GridMarkovConfig(angular_resolution=3.0, update_min_d=0.0, update_min_a=0.0)
    res = run_grid(deltas, ex, ey, 8.0, g, cfg,
                   initial=(truth[0], np.array([0.1, 0.1, 0.05])))
    assert len(res.recoveries) == 1 and 15 <= res.recoveries[0] < 15 + 12
    assert res.converged[:15].all() and res.converged[-1]
    assert np.hypot(*(res.poses[-1, :2] - far[-1, :2])) < 0.2
    assert np.all(res.mode_mass[res.converged] >= 0.9)


def test_assess_names_the_first_rule_a_run_breaks():
    """localized: converged, lost (not converged) for at most localized_lost of the scans
    from the first convergence, the map explaining at least localized_fit there; the reason
    names the rule broken, with its figure."""
    from loctool.pipeline.mapfit import assess

    cc = ConvergenceConfig(localized_fit=0.7, localized_lost=0.1)
    lost = np.zeros(100, bool)
    v = assess(None, lost, 0.9, cc)
    assert not v.localized and v.reason.startswith("never converged")
    # lost before the first convergence does not count; after it, 11 of 80 scans do
    lost[:20] = True
    assert assess(20, lost, 0.9, cc).localized
    lost[50:61] = True
    v = assess(20, lost, 0.9, cc, recoveries=2)
    assert not v.localized and "lost for 14% of the scans after converging, 2 recoveries" \
        in v.reason
    lost[58:61] = False                                   # 8 of 80: within 10 %
    assert assess(20, lost, 0.9, cc).localized
    v = assess(20, lost, 0.69, cc)
    assert not v.localized and "only 69% of the beams explained by the map" in v.reason
    assert not assess(20, lost, None, cc).localized
    v = assess(0, np.zeros(5, bool), 0.7, cc, "of the observed lines matched")
    assert v.localized and v.reason.endswith(", 70% of the observed lines matched")
    assert v.metrics() == {"localized": True, "localized_reason": v.reason}
    assert v.warnings("ekf") == []
    assert assess(None, lost, 0.9, cc).warnings("mcl")[0].startswith("mcl did not localize: ")


def test_a_recovery_needs_a_pose_that_explains_the_scans_better():
    """RivalCheck.better, asked when the fit has fallen: in the L-shaped room, at the true
    pose of a drive whose last scans half the map explains (a crowd: half the beams cut
    short), no other pose explains those scans better: no recovery. At a pose 1.5 m off
    (kidnapped: the odometry never saw the move) the true pose does."""
    grid = rasterise_segments(_ROOM, 0.05, margin=0.5)
    truth, hist = _history(_ROOM)
    cfg = ConvergenceConfig()
    fit = MapFit(grid, cfg.fit_tolerance, 8.0)
    crowd = []
    for i, (odo, ex, ey) in enumerate(hist):
        if i >= len(hist) - cfg.recovery_updates:       # every other beam ends 0.5 m out
            s = np.ones(ex.size)
            s[::2] = 0.5 / np.maximum(np.hypot(ex[::2], ey[::2]), 0.5)
            ex, ey = ex * s, ey * s
        crowd.append((odo, ex, ey))
    rc = RivalCheck(fit, cfg, seed=3)
    for odo, ex, ey in crowd:
        rc.push(odo, ex, ey)
    assert fit.score_points(truth[-1], *crowd[-1][1:])[0] < 0.7
    assert rc.better(truth[-1]) is False
    wrong = truth[-1] + np.array([1.5, 0.8, 0.0])
    rc = RivalCheck(fit, cfg, seed=3)
    for odo, ex, ey in hist:
        rc.push(odo, ex, ey)
    assert rc.better(wrong) is True


def _unknown_beyond(grid, x):
    """The grid with every cell right of ``x`` unknown: a part the map never saw."""
    cells = grid.cells.copy()
    xs, _ = grid.centres()
    cells[:, xs > x] = UNKNOWN
    return OccupancyGrid(cells, grid.resolution, grid.origin)


def test_rays_that_pass_through_a_wall_are_found(grid):
    """MapFit.passes against the simulator's ray casting: the true ranges pass through no
    wall; ranges 1 m longer pass through the wall each beam hit (every beam in the closed
    room)."""
    pose = np.array([3.0, 1.8, 0.4])
    r = _scan(pose)
    fit = MapFit(grid, 0.2, 8.0)
    ex, ey = r * np.cos(ANG), r * np.sin(ANG)
    assert not fit.passes(pose, ex, ey).any()
    assert fit.passes(pose, (r + 1.0) * np.cos(ANG), (r + 1.0) * np.sin(ANG)).all()


def test_known_fit_holds_where_the_map_never_saw(grid):
    """The right part of the room unknown (x > 3.8): at the true pose in that part the
    share explained falls to the beams that reach the known part, but the map contradicts
    none of them (known_fit 1); 0.5 m off, it contradicts most; with every end point in
    unknown space it has no say (NaN)."""
    part = _unknown_beyond(grid, 3.8)
    fit = MapFit(part, 0.2, 8.0)
    pose = np.array([4.6, 1.2, 0.0])
    r = _scan(pose)
    ex, ey = r * np.cos(ANG), r * np.sin(ANG)
    assert fit.score_points(pose, ex, ey)[0] < 0.6
    assert fit.known_fit(pose, ex, ey) == 1.0
    assert fit.known_fit(pose + [-0.5, 0.3, 0.0], ex, ey) < 0.5
    right = np.cos(ANG) > 0.9                       # the beams towards the east wall
    assert math.isnan(fit.known_fit(pose, ex[right], ey[right]))


def test_mcl_enters_a_part_the_map_never_saw_without_recovering(grid):
    """Tracking from the true pose along the room into its unknown right part: the share
    explained falls below what the converged filter saw by more than recovery_drop for
    more than recovery_updates updates, yet no recovery starts (the map contradicts none
    of the beams), and the filter ends within 0.3 m of the truth."""
    part = _unknown_beyond(grid, 3.8)
    truth, deltas, ang, r = _drive((2.0, 1.2, 0.0), 60, step=(0.05, 0.0, 0.0))
    cfg = MclConfig(particles_min=300, particles_max=20000, particles_unconverged=3000,
                    update_min_d=0.0, update_min_a=0.0)
    res = run_mcl(deltas, ang, r, 8.0, part, cfg, np.random.default_rng(2),
                  (truth[0], np.array([0.05, 0.05, 0.02])))
    cc = ConvergenceConfig()
    assert np.sum(res.fit < np.nanmax(res.fit[:10]) - cc.recovery_drop) > cc.recovery_updates
    assert res.recoveries == []
    assert np.hypot(*(res.poses[-1, :2] - truth[-1, :2])) < 0.3


def test_lost_counts_only_stretches_of_recovery_updates():
    """filters.sustained: unconverged stretches spanning fewer than the given number of
    updates (a mode dipping below converged_mass in a turn) are not lost; a stretch of
    that many updates is, scans between the updates included."""
    from loctool.pipeline.filters import sustained
    lost = np.zeros(40, bool)
    lost[3:5] = True                   # 2 scans, 1 update
    lost[10:30] = True                 # 20 scans, 10 updates
    updated = np.zeros(40, bool)
    updated[::2] = True
    got = sustained(lost, updated, 10)
    assert not got[:10].any() and got[10:30].all() and not got[30:].any()
    assert not sustained(lost, updated, 11).any()
    assert sustained(lost, updated, 1).tolist() == lost.tolist()


def _checked(grid, hist, cfg=None):
    cfg = cfg or ConvergenceConfig()
    rc = RivalCheck(MapFit(grid, cfg.fit_tolerance, 8.0), cfg, seed=3)
    for odo, ex, ey in hist:
        rc.push(odo, ex, ey)
    return rc


def test_a_rival_must_beat_the_poses_near_the_estimate_and_fit_as_well_as_tracking_did():
    """RivalCheck.better on the L room's drive: an estimate 0.5 m and 0.05 rad off the
    truth (within the 0.8 m, 0.1 rad the near poses cover) has no better rival (the truth
    is one of its near poses); 1.5 m off it has, unless the rival must explain more than it
    can (need above the truth's fit, 1)."""
    grid = rasterise_segments(_ROOM, 0.05, margin=0.5)
    truth, hist = _history(_ROOM)
    assert _checked(grid, hist).better(truth[-1] + np.array([0.5, -0.3, 0.05])) is False
    wrong = truth[-1] + np.array([1.5, 0.8, 0.0])
    assert _checked(grid, hist).better(wrong, need=0.9) is True
    assert _checked(grid, hist).better(wrong, need=1.01) is False


def test_the_monitor_keeps_the_tracked_fit_through_a_trigger_before_reconverging():
    """FitMonitor.tracked: the baseline at a recovery's start; a second trigger before the
    filter converged again (the baseline then unset) keeps the first one's."""
    cfg = ConvergenceConfig()
    mon = FitMonitor(cfg)
    for _ in range(30):
        mon.update(0.95, True)
    base = mon.baseline
    assert mon.tracked is None
    fired = [mon.update(0.3, True) for _ in range(40)]
    assert sum(fired) >= 2 and mon.tracked == base and mon.baseline is None


def test_passes_and_known_fit_at_their_thresholds(grid):
    """A beam 0.1 m beyond its wall (tolerance 0.2) has not passed through it, one 0.35 m
    beyond has; known_fit has a say when a tenth of the beams are explained or contradicted
    (4 of 40), not of 41."""
    pose = np.array([3.0, 1.8, 0.4])
    r = _scan(pose)
    fit = MapFit(grid, 0.2, 8.0)
    for d, want in ((0.1, False), (0.35, True)):
        assert (fit.passes(pose, (r + d) * np.cos(ANG), (r + d) * np.sin(ANG)) == want).all()
    part = _unknown_beyond(grid, 3.8)
    pf = MapFit(part, 0.2, 8.0)
    at = np.array([4.6, 1.2, 0.0])
    r2 = _scan(at)
    ex, ey = r2 * np.cos(ANG), r2 * np.sin(ANG)
    row, col = part.to_cell(at[0] + ex, at[1] + ey)
    known = part.cells[row, col] != UNKNOWN
    say = np.flatnonzero(pf.explained[row, col] & known)
    dark = np.flatnonzero(~known & ~pf.explained[row, col])
    for n, finite in ((40, True), (41, False)):
        pick = np.concatenate([say[:4], dark[:n - 4]])
        assert pick.size == n
        assert math.isfinite(pf.known_fit(at, ex[pick], ey[pick])) is finite


def test_verdicts_word_for_word_and_at_their_boundaries():
    """assess, concentrated and fit_metrics at the edges of their rules: the exact reasons
    (one recovery, several, none), localized False (not merely falsy), the share of a log
    lost when it ends at the first convergence, a mode mass exactly converged_mass and a
    spread exactly at its bound, a fit exactly 0.5 (not low), no converged update."""
    from loctool.pipeline.mapfit import assess, concentrated

    cc = ConvergenceConfig(localized_fit=0.7, localized_lost=0.1)
    never = assess(None, np.zeros(3, bool), 0.9, cc)
    assert never.localized is False and never.reason == (
        "never converged: the map never explained the scans from one pose (wrong map, wrong "
        "laser mounting, or a start the map does not show)")
    lost = np.zeros(10, bool)
    lost[5:] = True
    for rec, words in ((0, ""), (1, ", 1 recovery"), (3, ", 3 recoveries")):
        v = assess(0, lost, 0.9, cc, recoveries=rec)
        assert v.localized is False and v.reason == (
            f"lost for 50% of the scans after converging{words} (localized_lost 10%): the map "
            "or the robot profile does not match the log")
    assert assess(0, lost, 0.9, cc).reason == assess(0, lost, 0.9, cc, recoveries=0).reason
    ok = assess(10, lost, 0.9, cc)                 # converged at the last scan: 0 % lost
    assert ok.localized is True and ok.reason == (
        "converged, lost for 0% of the scans after, 90% of the beams explained by the map")
    poor = assess(0, np.zeros(4, bool), float("nan"), cc)
    assert poor.localized is False and poor.reason == (
        "no map fit at the estimate (median; localized_fit 70%): wrong map, or the estimate "
        "is off")
    assert assess(0, np.zeros(4, bool), 0.5, cc).localized is False
    good = ConvergenceConfig()
    sp = np.array([0.1, 0.1])
    assert concentrated(good.converged_mass, sp, good, 0.3, 0.15)
    assert not concentrated(np.nextafter(good.converged_mass, 0), sp, good, 0.3, 0.15)
    assert not concentrated(1.0, np.array([0.3, 0.1]), good, 0.3, 0.15)
    assert not concentrated(1.0, np.array([0.1, 0.15]), good, 0.3, 0.15)
    assert not concentrated(1.0, np.array([0.1, 0.2]), good, 0.3, 0.15)
    assert not concentrated(1.0, np.array([0.35, 0.1]), good, 0.3, 0.15)
    assert concentrated(1.0, np.array([0.29, 0.14]), good, 0.3, 0.15)
    assert not concentrated(0.5, sp, good, 0.3, 0.15)
    m = fit_metrics(np.array([0.5, 0.5, 0.4]), np.zeros(3, bool), np.ones(3, bool))
    assert m["map_fit_converged_median"] is None
    assert m["map_fit_low_share"] == pytest.approx(1 / 3)
    assert fit_metrics(np.full(2, np.nan), np.ones(2, bool), np.ones(2, bool)) == {
        "map_fit_median": None, "map_fit_converged_median": None, "map_fit_low_share": None}


def test_map_fit_of_partly_finite_end_points_and_of_a_mounted_laser(grid):
    """An end point with one coordinate NaN is no end point (score_points, known_fit,
    RivalCheck.push leave it out); end_points drops beams without a return; passes casts
    from the laser's mounting, so that the true ranges of a laser 0.3 m ahead and 0.2 m
    left pass through no wall, while cast from base_link they would; known_fit of no end
    point is NaN; passes of none is empty."""
    pose = np.array([3.2, 1.0, 0.2])
    mount = (0.3, 0.2)
    r = _scan(pose, mount)
    fit = MapFit(grid, 0.2, 8.0, mount)
    ex, ey = fit.end_points(ANG, r)
    assert ex.size == np.isfinite(r).sum()
    r2 = r.copy()
    r2[::3] = np.inf
    assert fit.end_points(ANG, r2)[0].size == np.isfinite(r2).sum()
    assert not fit.passes(pose, ex, ey).any()
    assert MapFit(grid, 0.2, 8.0).passes(pose, ex, ey).any()
    assert fit.passes(pose, ex - 0.6, ey - 0.4).any()
    bad = ey.copy()
    bad[:45] = np.nan                              # half the end points lose their y
    assert fit.score_points(pose, ex, bad)[0] == 1.0
    assert fit.known_fit(pose, ex, bad) == 1.0
    assert math.isnan(fit.known_fit(pose, ex[:0], ey[:0]))
    assert fit.passes(pose, ex[:0], ey[:0]).shape == (0,)
    rc = RivalCheck(fit, ConvergenceConfig(), seed=1)
    rc.push(np.zeros(3), ex, bad)
    assert rc.hist[-1][1].size == 45 and np.isfinite(rc.hist[-1][2]).all()
    assert rc.updates == 1
    rc.push(np.array([0.1, 0.0, 0.0]), ex, ey)
    assert rc.updates == 2 and rc.rivals.shape == (0, 3)


def test_the_monitor_starts_recoveries_after_exactly_recovery_updates():
    """FitMonitor's timing: a fit of 0.95 that falls to 0 has its running mean (rate
    2 / (recovery_updates + 1)) below the baseline less recovery_drop from the second low
    update on, and starts a recovery at the eleventh; then, still concentrated on a pose
    the map does not explain, another after ten more; not concentrated, none. A constant fit
    of exactly converged_fit is learned as the baseline and is no misfit."""
    cfg = ConvergenceConfig()
    mon = FitMonitor(cfg)
    for _ in range(30):
        assert mon.update(0.95, True) is False
    assert mon.baseline == pytest.approx(0.95)
    fired = [mon.update(0.0, True) for _ in range(25)]
    assert [i for i, f in enumerate(fired) if f] == [10, 20]
    mon = FitMonitor(cfg)                 # a fall to 0.72: the mean is below 0.75 from the
    for _ in range(30):                   # eleventh update on, the recovery at the 20th
        mon.update(0.95, True)
    assert [i for i in range(30) if mon.update(0.72, True)] == [19]
    mon = FitMonitor(cfg)
    for _ in range(30):
        mon.update(0.95, False)
    assert mon.baseline is None
    assert not any(mon.update(0.0, False) for _ in range(40))
    mon = FitMonitor(cfg)
    assert not any(mon.update(cfg.converged_fit, True) for _ in range(40))
    assert mon.baseline == cfg.converged_fit and mon.unfit == 0 and mon.low == 0
    mon = FitMonitor(cfg)
    mon.update(0.9, True)
    mon.update(0.9 - cfg.recovery_drop, True)      # at the edge: still what it sees
    assert mon.baseline < 0.9


def test_a_unique_mode_is_not_checked_again_until_it_jumps():
    """RivalCheck.unique: once the mode is found unique, the same mode carried on (a few cm,
    a few degrees) is not checked again (no candidates drawn); a mode 0.6 rad off, or 1.2 m
    away, is. A mode found ambiguous is not checked again for rival_scans / 2 updates."""
    grid = rasterise_segments(_ROOM, 0.05, margin=0.5)
    truth, hist = _history(_ROOM)
    rc = _checked(grid, hist)
    def draws():                 # a check draws its candidates from the check's rng
        return rc.rng.bit_generator.state["state"]["state"]

    assert rc.unique(truth[-1]) is True
    seen = draws()
    assert rc.unique(truth[-1] + np.array([0.05, -0.03, 0.02])) is True
    assert draws() == seen
    rc.unique(truth[-1] + np.array([0.1, 0.0, 0.6]))
    assert draws() != seen
    for jump in ([0.0, 1.2, 0.0], [1.2, 0.0, 0.0]):
        rc = _checked(grid, hist)
        assert rc.unique(truth[-1]) is True
        seen = draws()
        rc.unique(truth[-1] + np.array(jump))
        assert draws() != seen
    sym = rasterise_segments(_SYM, 0.05, margin=0.5)
    t2, h2 = _history(_SYM)
    rc = _checked(sym, h2)
    assert rc.unique(t2[-1]) is False
    first = rc.ambiguous_at
    assert first == rc.updates
    for _ in range(rc.cfg.rival_scans // 2 - 1):
        rc.push(*h2[-1])
        assert rc.unique(t2[-1]) is False and rc.ambiguous_at == first
    rc.push(*h2[-1])
    assert rc.unique(t2[-1]) is False and rc.ambiguous_at == first + rc.cfg.rival_scans // 2



def test_map_fit_at_the_grid_edges_and_with_its_own_field():
    """The grid's first row and column are on the map (an end point there is explained by
    the occupied cell it lands on); the mean log-likelihood is the given field's (a field
    of zeros scores 0) and, by default, that of sigma_hit 0.15 m (end points 0.1 m off the
    walls tell the σ apart); shares of no end points are zeros, one per pose; a fresh
    monitor has tracked nothing."""
    cells = np.zeros((4, 5), np.int8)
    cells[0, :] = 100
    cells[:, 0] = 100
    g = OccupancyGrid(cells, 0.5, (0.0, 0.0, 0.0))
    fit = MapFit(g, 0.2, 8.0)
    at = np.array([1.3, 1.3, 0.0])
    assert fit.score_points(at, np.array([-1.05]), np.array([0.2]))[0] == 1.0    # column 0
    assert fit.score_points(at, np.array([0.7]), np.array([-1.05]))[0] == 1.0    # row 0
    pose = np.array([3.0, 1.8, 0.4])
    r = _scan(pose) - 0.1
    room = rasterise_segments(_ROOM, 0.05, margin=0.5)
    ll = MapFit(room, 0.2, 8.0).score(pose, ANG, r)[1]
    want = MapFit(room, 0.2, 8.0, llf=log_likelihood_field(room, 0.15, 0.9, 0.1, 8.0))
    assert ll == pytest.approx(want.score(pose, ANG, r)[1], rel=1e-9)
    wide = MapFit(room, 0.2, 8.0, sigma_hit=0.3).score(pose, ANG, r)[1]
    assert abs(wide - ll) > 0.1
    zero = MapFit(room, 0.2, 8.0, llf=np.zeros(room.shape, np.float32))
    assert zero.score(pose, ANG, r)[1] == 0.0
    assert MapFit(room, 0.2, 8.0).shares(np.zeros((3, 3)), np.zeros(0), np.zeros(0)).tolist() \
        == [0.0, 0.0, 0.0]
    assert FitMonitor(ConvergenceConfig()).tracked is None


def test_history_fit_is_over_the_last_updates_asked():
    """RivalCheck's history fit at the true pose, 15 updates held, those 5 to 10 back
    scans from 1.5 m away: over the last 5 the map explains every beam; over the last 10,
    half of which are the wrong scans, less than over all 15, of which a third are, and
    both less than 1."""
    grid = rasterise_segments(_ROOM, 0.05, margin=0.5)
    truth, hist = _history(_ROOM, S=15)
    world = World(_ROOM)
    for i in range(5, 10):
        p = truth[i] + np.array([1.5, 0.8, 0.0])
        r, _ = raycast(world, p[None, :2], (p[2] + ANG)[None, :], 8.0)
        hist[i] = (hist[i][0], r[0] * np.cos(ANG), r[0] * np.sin(ANG))
    rc = _checked(grid, hist)
    at = truth[-1][None]
    last5, last10, all15 = (rc._history_fit(at, n)[0] for n in (5, 10, 15))
    assert last5 == 1.0
    assert last10 < all15 < 1.0

def test_without_scans_held_a_recovery_is_not_held_back():
    """RivalCheck.better before any update was pushed (nothing to judge a rival by), or
    with rival_candidates 0 (no search): True, the recovery goes ahead; unique likewise."""
    grid = rasterise_segments(_ROOM, 0.05, margin=0.5)
    rc = RivalCheck(MapFit(grid, 0.2, 8.0), ConvergenceConfig(), seed=1)
    assert rc.better(np.array([2.0, 2.0, 0.0])) is True
    assert rc.unique(np.array([2.0, 2.0, 0.0])) is True
    _, hist = _history(_ROOM)
    off = _checked(grid, hist, ConvergenceConfig(rival_candidates=0))
    assert off.better(np.array([2.0, 2.0, 0.0])) is True


def test_a_checked_mode_is_carried_by_the_odometry_between_updates():
    """After a unique check, pushing the next update carries the checked mode (and the
    rivals) by the odometry step: the mode carried likewise is not checked again, nor the
    time after; after a jump found ambiguous, asking again is no error. passes of no end
    point is an empty boolean array."""
    grid = rasterise_segments(_ROOM, 0.05, margin=0.5)
    truth, hist = _history(_ROOM, S=21)
    rc = _checked(grid, hist[:20])

    def draws():
        return rc.rng.bit_generator.state["state"]["state"]

    assert rc.unique(truth[19]) is True
    before = rc.rivals.copy()
    seen = draws()
    rc.push(*hist[20])
    from loctool.pipeline.geometry import compose2
    from loctool.pipeline.posegraph import se2_between
    step = se2_between(hist[19][0], hist[20][0])
    assert np.allclose(rc.rivals, compose2(before, step))
    assert rc.unique(truth[20]) is True and draws() == seen
    assert rc.unique(truth[20] + np.array([0.02, 0.0, 0.01])) is True and draws() == seen
    rc.unique(truth[20] + np.array([0.1, 0.0, 0.6]))
    rc.unique(truth[20] + np.array([0.1, 0.0, 0.6]))
    e = MapFit(grid, 0.2, 8.0).passes(truth[0], np.zeros(0), np.zeros(0))
    assert e.dtype == bool and e.shape == (0,)
