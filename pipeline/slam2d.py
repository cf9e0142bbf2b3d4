"""Offline 2D laser SLAM: keyframes, point-to-line ICP against a local submap (seeded by
odometry), loop closures verified by overlap and consistency, the SE(2) pose graph of
`pipeline.posegraph` with a robust kernel, and a log-odds occupancy grid.

Offline means several passes: the front end chains the keyframes by scan matching; then,
repeatedly, loop candidates near each keyframe (within the search radius around its
current estimate) are matched from several starts, verified, and the graph re-optimised
with the accepted closures, so later rounds search around better estimates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from .filters import accumulate_updates
from .geometry import chain2, compose2
from .gridmap import FREE, OCCUPIED, UNKNOWN, OccupancyGrid, check_grid_size
from .metrics import rmse
from .posegraph import (
    OptimizeConfig,
    PoseGraph,
    optimize,
    relative_covariances,
    se2_between,
    se2_compose,
)
from .progress import Progress, no_progress
from .schema import check_items, check_order, param, section
from .streams import Stream

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
CHI2_3_MEDIAN = 2.3659738843753377      # scipy.stats.chi2(3).median()


@dataclass(frozen=True)
class IcpConfig:
    """Point-to-line ICP (max_iterations at most 10000, normal_neighbours at most 1000;
    final_correspondence at most max_correspondence)."""

    max_iterations: int = param(30, "iterations at most", min=1, max=10_000)
    max_correspondence: float = param(0.5, "nearest neighbours farther than this are not "
                                      "paired (first iterations)", unit="m", min=0.0,
                                      min_exclusive=True)
    final_correspondence: float = param(0.15, "... and in the last iterations", unit="m",
                                        min=0.0, min_exclusive=True)
    huber: float = param(0.05, "Huber width on the point-to-line distance", unit="m",
                         min=0.0, min_exclusive=True)
    normal_neighbours: int = param(6, "neighbours for the target's normals", min=3,
                                   max=1000)
    point_sigma: float = param(0.02, "floor on the range noise used for the covariance",
                               unit="m", min=0.0, min_exclusive=True)

    def __post_init__(self) -> None:
        check_order(self, "final_correspondence", "max_correspondence", strict=False)


@dataclass(frozen=True)
class LoopConfig:
    """Loop-closure search and verification (sizes bounded far above use: starts at most 100
    — starts³ matches per candidate —, max_candidates, submap at most 1000, rounds 100)."""

    min_separation: float = param(8.0, "candidates must be this far apart along the path",
                                  unit="m", min=0.0)
    search_radius: float = param(3.0, "candidates within this of the current estimate, "
                                 "widened by the pose uncertainty's gate", unit="m", min=0.0,
                                 min_exclusive=True)
    max_search_radius: float = param(12.0, "... but never beyond this", unit="m", min=0.0,
                                     min_exclusive=True)
    gate_sigma: float = param(3.0, "candidates, search windows and corrections within this "
                              "many standard deviations (Mahalanobis) of the relative pose "
                              "uncertainty", min=0.0, min_exclusive=True)
    drift: tuple[float, float, float] = param(
        (0.01, 0.003, 0.01), "the front end's drift, added to each scan match's own "
        "covariance for the uncertainty: position per √m, heading per √m, heading per √rad",
        unit="m/√m, rad/√m, rad/√rad")
    match_sigma: tuple[float, float] = param(
        (0.05, 0.1), "scan matches are trusted to this at best (position, heading): added "
        "to the loop closures' covariance in the uncertainty and to the gate",
        unit="m, rad")
    front_scale: float = param(1.0, "the front end's scan-match covariances are "
                               "overconfident: scaled by this squared for the uncertainty "
                               "(keeps their shape: a corridor drifts along, not across)",
                               min=1.0)
    calibration_jump: float = param(
        1.5, "the closures that correct their estimate by less than this calibrate the "
        "uncertainty each round: it is scaled until their median Mahalanobis distance is "
        "the χ² median (real front ends drift more than any fixed model says)", unit="m",
        min=0.0)
    every: int = param(3, "search from every n-th keyframe", min=1)
    max_candidates: int = param(3, "nearest candidates matched per keyframe", min=1,
                                max=1000)
    starts: int = param(3, "initial offsets per axis for the multi-start match "
                        "(1: the estimate only)", min=1, max=100)
    start_step: tuple[float, float] = param((0.4, 0.2), "spacing of the starts (xy, θ)",
                                            unit="m, rad")
    wide_window: tuple[float, float] = param(
        (4.0, 0.6), "the wide branch-and-bound search (when the gate is wider than the "
        "starts) covers at most this half-width (xy, θ)", unit="m, rad")
    min_inliers: float = param(0.7, "share of points within final_correspondence after "
                               "the match", min=0.0, max=1.0)
    wide_min_inliers: float = param(0.9, "... for a match the wide search found (far from "
                                    "the estimate, a fit must be better to be believed)",
                                    min=0.0, max=1.0)
    max_rmse: float = param(0.05, "RMS point-to-line distance of the inliers", unit="m",
                            min=0.0, min_exclusive=True)
    min_points: int = param(60, "both scans must have this many points", min=3,
                            max=1_000_000)
    max_degeneracy: float = param(20.0, "a match whose position is this many times less "
                                  "certain along one axis than the other (a plain corridor "
                                  "lets the scan slide) is rejected", min=1.0)
    rounds: int = param(3, "search, verify, optimise: this many rounds", min=1, max=100)
    submap: int = param(5, "the candidate's submap: keyframes on each side", min=0,
                        max=1000)

    def __post_init__(self) -> None:
        check_order(self, "search_radius", "max_search_radius", strict=False)
        check_items(self, "drift")
        check_items(self, "match_sigma", positive=True)
        check_items(self, "start_step")
        check_items(self, "wide_window")


@dataclass(frozen=True)
class SlamConfig:
    """`loctool build-map` (2D laser SLAM): range_min < range_max, free_threshold <
    occupied_threshold, submap_keyframes at most 1000."""

    anchor: Literal["first_scan", "ground_truth"] = param(
        "first_scan", "the map frame: the first scan's pose, or the log's ground-truth frame "
        "(the first pose placed where the truth has it; needs ground truth)")
    keyframe_distance: float = param(0.3, "a new keyframe after this much travel",
                                     unit="m", min=0.0)
    keyframe_angle: float = param(0.25, "... or this much rotation", unit="rad", min=0.0)
    submap_keyframes: int = param(10, "the front end matches against this many previous "
                                  "keyframes", min=1, max=1000)
    front_min_inliers: float = param(0.5, "a front-end match needs this share of inliers, "
                                     "else the odometry is used", min=0.0, max=1.0)
    voxel: float = param(0.05, "scan points are thinned to one per cell of this size",
                         unit="m", min=0.0)
    range_min: float = param(0.1, "shorter ranges are dropped", unit="m", min=0.0)
    range_max: float = param(30.0, "longer ranges are dropped (mapping and matching)",
                             unit="m", min=0.0, min_exclusive=True)
    odometry_sigma: tuple[float, float, float] = param(
        (0.05, 0.05, 0.03), "odometry std per keyframe step when matching fails",
        unit="m, m, rad")
    resolution: float = param(0.05, "occupancy grid cell size", unit="m", min=0.005)
    log_odds_hit: float = param(1.2, "log-odds added per hit", min=0.0)
    log_odds_miss: float = param(-0.15, "log-odds added per pass-through (a wall seen at a "
                                 "grazing angle is passed through often: keep it small)",
                                 max=0.0)
    occupied_threshold: float = param(0.7, "occupied above this probability", min=0.5,
                                      max=1.0)
    free_threshold: float = param(0.3, "free below this probability", min=0.0, max=0.5)
    icp: IcpConfig = section(IcpConfig, "scan matching")
    loop: LoopConfig = section(LoopConfig, "loop closure")
    backend: OptimizeConfig = section(
        lambda: OptimizeConfig(robust="cauchy", robust_width=3.0, initialization="file"),
        "the pose graph (Cauchy kernel against false loops)")

    def __post_init__(self) -> None:
        check_order(self, "range_min", "range_max")
        check_order(self, "free_threshold", "occupied_threshold")
        check_items(self, "odometry_sigma", positive=True)


# -- scan points ---------------------------------------------------------------------------

def scan_points(ranges: F64, angles: F64, mount: tuple[float, float, float],
                rmin: float, rmax: float, voxel: float) -> F64:
    """A scan's end points in base_link (mount applied), thinned to one per voxel."""
    return scan_point_sets(np.asarray(ranges, float), np.asarray(angles, float),
                           np.array([0, len(ranges)]), mount, rmin, np.array([rmax]),
                           voxel)[0]


