"""3D LiDAR odometry and mapping: kiss-icp's odometry, loop closures found by distance
within the accumulated uncertainty and by a scan-context place descriptor, verified by
open3d GICP, and the SE(3) pose graph of `pipeline.posegraph`.

Frames are (N, 3) float64 arrays in the sensor's frame with optional per-point times
(deskewing). Poses are 4 × 4, of the sensor in the first frame's sensor frame.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .geometry import se3_inv
from .metrics import rmse, umeyama
from .posegraph import OptimizeConfig, PoseGraph, optimize
from .progress import Progress, no_progress
from .register3d import RegisterConfig, register, set_open3d_threads
from .schema import check_interval, check_items, check_levels, check_order, param, section
from .streams import Stream

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: the per-point time fields deskewing looks for, in this order
TIME_FIELDS = ("t", "time", "timestamp")


@dataclass(frozen=True)
class KissConfig:
    """kiss-icp's own settings (mapped one to one onto its KISSConfig; min_range <
    max_range, max_points_per_voxel at most 10000)."""

    max_range: float = param(100.0, "points farther than this are dropped", unit="m",
                             min=0.0, min_exclusive=True)
    min_range: float = param(0.0, "... and nearer than this", unit="m", min=0.0)
    voxel_size: float = param(0.0, "the local map's voxel (0: kiss-icp's rule, "
                              "max_range / 100)", unit="m", min=0.0)
    max_points_per_voxel: int = param(20, "points kept per voxel of the local map", min=1,
                                      max=10_000)
    deskew: bool = param(True, "motion-compensate each sweep with its per-point times "
                         "(field t, time or timestamp) when the cloud has them")
    initial_threshold: float = param(2.0, "adaptive threshold's start", unit="m",
                                     min=0.0, min_exclusive=True)
    min_motion_th: float = param(0.1, "adaptive threshold: motions smaller than this are "
                                 "not used to adapt it", unit="m", min=0.0)
    threads: int = param(0, "kiss-icp's and open3d's worker threads (0: every core); 1 "
                         "makes the result repeatable to the last digit", min=0, max=1024)

    def __post_init__(self) -> None:
        check_order(self, "min_range", "max_range")


@dataclass(frozen=True)
class Loop3dConfig:
    """Loop closure for 3D LiDAR (descriptor rings at most 1000, sectors at most 3600, submap
    at most 1000; one voxel and one pairing distance per GICP level)."""

    min_separation: float = param(15.0, "candidates must be this far back along the path",
                                  unit="m", min=0.0)
    search_radius: float = param(3.0, "candidates within this of the estimate ...",
                                 unit="m", min=0.0)
    drift: float = param(0.02, "... plus 3 × this × the path travelled since the "
                         "candidate (the odometry's accumulated uncertainty)", min=0.0)
    rings: int = param(20, "scan-context descriptor: rings", min=2, max=1000)
    sectors: int = param(60, "... and sectors", min=4, max=3600)
    descriptor_range: float = param(30.0, "... out to this range", unit="m", min=1.0)
    max_descriptor_distance: float = param(0.25, "a place-descriptor candidate needs "
                                           "a distance below this (0..1)", min=0.0, max=1.0)
    submap: int = param(5, "the candidate's submap: keyframes on each side", min=0,
                        max=1000)
    min_fitness: float = param(0.8, "GICP fitness (share of points paired at the last "
                               "level) at least", min=0.0, max=1.0)
    max_rmse: float = param(0.3, "GICP inlier RMSE at most (point to point: a sparse "
                            "LiDAR's rings make it a few decimetres even when right)",
                            unit="m", min=0.0, min_exclusive=True)
    voxels: tuple[float, ...] = param((0.5, 0.25, 0.1), "GICP levels' voxel sizes",
                                      unit="m")
    max_correspondence: tuple[float, ...] = param((1.5, 0.6, 0.3), "... and pairing "
                                                  "distances", unit="m")
    sigma: tuple[float, float] = param((0.02, 0.005), "loop edge std (translation, "
                                       "rotation)", unit="m, rad")

    def __post_init__(self) -> None:
        check_levels(self, "voxels", "max_correspondence")
        check_items(self, "sigma", positive=True)


@dataclass(frozen=True)
class Lidar3dConfig:
    """`loctool build-map --lidar 3d`."""

    kiss: KissConfig = section(KissConfig, "kiss-icp odometry")
    keyframe_distance: float = param(1.0, "a keyframe after this much travel", unit="m",
                                     min=0.0)
    keyframe_voxel: float = param(0.1, "keyframe clouds (loop closure, map) thinned to "
                                  "this voxel", unit="m", min=0.0, min_exclusive=True)
    odometry_sigma: tuple[float, float] = param(
        (0.01, 0.001), "odometry edge std floor per metre travelled (translation, "
        "rotation), plus a tenth of it per edge", unit="m/m, rad/m")
    point_sigma: float = param(0.05, "point noise for the odometry edges' information",
                               unit="m", min=0.0, min_exclusive=True)
    point_pairing: float = param(0.3, "... computed from the pairs closer than this",
                                 unit="m", min=0.0, min_exclusive=True)
    map_voxel: float = param(0.1, "map.ply's voxel", unit="m", min=0.0, min_exclusive=True)
    grid_resolution: float = param(0.1, "the 2D projection's cell size", unit="m",
                                   min=0.005)
    obstacle_band: tuple[float, float] = param(
        (0.2, 2.0), "points at these heights above the ground (base_link z = 0) are "
        "obstacles in the 2D projection", unit="m")
    loop: Loop3dConfig = section(Loop3dConfig, "loop closure")
    backend: OptimizeConfig = section(
        lambda: OptimizeConfig(robust="cauchy", robust_width=3.0, initialization="file"),
        "the SE(3) pose graph")

    def __post_init__(self) -> None:
        check_items(self, "odometry_sigma", positive=True)
        check_interval(self, "obstacle_band")


# -- the clouds ----------------------------------------------------------------------------

def cloud_frames(stream: Stream) -> tuple[list[F64], list[F64] | None, str]:
    """A pointcloud stream's clouds as (N, 3) float64 arrays of their finite points, the
    per-point times when the clouds have a t, time or timestamp field (else None), and that
    field's name ('' without one): every cloud converted in one pass, then split."""
    off = np.asarray(stream.columns["offsets"], np.int64)
    if len(off) < 2:
        return [], None, ""
    pts = np.asarray(stream.columns["points"])[off[0]:off[-1]]
    names = pts.dtype.names or ()
    tname = next((n for n in TIME_FIELDS if n in names), "")
    xyz = np.column_stack([pts["x"], pts["y"], pts["z"]]).astype(np.float64)
    t = np.asarray(pts[tname], np.float64) if tname else None
    cuts = off[1:-1] - off[0]
    # a point's sum is finite unless a coordinate is NaN or inf (the sum of three float32
    # values cannot overflow a float64), and one sum is cheaper than three tests
    ok = np.isfinite(xyz.sum(axis=1))
    if not ok.all():
        owner = np.repeat(np.arange(len(off) - 1), np.diff(off))
        cuts = np.cumsum(np.bincount(owner[ok], minlength=len(off) - 1))[:-1]
        xyz = xyz[ok]
        t = None if t is None else t[ok]
    frames = np.split(xyz, cuts)
    return frames, (None if t is None else np.split(t, cuts)), tname