def stream_scan_points(scans: Stream, index: I64, mount: tuple[float, float, float],
                       cfg: SlamConfig) -> list[F64]:
    """The end points in base_link of the scans ``index`` of a scan stream, each thinned
    to one per voxel; ranges outside [range_min, min(range_max, the scan's own range_max −
    1 mm)] are dropped. Every beam of every scan is converted in one pass over the stream's
    ragged columns, then split per scan."""
    off = np.asarray(scans["offsets"], np.int64)
    n = off[index + 1] - off[index]
    first = np.repeat(off[index], n)
    beam = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)   # index in its scan
    owner = np.repeat(np.arange(len(index)), n)
    ranges = np.asarray(scans["ranges"])[first + beam].astype(float)
    amin, ainc = np.asarray(scans["angle_min"]), np.asarray(scans["angle_increment"])
    angles = amin[index][owner] + ainc[index][owner] * beam
    rmax = np.minimum(cfg.range_max, np.asarray(scans["range_max"], float)[index] - 1e-3)
    bounds = np.r_[0, np.cumsum(n)]
    return scan_point_sets(ranges, angles, bounds, mount, cfg.range_min, rmax, cfg.voxel)


def scan_point_sets(ranges: F64, angles: F64, bounds: I64, mount: tuple[float, float, float],
                    rmin: float, rmax: F64, voxel: float) -> list[F64]:
    """End points in base_link of many scans at once: beams ``bounds[k]:bounds[k + 1]`` of
    ``ranges``/``angles`` are scan k's, kept when finite and within [rmin, rmax[k]], moved
    by the planar mount (x, y, yaw) and thinned to the first point in each voxel of each
    scan (a voxel of 0: no thinning)."""
    owner = np.repeat(np.arange(len(bounds) - 1), np.diff(bounds))
    ok = np.isfinite(ranges) & (ranges >= rmin) & (ranges <= rmax[owner])
    r, a, owner = ranges[ok], angles[ok] + mount[2], owner[ok]
    p = np.column_stack([mount[0] + r * np.cos(a), mount[1] + r * np.sin(a)])
    if voxel > 0 and len(p):
        key = np.floor(p / voxel).astype(np.int64)
        cell = key[:, 0] * 1_000_003 + key[:, 1]
        order = np.lexsort((cell, owner))         # stable: a cell's first point leads
        o, c = owner[order], cell[order]
        lead = np.r_[True, (o[1:] != o[:-1]) | (c[1:] != c[:-1])]
        kept = np.sort(order[lead])
        p, owner = p[kept], owner[kept]
    if len(bounds) < 2:
        return []
    counts = np.bincount(owner, minlength=len(bounds) - 1)
    return np.split(p, np.cumsum(counts)[:-1])


def transform(pose: F64, pts: F64) -> F64:
    """Points (N, 2) of a frame at ``pose`` (x, y, θ) in the parent frame."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.column_stack([pose[0] + c * pts[:, 0] - s * pts[:, 1],
                            pose[1] + s * pts[:, 0] + c * pts[:, 1]])


def transform_scans(poses: F64, points: list[F64]) -> tuple[F64, I64]:
    """Every scan's points (a list of (Nₖ, 2)) moved by its pose (K, 3) into the parent
    frame at once: the (ΣNₖ, 2) points and the scan each came from."""
    counts = np.fromiter(map(len, points), np.int64, len(points))
    owner = np.repeat(np.arange(len(points)), counts)
    pts = np.concatenate([np.reshape(p, (-1, 2)) for p in points]) if points else \
        np.zeros((0, 2))
    c, s = np.cos(poses[:, 2])[owner], np.sin(poses[:, 2])[owner]
    x, y = poses[owner, 0], poses[owner, 1]
    return np.column_stack([x + c * pts[:, 0] - s * pts[:, 1],
                            y + s * pts[:, 0] + c * pts[:, 1]]), owner


class Target:
    """A set of map points with normals and a KD-tree, to match scans against."""

    def __init__(self, pts: F64, k: int) -> None:
        self.pts = pts
        self.tree = cKDTree(pts)
        kk = min(k, len(pts))
        _, nb = self.tree.query(pts, k=kk)
        q = pts[nb] - pts[nb].mean(axis=1, keepdims=True)
        C = np.einsum("nki,nkj->nij", q, q)
        w, V = np.linalg.eigh(C)
        self.normals = V[:, :, 0]                       # smallest eigenvalue's vector
        self.flat = w[:, 0] <= 0.1 * np.maximum(w[:, 1], 1e-12)   # line-like neighbourhoods


@dataclass
class Match:
    """An ICP result: the source's pose in the target frame and the fit's quality."""

    pose: F64            # the source's pose in the target's frame
    cov: F64             # 3 × 3
    inliers: float       # share of source points within final_correspondence
    rmse: float
    iterations: int
    ok: bool


def icp(src: F64, target: Target, guess: F64, cfg: IcpConfig) -> Match:
    """Point-to-line ICP of ``src`` (points in its own frame) onto the target, from
    ``guess``; Gauss–Newton on (x, y, θ) with Huber weights."""
    x = np.array(guess, float)
    n = len(src)
    it = 0
    for it in range(1, cfg.max_iterations + 1):
        corr = cfg.max_correspondence if it <= cfg.max_iterations // 2 else \
            cfg.final_correspondence
        lin = _linearise(x, src, target, corr)
        if lin is None:
            return Match(x, np.eye(3), 0.0, np.inf, it, False)
        e, J, _ = lin
        w = np.minimum(1.0, cfg.huber / np.maximum(np.abs(e), 1e-12))
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ e
        try:
            dx = -np.linalg.solve(H + 1e-9 * np.eye(3), g)
        except np.linalg.LinAlgError:
            return Match(x, np.eye(3), 0.0, np.inf, it, False)
        x = x + dx
        x[2] = (x[2] + np.pi) % (2 * np.pi) - np.pi
        if np.abs(dx[:2]).max() < 1e-4 and abs(dx[2]) < 1e-4 and it > cfg.max_iterations // 2:
            break
    lin = _linearise(x, src, target, cfg.final_correspondence)
    if lin is None:
        return Match(x, np.eye(3), 0.0, np.inf, it, False)
    e, J, n_ok = lin
    sig2 = max(float(np.mean(e ** 2)), cfg.point_sigma ** 2)
    H = J.T @ J
    try:
        cov = sig2 * np.linalg.inv(H + 1e-9 * np.eye(3))
    except np.linalg.LinAlgError:
        cov = np.eye(3)
    return Match(x, cov, float(n_ok / n), float(np.sqrt(np.mean(e ** 2))), it, True)


def _linearise(x: F64, src: F64, target: Target, corr: float
               ) -> tuple[F64, F64, int] | None:
    """Point-to-line residuals of the pairs closer than ``corr`` and their Jacobian with
    respect to (x, y, θ) (d q / dθ = perp(q − t)); None with fewer than six pairs."""
    q = transform(x, src)
    d, idx = target.tree.query(q, distance_upper_bound=corr)
    ok = np.isfinite(d)
    if ok.sum() < 6:
        return None
    qi, ti, ni = q[ok], target.pts[idx[ok]], target.normals[idx[ok]]
    e = np.einsum("ij,ij->i", qi - ti, ni)
    J = np.column_stack([ni[:, 0], ni[:, 1],
                         ni[:, 0] * -(qi[:, 1] - x[1]) + ni[:, 1] * (qi[:, 0] - x[0])])
    return e, J, int(ok.sum())


# -- the SLAM run ---------------------------------------------------------------------------

@dataclass
class Closure:
    """A loop-closure candidate between keyframes a (later) and b, and its verdict."""

    a: int                 # keyframe indices (a later than b)
    b: int
    rel: F64               # pose of a in b's frame
    cov: F64
    inliers: float
    rmse: float
    accepted: bool
    reason: str
    jump: float = 0.0                  # the correction of the estimate (m)
    sigma: float = 0.0                 # ... in standard deviations of S (Mahalanobis)
    S: F64 | None = field(default=None, repr=False)   # the uncertainty it was gated on
    correction: F64 | None = field(default=None, repr=False)   # rel − estimate (b frame)
    wide: bool = False                 # found by the wide search


@dataclass
class SlamResult:
    """The SLAM run: keyframes, their poses before and after loop closure, a pose per scan,
    every closure candidate, the last round's pose graph and the run's figures."""

    keyframes: I64                   # scan index of each keyframe
    kf_poses: F64                    # optimised keyframe poses
    kf_front: F64                    # the front end's chain, before loop closure
    poses: F64                       # every scan
    closures: list[Closure]
    graph: PoseGraph
    times: dict[str, float] = field(default_factory=dict)
    final_error: float = 0.0
    front_failures: int = 0
    uncertainty_scale: float = 1.0   # the calibration's factor on the modelled uncertainty


@dataclass
class FrontEnd:
    """The keyframe chain the front end matched: poses (K, 3), the relative poses between
    consecutive keyframes (K − 1, 3) with their information (K − 1, 3, 3), and how many
    matches failed (odometry used instead)."""

    poses: F64
    rel: F64
    rel_info: F64
    failures: int


@dataclass
class _Rounds:
    """What the loop-closure rounds leave: the optimised keyframe poses, every candidate,
    the last graph and its error, the uncertainty's scale and the time spent."""

    poses: F64
    closures: list[Closure]
    graph: PoseGraph
    final_error: float
    scale: float
    loop_s: float
    back_s: float


def _information(cov: F64) -> F64:
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2)) + np.diag([1e-6, 1e-6, 1e-7])
    return np.asarray(np.linalg.inv(cov), np.float64)