# -- odometry ------------------------------------------------------------------------------

def kiss_config(cfg: KissConfig) -> Any:
    """kiss-icp's KISSConfig from ours (an unset voxel: kiss-icp's rule, max_range / 100)."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.config.config import (
        AdaptiveThresholdConfig,
        DataConfig,
        MappingConfig,
        RegistrationConfig,
    )

    voxel = cfg.voxel_size if cfg.voxel_size > 0 else cfg.max_range / 100.0
    return KISSConfig(
        registration=RegistrationConfig(max_num_threads=cfg.threads),
        data=DataConfig(max_range=cfg.max_range, min_range=cfg.min_range, deskew=cfg.deskew),
        mapping=MappingConfig(voxel_size=voxel, max_points_per_voxel=cfg.max_points_per_voxel),
        adaptive_threshold=AdaptiveThresholdConfig(initial_threshold=cfg.initial_threshold,
                                                   min_motion_th=cfg.min_motion_th))


@dataclass
class Odometry3d:
    """kiss-icp's run: a pose per frame, the keyframes and their clouds."""

    poses: F64                     # (F, 4, 4) sensor in the first frame
    keyframes: NDArray[np.int64]   # frame index of each keyframe
    clouds: list[F64]              # keyframe clouds (deskewed, thinned), sensor frame
    time_s: float
    voxel_size: float = 0.0        # the voxel kiss-icp ran with