def _drifted(rel: F64, rel_info: F64, lc: LoopConfig) -> F64:
    """Each front-end step's covariance, scaled, plus the configured drift (position and
    heading variance growing with the distance travelled, heading also with the turn)."""
    cov = np.asarray(np.linalg.inv(rel_info), np.float64) * lc.front_scale ** 2
    drift = lc.drift
    d, turn = np.hypot(rel[:, 0], rel[:, 1]), np.abs(rel[:, 2])
    cov[:, 0, 0] += drift[0] ** 2 * d
    cov[:, 1, 1] += drift[0] ** 2 * d
    cov[:, 2, 2] += drift[1] ** 2 * d + drift[2] ** 2 * turn
    return cov


def run_slam(deltas: F64, points: list[F64], cfg: SlamConfig,
             progress: Progress = no_progress) -> SlamResult:
    """2D SLAM over S scans: ``deltas`` (S, 3) odometry between consecutive scans (row 0
    zero), ``points`` the scans' end points in base_link. Returns a pose per scan. Bars:
    the front end (scans), each loop-closure round (searching keyframes) and its back end."""
    t0 = time.perf_counter()
    kfs = select_keyframes(deltas, points, cfg)
    cum = chain2(deltas)
    front = front_end(kfs, cum, points, cfg, progress)
    t_front = time.perf_counter() - t0
    rounds = _loop_rounds(front, points, kfs, cfg, progress)
    # every scan: its keyframe's pose and the odometry since
    owner = np.searchsorted(kfs, np.arange(len(deltas)), side="right") - 1
    poses = se2_compose(rounds.poses[owner], se2_between(cum[kfs[owner]], cum))
    return SlamResult(kfs, rounds.poses, front.poses, poses, rounds.closures, rounds.graph,
                      {"front_end_s": t_front, "loop_closure_s": rounds.loop_s,
                       "back_end_s": rounds.back_s}, rounds.final_error, front.failures,
                      rounds.scale)


def select_keyframes(deltas: F64, points: list[F64], cfg: SlamConfig) -> I64:
    """The keyframes' scan indices: a scan with points after keyframe_distance of travel
    or keyframe_angle of turn since the last (as a filter's updates); the first always."""
    sel = accumulate_updates(deltas, cfg.keyframe_distance, cfg.keyframe_angle)
    sel &= np.fromiter(map(len, points), np.int64, len(points)) >= 10
    sel[0] = True
    return np.nonzero(sel)[0].astype(np.int64)


def front_end(kfs: I64, cum: F64, points: list[F64], cfg: SlamConfig,
              progress: Progress = no_progress) -> FrontEnd:
    """Each keyframe matched against the submap of the previous ones, from the odometry's
    guess; where the match fails (few inliers, a jump over 1 m) the odometry is kept."""
    odo_rel = se2_between(cum[kfs[:-1]], cum[kfs[1:]])
    K = len(kfs)
    pose = np.zeros((K, 3))
    rel = np.zeros((K - 1, 3))
    rel_info = np.zeros((K - 1, 3, 3))
    failures = 0
    odo_info = np.asarray(np.linalg.inv(np.diag(np.square(cfg.odometry_sigma))), np.float64)
    with progress("front end", len(cum)) as tick:
        tick(1)
        for m in range(1, K):
            guess = se2_compose(pose[m - 1], odo_rel[m - 1])
            match = _match_keyframe(m, pose, kfs, points, guess, cfg)
            if match is not None:
                pose[m] = match.pose
                r = se2_between(pose[m - 1], pose[m])
                # the match's covariance in the previous keyframe's frame
                c, s = math.cos(pose[m - 1, 2]), math.sin(pose[m - 1, 2])
                Rm = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
                rel[m - 1], rel_info[m - 1] = r, _information(Rm @ match.cov @ Rm.T)
            else:
                failures += 1
                pose[m] = guess
                rel[m - 1], rel_info[m - 1] = odo_rel[m - 1], odo_info
            tick(int(kfs[m] - kfs[m - 1]), keyframes=m + 1, failures=failures)
        tick(int(len(cum) - 1 - kfs[-1]))
    return FrontEnd(pose, rel, rel_info, failures)


def _match_keyframe(m: int, pose: F64, kfs: I64, points: list[F64], guess: F64,
                    cfg: SlamConfig) -> Match | None:
    """Keyframe m matched onto the previous submap_keyframes keyframes (at their poses so
    far), or None when it has too few points, too few inliers or jumps from the guess."""
    lo = max(0, m - cfg.submap_keyframes)
    sub = np.vstack([transform(pose[q], points[kfs[q]]) for q in range(lo, m)])
    if len(sub) < 20 or len(points[kfs[m]]) < 20:
        return None
    res = icp(points[kfs[m]], Target(sub, cfg.icp.normal_neighbours), guess, cfg.icp)
    if res.ok and res.inliers >= cfg.front_min_inliers and \
            np.hypot(*(res.pose[:2] - guess[:2])) < 1.0:
        return res
    return None


def _loop_rounds(front: FrontEnd, points: list[F64], kfs: I64, cfg: SlamConfig,
                 progress: Progress) -> _Rounds:
    """Search, verify, optimise, for up to loop.rounds rounds (until one accepts nothing):
    each round searches around the estimates the previous one left."""
    rel, rel_info = front.rel, front.rel_info
    pose = front.poses
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(rel[:, 0], rel[:, 1]))])
    closures: list[Closure] = []
    accepted: dict[tuple[int, int], Closure] = {}
    t_loop = t_back = 0.0
    graph = _graph(pose, rel, rel_info, [])
    final_error = 0.0
    # the uncertainty the loop search gates on: the same graph with each scan match's
    # covariance widened by the front end's drift
    unc_info = _information(_drifted(rel, rel_info, cfg.loop))
    floor = np.diag(np.square(np.r_[cfg.loop.match_sigma[0], cfg.loop.match_sigma]))
    scale = 1.0
    for r in range(cfg.loop.rounds):
        t1 = time.perf_counter()
        unc = _graph(pose, rel, unc_info, list(accepted.values()), floor)
        label = f"loop closure, round {r + 1}"
        new, scale = _search_loops(pose, points, kfs, dist, cfg, accepted, unc, scale,
                                   progress, label)
        closures += new
        accepted.update({(c.a, c.b): c for c in new if c.accepted})
        t_loop += time.perf_counter() - t1
        t2 = time.perf_counter()
        graph = _graph(pose, rel, rel_info, list(accepted.values()))
        opt = optimize(graph, cfg.backend, progress)
        pose, final_error = opt.graph.poses, opt.final_error
        t_back += time.perf_counter() - t2
        if not any(c.accepted for c in new):
            break
    return _Rounds(pose, closures, graph, final_error, scale, t_loop, t_back)