def lidar_odometry(frames: list[F64], times: list[F64] | None, cfg: Lidar3dConfig,
                   progress: Progress = no_progress) -> Odometry3d:
    """kiss-icp over the frames; keyframes every keyframe_distance with their deskewed
    clouds thinned to keyframe_voxel (kiss-icp's own voxel filter). Bar: the frames."""
    from kiss_icp.kiss_icp import KissICP
    from kiss_icp.voxelization import voxel_down_sample

    kcfg = kiss_config(cfg.kiss)
    odo = KissICP(kcfg)
    F = len(frames)
    poses = np.zeros((F, 4, 4))
    kfs: list[int] = []
    clouds: list[F64] = []
    last = None
    empty = np.zeros(0)
    t0 = time.perf_counter()
    with progress("lidar odometry", F) as tick:
        for k in range(F):
            ts = times[k] if (times is not None and times[k] is not None and
                              cfg.kiss.deskew) else empty
            frame, _ = odo.register_frame(frames[k], ts)
            poses[k] = odo.last_pose
            p = poses[k, :3, 3]
            if last is None or np.linalg.norm(p - last) >= cfg.keyframe_distance:
                kfs.append(k)
                clouds.append(voxel_down_sample(frame, cfg.keyframe_voxel))
                last = p.copy()
            tick(1, keyframes=len(kfs))
    return Odometry3d(poses, np.array(kfs, np.int64), clouds, time.perf_counter() - t0,
                      float(kcfg.mapping.voxel_size))


# -- place descriptor ----------------------------------------------------------------------

def scan_context(pts: F64, rings: int, sectors: int, max_range: float) -> F64:
    """Kim & Kim's scan context: the highest point (above the cloud's lowest) in each
    ring × sector bin of the sensor-centred polar grid."""
    r = np.hypot(pts[:, 0], pts[:, 1])
    ok = (r < max_range) & (r > 0.1)
    r, z = r[ok], pts[ok, 2] - pts[ok, 2].min() if ok.any() else pts[ok, 2]
    a = np.arctan2(pts[ok, 1], pts[ok, 0])
    ri = np.minimum((r / max_range * rings).astype(int), rings - 1)
    si = np.minimum(((a + np.pi) / (2 * np.pi) * sectors).astype(int), sectors - 1)
    d = np.zeros(rings * sectors)
    np.maximum.at(d, ri * sectors + si, z)
    return d.reshape(rings, sectors)


def context_distance(A: F64, B: F64) -> tuple[float, int]:
    """Scan-context distance (mean of 1 − column cosine similarity over the columns both
    see) at the best column shift, and that shift (B's columns rolled by it match A);
    every shift at once."""
    S = A.shape[1]
    idx = (np.arange(S)[None, :] - np.arange(S)[:, None]) % S    # row s: np.roll(B, s)
    Bs = B[:, idx]                                                 # (rings, shifts, S)
    na = np.linalg.norm(A, axis=0)                                 # (S,)
    nb = np.linalg.norm(Bs, axis=0)                                # (shifts, S)
    both = (na[None] > 0) & (nb > 0)
    dot = np.einsum("rc,rsc->sc", A, Bs)
    cos = np.where(both, dot / np.where(both, na[None] * nb, 1.0), 0.0)
    count = both.sum(axis=1)
    d = np.where(count >= 3, 1.0 - cos.sum(axis=1) / np.maximum(count, 1), 2.0)
    s = int(np.argmin(d))
    return float(d[s]), s


# -- loop closure and the graph ------------------------------------------------------------

@dataclass
class Closure3d:
    """A loop-closure candidate between keyframes a (later) and b, and its verdict."""

    a: int
    b: int                  # keyframe indices, a later
    T: F64                  # pose of a in b's frame
    fitness: float
    rmse: float
    accepted: bool
    reason: str
    source: str             # "distance" or "descriptor"


@dataclass
class Slam3dResult:
    """The 3D SLAM run: the odometry, the optimised keyframes, a pose per frame, every
    closure candidate and the graph."""

    odometry: Odometry3d
    kf_poses: F64                      # optimised keyframe poses (K, 4, 4)
    poses: F64                         # every frame (F, 4, 4)
    closures: list[Closure3d]
    graph: PoseGraph
    final_error: float
    times: dict[str, float] = field(default_factory=dict)


def _submap(odo: Odometry3d, K: F64, b: int, n: int) -> F64:
    """The clouds of keyframe b and its n neighbours on each side, in b's frame."""
    lo, hi = max(0, b - n), min(len(K), b + n + 1)
    Tb = se3_inv(K[b])
    parts = []
    for q in range(lo, hi):
        T = Tb @ K[q]
        parts.append(odo.clouds[q] @ T[:3, :3].T + T[:3, 3])
    return np.vstack(parts)


Candidate = tuple[int, F64, str]        # keyframe b, the initial relative pose, found by


def find_loops(odo: Odometry3d, cfg: Lidar3dConfig, progress: Progress = no_progress
               ) -> list[Closure3d]:
    """Candidates by distance (within the accumulated uncertainty of the odometry) and by
    scan context; each verified by GICP onto the candidate's submap. Bar: the keyframes
    searched from, with the candidates verified and the closures accepted."""
    lc = cfg.loop
    K = odo.poses[odo.keyframes]
    p = K[:, :3, 3]
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    dist = np.r_[0.0, np.cumsum(steps)]
    desc = [scan_context(c, lc.rings, lc.sectors, lc.descriptor_range) for c in odo.clouds]
    ring_key = np.array([d.mean(axis=1) for d in desc])
    rcfg = RegisterConfig(voxels=lc.voxels, max_correspondence=lc.max_correspondence)
    out: list[Closure3d] = []
    tree = cKDTree(p)
    with progress("loop candidates", len(K)) as tick:
        for a in range(len(K)):
            older = dist[a] - dist >= lc.min_separation
            older[a:] = False
            if older.any():
                cands = _distance_candidates(a, K, dist, older, tree, lc)
                cands += _descriptor_candidates(a, desc, ring_key, older, lc, cands)
                for b, init, src in cands:
                    gate = lc.search_radius + 3 * lc.drift * (dist[a] - dist[b])
                    c = _verify(odo, K, a, b, init, src, rcfg, lc, se3_inv(K[b]) @ K[a], gate)
                    out.append(c)
                    if c.accepted:
                        break
            tick(1, candidates=len(out), closures=sum(c.accepted for c in out))
    return out


def _distance_candidates(a: int, K: F64, dist: F64, older: NDArray[np.bool_], tree: cKDTree,
                         lc: Loop3dConfig) -> list[Candidate]:
    """The nearest older keyframe within the search radius grown by the drift along the
    path since it, at the odometry's relative pose (none when no keyframe is that near)."""
    p = K[:, :3, 3]
    near = [b for b in tree.query_ball_point(p[a], lc.search_radius + 3 * lc.drift *
                                             dist[a]) if older[b]]
    if not near:
        return []
    gap = np.linalg.norm(p[near] - p[a], axis=1)
    radius = lc.search_radius + 3 * lc.drift * (dist[a] - dist[near])
    ok = [b for b, g, r in zip(near, gap, radius) if g <= r]
    if not ok:
        return []
    b = min(ok, key=lambda q: np.linalg.norm(p[q] - p[a]))
    return [(b, se3_inv(K[b]) @ K[a], "distance")]


def _descriptor_candidates(a: int, desc: list[F64], ring_key: F64, older: NDArray[np.bool_],
                           lc: Loop3dConfig, taken: list[Candidate]) -> list[Candidate]:
    """The place descriptor's candidate: among the five older keyframes of nearest ring
    key, the one of least scan-context distance, at the yaw of its best column shift, when
    that distance is small enough and the keyframe is not a candidate already."""
    idx = np.nonzero(older)[0]
    kk = min(5, len(idx))
    order = idx[np.argsort(np.linalg.norm(ring_key[idx] - ring_key[a], axis=1))[:kk]]
    best = min(((context_distance(desc[a], desc[b]), b) for b in order),
               key=lambda e: e[0][0])
    (dd, shift), b = best
    if dd > lc.max_descriptor_distance or any(c[0] == b for c in taken):
        return []
    yaw = -2 * np.pi * shift / lc.sectors
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    return [(int(b), T, "descriptor")]