def _graph(pose: F64, rel: F64, rel_info: F64, loops: list[Closure],
           loop_floor: F64 | None = None) -> PoseGraph:
    """The keyframes' pose graph: the front end's chain and the loop closures (their
    covariance plus ``loop_floor``)."""
    K = len(pose)
    i = np.r_[np.arange(K - 1), [c.b for c in loops]].astype(np.int64)
    j = np.r_[np.arange(1, K), [c.a for c in loops]].astype(np.int64)
    z = np.vstack([rel] + [c.rel[None] for c in loops]) if loops else rel
    extra = 0.0 if loop_floor is None else loop_floor
    info = np.concatenate([rel_info] + [_information(c.cov + extra)[None] for c in loops]) \
        if loops else rel_info
    return PoseGraph(2, np.arange(K), poses=pose.copy(), i=i, j=j, z=z.copy(), info=info)


def _search_loops(pose: F64, points: list[F64], kfs: I64, dist: F64, cfg: SlamConfig,
                  done: dict[tuple[int, int], Closure], unc: PoseGraph, scale: float,
                  progress: Progress, label: str) -> tuple[list[Closure], float]:
    """One round's candidates verified (a bar over the searching keyframes), then the
    uncertainty calibrated on the closures found."""
    found = _loop_candidates(pose, points, kfs, dist, cfg, unc, scale)
    if found is None:
        return [], scale
    pa, pb, S, gap, keep = found
    out = _verify_candidates(pa, pb, S, gap, keep, pose, points, kfs, cfg, done, progress,
                             label)
    return out, _calibrate(out, scale, cfg.loop)


def _loop_candidates(pose: F64, points: list[F64], kfs: I64, dist: F64, cfg: SlamConfig,
                     unc: PoseGraph, scale: float
                     ) -> tuple[I64, I64, F64, F64, NDArray[np.bool_]] | None:
    """Candidates for each searching keyframe a: earlier keyframes b far enough back along
    the path and within the search radius widened by the gate on a's uncertainty as seen
    from b (the uncertainty graph's marginal covariance of b⁻¹·a). Returns the pairs, their
    covariance S (b's frame), their distance and which are within the radius; None when no
    keyframe has a candidate."""
    lc = cfg.loop
    tree = cKDTree(pose[:, :2])
    pa_list: list[int] = []
    pb_list: list[int] = []
    for a in range(0, len(pose), lc.every):
        if len(points[kfs[a]]) < lc.min_points:
            continue
        near = tree.query_ball_point(pose[a, :2], lc.max_search_radius)
        bs = [b for b in near if b < a and dist[a] - dist[b] >= lc.min_separation]
        pa_list += [a] * len(bs)
        pb_list += bs
    if not pa_list:
        return None
    pa, pb = np.array(pa_list, np.int64), np.array(pb_list, np.int64)
    S = relative_covariances(unc, pa, pb) * scale ** 2
    # the covariance in b's frame (the relative pose's x, y are b-frame coordinates)
    S = _to_parent_frame(S, se2_between(pose[pb], pose[pa]))
    sig_xy = np.sqrt(np.linalg.eigvalsh(S[:, :2, :2])[:, 1])
    radius = np.minimum(lc.search_radius + lc.gate_sigma * sig_xy, lc.max_search_radius)
    gap = np.hypot(*(pose[pa, :2] - pose[pb, :2]).T)
    return pa, pb, S, gap, gap <= radius


def _verify_candidates(pa: I64, pb: I64, S: F64, gap: F64, keep: NDArray[np.bool_],
                       pose: F64, points: list[F64], kfs: I64, cfg: SlamConfig,
                       done: dict[tuple[int, int], Closure], progress: Progress, label: str
                       ) -> list[Closure]:
    """The nearest max_candidates candidates of each searching keyframe matched and judged,
    until one is accepted; a keyframe next to one already closed to the same place is
    skipped."""
    lc = cfg.loop
    out: list[Closure] = []
    searching = np.unique(pa[keep])
    with progress(label, len(searching)) as tick:
        for a in searching:
            rows = np.nonzero(keep & (pa == a))[0]
            rows = rows[np.argsort(gap[rows])]
            # one closure per stretch: skip if a neighbour of a already closed to this place
            for k in rows[:lc.max_candidates]:
                b = int(pb[k])
                if any(abs(a - a2) <= lc.every and abs(b - b2) <= lc.submap
                       for (a2, b2) in done):
                    break
                c = _verify(int(a), b, pose, points, kfs, cfg, S[k])
                out.append(c)
                if c.accepted:
                    break
            tick(1, candidates=len(out), closures=sum(c.accepted for c in out))
    return out


def _calibrate(out: list[Closure], scale: float, lc: LoopConfig) -> float:
    """Scale the uncertainty until the small corrections' median Mahalanobis distance is
    χ²₃'s median; then judge the gated-out closures again at that scale. Returns the
    scale."""
    fit = [c for c in out if c.S is not None and c.jump <= lc.calibration_jump]
    if len(fit) >= 5:
        k = math.sqrt(max(1.0, float(np.median([c.sigma ** 2 for c in fit])) / CHI2_3_MEDIAN))
        if k > 1.05:
            scale *= k
            for c in out:
                if c.S is not None and not c.accepted and c.reason.startswith("moves"):
                    c.S = c.S * k ** 2
                    _gate(c, lc)
    return scale


def _to_parent_frame(S: F64, rel: F64) -> F64:
    """Covariances of right perturbations of ``rel`` (the child's frame) expressed in the
    parent's frame, where the relative pose's x, y, θ are added."""
    c, s = np.cos(rel[:, 2]), np.sin(rel[:, 2])
    G = np.zeros((len(rel), 3, 3))
    G[:, 0, 0], G[:, 0, 1], G[:, 1, 0], G[:, 1, 1], G[:, 2, 2] = c, -s, s, c, 1.0
    return G @ S @ np.swapaxes(G, -1, -2)


def _verify(a: int, b: int, pose: F64, points: list[F64], kfs: I64, cfg: SlamConfig,
            S: F64) -> Closure:
    """Match keyframe a against b's submap from the estimate, verify the fit, and gate the
    correction on the uncertainty ``S`` (b's frame). A window wider than the multi-start
    grid is searched exhaustively by branch and bound first."""
    lc = cfg.loop
    lo, hi = max(0, b - lc.submap), min(len(pose), b + lc.submap + 1)
    sub = np.vstack([transform(se2_between(pose[b], pose[q]), points[kfs[q]])
                     for q in range(lo, hi)])
    guess = se2_between(pose[b], pose[a])
    if len(sub) < lc.min_points:
        return Closure(a, b, guess, np.eye(3), 0.0, np.inf, False, "too few points")
    target = Target(sub, cfg.icp.normal_neighbours)
    src = points[kfs[a]]
    first = _multi_start_match(a, b, guess, S, src, target, cfg)
    if first.accepted or first.reason.startswith("moves"):
        return first
    # no fit near the estimate: when the uncertainty reaches beyond the starts (large
    # drift), search its whole window exhaustively and match from the best place found
    w_xy = lc.gate_sigma * math.sqrt(max(np.linalg.eigvalsh(S[:2, :2])[1], 0.0))
    w_th = lc.gate_sigma * math.sqrt(max(S[2, 2], 0.0))
    offs = _start_offsets(lc)
    span_xy, span_th = offs.max() * lc.start_step[0], offs.max() * lc.start_step[1]
    if (w_xy <= span_xy + lc.start_step[0] and w_th <= span_th + lc.start_step[1]) or \
            min(lc.wide_window) <= 0:
        return first
    wide = correlative_search(src, sub, guess, min(max(w_xy, span_xy), lc.wide_window[0]),
                              min(max(w_th, span_th), lc.wide_window[1]))
    second = _judge(a, b, guess, S, _best_icp(src, target, wide, np.zeros((1, 3)), cfg), lc,
                    lc.wide_min_inliers, wide=True)
    return second if second.accepted else first


def _start_offsets(lc: LoopConfig) -> F64:
    """The multi-start grid's offsets per axis, in steps, centred on 0."""
    return np.arange(lc.starts, dtype=np.float64) - (lc.starts - 1) / 2


def _multi_start_match(a: int, b: int, guess: F64, S: F64, src: F64, target: Target,
                       cfg: SlamConfig) -> Closure:
    """The match near the estimate: the overlap of every start of the grid (one KD-tree
    query each), ICP from the best two, judged; refused before matching when even the
    best start overlaps too little."""
    lc = cfg.loop
    offs = _start_offsets(lc)
    starts = np.array([[dx, dy, dth] for dx in offs * lc.start_step[0]
                       for dy in offs * lc.start_step[0] for dth in offs * lc.start_step[1]])
    overlap = np.array([np.isfinite(target.tree.query(
        transform(guess + o, src), distance_upper_bound=2 * cfg.icp.final_correspondence)[0]
    ).mean() for o in starts])
    order = np.argsort(-overlap)[:2]
    if overlap[order[0]] < 0.5 * lc.min_inliers:
        return Closure(a, b, guess, np.eye(3), float(overlap[order[0]]), np.inf, False,
                       f"overlap {overlap[order[0]]:.2f} before matching")
    return _judge(a, b, guess, S, _best_icp(src, target, guess, starts[order], cfg), lc)


def _best_icp(src: F64, target: Target, guess: F64, offsets: F64, cfg: SlamConfig
              ) -> Match | None:
    """The best-fitting ICP match (most inliers, then lowest RMSE) from each offset."""
    best = None
    for o in offsets:
        m = icp(src, target, guess + o, cfg.icp)
        if m.ok and (best is None or (m.inliers, -m.rmse) > (best.inliers, -best.rmse)):
            best = m
    return best


def _judge(a: int, b: int, guess: F64, S: F64, best: Match | None, lc: LoopConfig,
           min_inliers: float | None = None, wide: bool = False) -> Closure:
    """Verify a match (fit, degeneracy) and gate its correction of the estimate on the
    uncertainty: Mahalanobis distance under S + the match's covariance + the floor."""
    if best is None:
        return Closure(a, b, guess, np.eye(3), 0.0, np.inf, False, "no match")
    d = best.pose - guess
    d[2] = (d[2] + np.pi) % (2 * np.pi) - np.pi
    jump = float(np.hypot(d[0], d[1]))
    ev = np.linalg.eigvalsh(best.cov[:2, :2])
    slide = float(np.sqrt(ev[1] / max(ev[0], 1e-18)))
    reason, ok = "accepted", True
    min_inliers = lc.min_inliers if min_inliers is None else min_inliers
    if best.inliers < min_inliers:
        ok, reason = False, f"inliers {best.inliers:.2f} < {min_inliers}"
    elif best.rmse > lc.max_rmse:
        ok, reason = False, f"rmse {best.rmse:.3f} > {lc.max_rmse}"
    elif slide > lc.max_degeneracy:
        ok, reason = False, f"degenerate: {slide:.0f}x less certain along one axis"
    c = Closure(a, b, best.pose, best.cov, best.inliers, best.rmse, ok, reason, jump,
                wide=wide)
    if ok:
        c.S, c.correction = S, d
        _gate(c, lc)
    elif wide:
        c.reason += " (wide search)"
    return c