def _verify(odo: Odometry3d, K: F64, a: int, b: int, init: F64, src: str,
            rcfg: RegisterConfig, lc: Loop3dConfig, estimate: F64, gate: float) -> Closure3d:
    """GICP of keyframe a onto b's submap from ``init``; accepted when it fits (fitness,
    RMSE) and moves a by no more than ``gate`` from the odometry's ``estimate``."""
    target = _submap(odo, K, b, lc.submap)
    try:
        r = register(odo.clouds[a], target, rcfg, init)
    except Exception as err:  # noqa: BLE001 - a failed match is a rejected candidate
        return Closure3d(a, b, init, 0.0, np.inf, False, f"registration failed: {err}", src)
    ok, reason = True, "accepted"
    if r.fitness < lc.min_fitness:
        ok, reason = False, f"fitness {r.fitness:.2f} < {lc.min_fitness}"
    elif r.inlier_rmse > lc.max_rmse:
        ok, reason = False, f"rmse {r.inlier_rmse:.3f} > {lc.max_rmse}"
    else:
        jump = float(np.linalg.norm((se3_inv(estimate) @ r.T)[:3, 3]))
        if jump > gate:
            ok, reason = False, (f"moves the keyframe {jump:.2f} m, beyond the odometry's "
                                 f"uncertainty ({gate:.2f} m)")
    return Closure3d(a, b, r.T, r.fitness, r.inlier_rmse, ok, reason, src)


def _edge_info(sig_t: float, sig_r: float) -> F64:
    """A loop edge's information from its translation and rotation std."""
    return np.diag([1 / sig_r ** 2] * 3 + [1 / sig_t ** 2] * 3)   # GTSAM: rotation first


def odometry_information(odo: Odometry3d, rel: F64, cfg: Lidar3dConfig,
                         progress: Progress = no_progress) -> F64:
    """Information of each odometry edge: the geometry's own (open3d's information matrix
    of the pair of keyframe clouds at the odometry's relative pose, point noise
    `point_sigma`), which is weak along a plain corridor where scan matching slides, plus
    the per-metre floor of `odometry_sigma` in covariance."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    st, sr = cfg.odometry_sigma
    out = np.zeros((len(rel), 6, 6))
    pcs = []
    for c in odo.clouds:
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(c)
        pcs.append(pc)
    with progress("odometry edges", len(rel)) as tick:
        for k in range(len(rel)):
            d = float(np.linalg.norm(rel[k, :3, 3])) + 0.1
            floor = np.diag([(sr * d) ** 2] * 3 + [(st * d) ** 2] * 3)
            G = np.asarray(reg.get_information_matrix_from_point_clouds(
                pcs[k + 1], pcs[k], cfg.point_pairing, rel[k])) / cfg.point_sigma ** 2
            cov = np.linalg.pinv(G + 1e-9 * np.eye(6)) + floor
            out[k] = np.linalg.inv(0.5 * (cov + cov.T))
            tick(1)
    return out


def run_slam3d(frames: list[F64], times: list[F64] | None, cfg: Lidar3dConfig,
               progress: Progress = no_progress) -> Slam3dResult:
    """kiss-icp odometry, loop closures, the SE(3) graph of the keyframes (optimised when a
    closure was accepted), and every frame's pose corrected with its keyframe's."""
    set_open3d_threads(cfg.kiss.threads)
    odo = lidar_odometry(frames, times, cfg, progress)
    t1 = time.perf_counter()
    closures = find_loops(odo, cfg, progress)
    t2 = time.perf_counter()
    K = odo.poses[odo.keyframes]
    rel = se3_inv(K[:-1]) @ K[1:]
    g = _keyframe_graph(K, rel, odometry_information(odo, rel, cfg, progress), closures, cfg)
    final_error = 0.0
    kf_poses = K.copy()
    if any(c.accepted for c in closures):
        res = optimize(g, cfg.backend, progress)
        g = res.graph
        kf_poses[:, :3, :3], kf_poses[:, :3, 3] = g.R, g.t
        final_error = res.final_error
    t3 = time.perf_counter()
    # every frame: its keyframe's correction applied to its odometry pose
    F = len(odo.poses)
    owner = np.searchsorted(odo.keyframes, np.arange(F), side="right") - 1
    corr = kf_poses @ se3_inv(K)
    poses = corr[owner] @ odo.poses
    return Slam3dResult(odo, kf_poses, poses, closures, g, final_error,
                        {"odometry_s": odo.time_s, "loop_closure_s": t2 - t1,
                         "back_end_s": t3 - t2})


def _keyframe_graph(K: F64, rel: F64, odo_info: F64, closures: list[Closure3d],
                    cfg: Lidar3dConfig) -> PoseGraph:
    """The keyframes' SE(3) graph: the odometry chain and the accepted closures."""
    n = len(K)
    acc = [c for c in closures if c.accepted]
    i = np.r_[np.arange(n - 1), [c.b for c in acc]].astype(np.int64)
    j = np.r_[np.arange(1, n), [c.a for c in acc]].astype(np.int64)
    Z = np.concatenate([rel] + [c.T[None] for c in acc]) if acc else rel
    info = list(odo_info) + [_edge_info(*cfg.loop.sigma) for _ in acc]
    return PoseGraph(3, np.arange(n), R=K[:, :3, :3].copy(), t=K[:, :3, 3].copy(), i=i, j=j,
                     zR=Z[:, :3, :3].copy(), zt=Z[:, :3, 3].copy(), info=np.array(info))