def _gate(c: Closure, lc: LoopConfig) -> None:
    """Accept a fitting match when its correction of the estimate is within gate_sigma
    (Mahalanobis) of c.S plus the match's covariance and the floor."""
    S, d = c.S, c.correction
    if S is None or d is None:
        raise ValueError("only a fitting match, with the uncertainty it is judged on, is gated")
    floor = np.diag(np.square(np.r_[lc.match_sigma[0], lc.match_sigma]))
    c.sigma = float(np.sqrt(d @ np.linalg.solve(S + c.cov + floor, d)))
    c.accepted = c.sigma <= lc.gate_sigma
    c.reason = "accepted" if c.accepted else (
        f"moves the keyframe {c.jump:.2f} m {math.degrees(d[2]):.1f} deg, "
        f"{c.sigma:.1f} sigma > {lc.gate_sigma} of its uncertainty")
    if c.wide:
        c.reason += " (wide search)"


def correlative_search(src: F64, sub: F64, guess: F64, w_xy: float, w_th: float,
                       resolution: float = 0.1, levels: int = 3,
                       max_points: int = 150) -> F64:
    """The pose (x, y, θ) within ±w_xy, ±w_th of ``guess`` that maximises the mean score of
    ``src``'s points on a smoothed hit grid of ``sub``: exhaustive, by branch and bound on
    precomputed max-grids (Cartographer's fast correlative scan matcher, two levels; the
    coarse level's block maxima bound every offset in the block, so the result is the same
    as trying every offset)."""
    if len(src) > max_points:
        src = src[np.linspace(0, len(src) - 1, max_points).astype(int)]
    res, s = resolution, 2 ** levels
    lo = sub.min(axis=0) - w_xy - 2.0
    W, H = (np.ceil((sub.max(axis=0) + w_xy + 2.0 - lo) / res).astype(int) + 1)
    g0, g = _score_grids(sub, lo, res, int(W), int(H), s)
    # θ steps of about a cell at the scan's typical range (ICP refines what is left)
    reach = max(float(np.percentile(np.hypot(src[:, 0], src[:, 1]), 80)), 1.0)
    dth = min(0.02, max(0.005, res / reach))
    thetas = guess[2] + np.arange(-w_th, w_th + 1e-12, dth)
    n_off = int(math.ceil(w_xy / res))
    Wp = W + s                                        # row length of the padded grids
    coarse = np.arange(-n_off, n_off + 1, s)
    ox, oy = [o.ravel() for o in np.meshgrid(coarse, coarse)]
    base, valid = _scan_cells(src, guess, thetas, lo, res, n_off, int(W), int(H), int(Wp))
    n = len(src)
    bounds = (g.ravel()[base[:, :, None] + (oy * Wp + ox)[None, None]]
              * valid[:, :, None]).sum(axis=1) / n
    search = _Search(g0.ravel(), base, valid, ox, oy, n_off, int(Wp), s)
    t, dx, dy = search.best(bounds)
    if t < 0:
        return np.array(guess, float)
    return np.array([guess[0] + dx * res, guess[1] + dy * res, thetas[t]])


def _score_grids(sub: F64, lo: F64, res: float, W: int, H: int, s: int
                 ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The hit grid's score exp(−d²/2) of each cell (d: distance to the nearest submap
    point in cells), padded by s, and its max-grid: g(i, j) = max of g0 over [i, i+s) ×
    [j, j+s)."""
    occ = np.zeros((H, W), bool)
    c = np.floor((sub - lo) / res).astype(int)
    occ[c[:, 1], c[:, 0]] = True
    dist = ndimage.distance_transform_edt(~occ) * res
    g0 = np.zeros((H + s, W + s), np.float32)
    g0[:H, :W] = np.exp(-0.5 * (dist / res) ** 2)
    g = g0.copy()
    step = 1
    while step < s:
        g[:-step] = np.maximum(g[:-step], g[step:])
        g[:, :-step] = np.maximum(g[:, :-step], g[:, step:])
        step *= 2
    return g0, g


def _scan_cells(src: F64, guess: F64, thetas: F64, lo: F64, res: float, n_off: int, W: int,
                H: int, Wp: int) -> tuple[I64, NDArray[np.bool_]]:
    """The scan's cells (flat, padded rows) at every θ around the guess, and which can be
    searched: points whose window would leave the grid lie more than 2 m from the submap
    at every offset (score 0) and are dropped."""
    cth, sth = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    qx = guess[0] + cth * src[:, 0] - sth * src[:, 1]
    qy = guess[1] + sth * src[:, 0] + cth * src[:, 1]
    cx = np.floor((qx - lo[0]) / res).astype(np.int64)
    cy = np.floor((qy - lo[1]) / res).astype(np.int64)
    valid = (cx >= n_off) & (cx < W - n_off) & (cy >= n_off) & (cy < H - n_off)
    base = np.where(valid, cy * Wp + cx, n_off * Wp + n_off)   # a zero-score stand-in
    return base, valid


@dataclass
class _Search:
    """Branch and bound over the coarse blocks (θ, block k at offset ox[k], oy[k]) of the
    correlative search, best bound first, scoring each block's s² fine offsets."""

    g0f: NDArray[np.float32]
    base: I64
    valid: NDArray[np.bool_]
    ox: I64
    oy: I64
    n_off: int
    Wp: int
    s: int

    def best(self, bounds: F64, batch: int = 16) -> tuple[int, int, int]:
        """The best fine offset: (θ index, dx, dy) in cells; θ index −1 when none."""
        fine = np.arange(self.s)
        fx, fy = [f.ravel() for f in np.meshgrid(fine, fine)]
        order = np.argsort(-bounds, axis=None)
        flat_b = bounds.ravel()[order]
        n = self.base.shape[1]
        best, found = -1.0, (-1, 0, 0)
        for i0 in range(0, order.size, batch):
            if flat_b[i0] <= best:
                break                          # no block left can beat the best offset
            t, k = np.unravel_index(order[i0:i0 + batch], bounds.shape)
            dx = self.ox[k][:, None] + fx[None]     # (batch, s²) children of each block
            dy = self.oy[k][:, None] + fy[None]
            inside = (np.abs(dx) <= self.n_off) & (np.abs(dy) <= self.n_off)
            sc = (self.g0f[self.base[t][:, :, None] + (dy * self.Wp + dx)[:, None, :]]
                  * self.valid[t][:, :, None]).sum(axis=1) / n
            sc[~inside] = -1.0
            j = np.unravel_index(int(np.argmax(sc)), sc.shape)
            if sc[j] > best:
                best = float(sc[j])
                found = (int(t[j[0]]), int(dx[j]), int(dy[j]))
        return found


# -- occupancy grid -------------------------------------------------------------------------

def occupancy_grid(poses: F64, points: list[F64], cfg: SlamConfig,
                   origin_xy: tuple[float, float] | None = None,
                   sensor_xy: tuple[float, float] = (0.0, 0.0),
                   progress: Progress = no_progress) -> tuple[OccupancyGrid, F64]:
    """Log-odds ray casting from the poses: end points hit, the cells before them missed
    (sampled along each ray at half a cell, a batch of rays at a time: the "map" bar)."""
    res = cfg.resolution
    E, owner = transform_scans(poses, points)
    allp = np.vstack([E, poses[:, :2]])
    lo = allp.min(axis=0) - 1.0 if origin_xy is None else np.asarray(origin_xy)
    hi = allp.max(axis=0) + 1.0
    W, H = (np.ceil((hi - lo) / res).astype(int) + 1)
    check_grid_size(W, H, f"the map at {res:g} m")
    hits = np.zeros(H * W)
    cell = np.floor((E - lo) / res).astype(np.int64)
    np.add.at(hits, cell[:, 1] * W + cell[:, 0], 1.0)
    origins = _sensor_origins(poses, sensor_xy)[owner]
    miss = np.zeros(H * W)
    chunk = 200_000
    with progress("map", len(E)) as tick:
        for s0 in range(0, len(E), chunk):
            miss += _missed_cells(E[s0:s0 + chunk], origins[s0:s0 + chunk], lo, res, W, H)
            tick(min(chunk, len(E) - s0))
    logodds = hits * cfg.log_odds_hit + miss * cfg.log_odds_miss
    p = 1.0 / (1.0 + np.exp(-np.clip(logodds, -50, 50)))
    cells = np.full(H * W, UNKNOWN, np.int8)
    seen = (hits + miss) > 0
    cells[seen & (p < cfg.free_threshold)] = FREE
    cells[seen & (p > cfg.occupied_threshold)] = OCCUPIED
    cells[seen & (p >= cfg.free_threshold) & (p <= cfg.occupied_threshold)] = UNKNOWN
    return (OccupancyGrid(cells.reshape(H, W), float(res), (float(lo[0]), float(lo[1]), 0.0)),
            p.reshape(H, W))


def _sensor_origins(poses: F64, sensor_xy: tuple[float, float]) -> F64:
    """The sensor's position (K, 2) in the parent frame at each pose."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.column_stack([poses[:, 0] + c * sensor_xy[0] - s * sensor_xy[1],
                            poses[:, 1] + s * sensor_xy[0] + c * sensor_xy[1]])


def _missed_cells(e: F64, o: F64, lo: F64, res: float, W: int, H: int) -> F64:
    """How often each cell (H · W, row-major) is passed through by the rays o → e: samples
    every half cell, stopping a cell short of the end point."""
    length = np.hypot(*(e - o).T)
    n = np.maximum((length / (0.5 * res)).astype(np.int64) - 2, 0)
    tot = int(n.sum())
    if tot == 0:
        return np.zeros(H * W)
    ray = np.repeat(np.arange(len(e)), n)
    step = np.arange(tot) - np.repeat(np.cumsum(n) - n, n)
    f = (step + 0.5) / np.repeat(np.maximum(length / (0.5 * res), 1e-9), n)
    pts = o[ray] + f[:, None] * (e[ray] - o[ray])
    c = np.floor((pts - lo) / res).astype(np.int64)
    okc = (c[:, 0] >= 0) & (c[:, 0] < W) & (c[:, 1] >= 0) & (c[:, 1] < H)
    return np.bincount(c[okc, 1] * W + c[okc, 0], minlength=H * W).astype(np.float64)


def map_quality(grid: OccupancyGrid, poses: F64, points: list[F64]) -> dict[str, float]:
    """Mean distance from the scans' end points to the nearest occupied cell, and the share
    of occupied cells within 10 cm of some end point (thick or doubled walls score low)."""
    occ = grid.occupied
    if not occ.any():
        return {"endpoint_to_wall_mean_m": float("nan"), "occupied_near_endpoint_share": 0.0}
    d = ndimage.distance_transform_edt(~occ, sampling=grid.resolution)
    E = transform_scans(poses, points)[0]
    r, c = grid.to_cell(E[:, 0], E[:, 1])
    inside = (r >= 0) & (r < grid.shape[0]) & (c >= 0) & (c < grid.shape[1])
    mean_d = float(d[r[inside], c[inside]].mean())
    near = np.zeros(grid.shape, bool)
    near[r[inside], c[inside]] = True
    dn = ndimage.distance_transform_edt(~near, sampling=grid.resolution)
    share = float((dn[occ] <= 0.1).mean())
    # how thick the walls are: twice the mean depth of occupied cells (one-cell walls:
    # about a cell; smeared or blurred walls: more)
    depth = ndimage.distance_transform_edt(occ, sampling=grid.resolution)
    return {"endpoint_to_wall_mean_m": mean_d,
            "endpoint_to_wall_median_m": float(np.median(d[r[inside], c[inside]])),
            "occupied_near_endpoint_share": share,
            "wall_thickness_m": float(2.0 * depth[occ].mean())}


def slam_truth_metrics(res: SlamResult, deltas: F64, truth: F64) -> dict[str, float]:
    """ATE of the SLAM poses, of the odometry alone and of the front end's keyframes, all
    in the truth's frame anchored at the first pose (the map frame is the first scan's)."""
    t0 = truth[0]
    return {"ate_rmse_m": rmse(compose2(t0, res.poses)[:, :2] - truth[:, :2]),
            "ate_rmse_odometry_m": rmse(compose2(t0, chain2(deltas))[:, :2] - truth[:, :2]),
            "ate_rmse_front_end_keyframes_m": rmse(
                compose2(t0, res.kf_front)[:, :2] - truth[res.keyframes, :2])}