def transform_poses(M: F64, P: F64) -> F64:
    """Sensor poses P (in the first sensor frame) as base_link poses in the first base_link
    frame, for the mounting M = T_base_sensor: M · P · M⁻¹."""
    return M @ P @ np.linalg.inv(M)


def map_points(clouds: list[F64], kf_base: F64, M: F64) -> F64:
    """Every keyframe cloud (sensor frame) in the map frame, for base_link keyframe poses
    ``kf_base`` and the mounting M = T_base_sensor."""
    return np.vstack([c @ (Kb @ M)[:3, :3].T + (Kb @ M)[:3, 3]
                      for c, Kb in zip(clouds, kf_base)])


def obstacle_scans(clouds: list[F64], kf_base: F64, M: F64, band: tuple[float, float]
                   ) -> tuple[F64, list[F64]]:
    """A 2D laser's view of the 3D keyframes: the planar base_link poses (K, 3) and, per
    keyframe, the x, y (base_link) of its points whose height in the map lies in band."""
    lo, hi = band
    pts = []
    for c, Kb in zip(clouds, kf_base):
        q = c @ M[:3, :3].T + M[:3, 3]                 # base_link frame
        z = q @ Kb[2, :3] + Kb[2, 3]                    # height in the map
        pts.append(q[(z >= lo) & (z <= hi), :2])
    poses = np.column_stack([kf_base[:, 0, 3], kf_base[:, 1, 3],
                             np.arctan2(kf_base[:, 1, 0], kf_base[:, 0, 0])])
    return poses, pts


def thin_cloud(points: F64, voxel: float) -> F64:
    """The points thinned to one per voxel by open3d (its voxel_down_sample: the mean of
    each voxel's points)."""
    import open3d as o3d  # lazily: it takes a second to import

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    return np.asarray(pc.voxel_down_sample(voxel).points, np.float64)


def _aligned_rmse(est: F64, ref: F64) -> float:
    return rmse(umeyama(est, ref).apply(est) - ref)


def slam3d_truth_metrics(res: Slam3dResult, base: F64, odo_base: F64, ref: F64
                         ) -> dict[str, float]:
    """ATE (SE(3)-aligned, as evo's APE with --align) of the SLAM and of kiss-icp's
    odometry alone, the same anchored at the first pose, and the drift the loop closures
    found: the odometry's error on each accepted closure's relative pose, before and
    after the graph."""
    out = {"ate_rmse_m": _aligned_rmse(base[:, :3, 3], ref[:, :3, 3]),
           "ate_rmse_odometry_m": _aligned_rmse(odo_base[:, :3, 3], ref[:, :3, 3]),
           "ate_rmse_anchored_m": rmse(base[:, :3, 3] - ref[:, :3, 3]),
           "ate_rmse_anchored_odometry_m": rmse(odo_base[:, :3, 3] - ref[:, :3, 3])}
    kf = res.odometry.keyframes
    acc = [c for c in res.closures if c.accepted]
    if acc:
        a = np.array([kf[c.a] for c in acc])
        b = np.array([kf[c.b] for c in acc])
        truth = se3_inv(ref[b]) @ ref[a]

        def err(P: F64) -> float:
            return float(np.mean(np.linalg.norm((se3_inv(truth) @ (se3_inv(P[b]) @ P[a]))[:, :3, 3],
                                                axis=1)))
        out["loop_drift_before_m"] = err(odo_base)
        out["loop_drift_after_m"] = err(base)
    return out
