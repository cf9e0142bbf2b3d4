"""`loctool build-map` as library calls: each map type is one runner returning a StageResult.

- :func:`build_grid_map`: offline 2D laser SLAM (``pipeline.slam2d``) to an occupancy grid;
- :func:`build_lidar_map`: 3D LiDAR SLAM (``pipeline.lidar3d``, kiss-icp) to a point map and
  its 2D occupancy projection;
- :func:`build_line_map`: a line-feature map (``pipeline.linemap``) from given poses.

Each is a short list of named steps; the run folder's files are written from the result by
``loctool.formats.results``. The map frame is the first base_link pose (2D SLAM: or the
ground truth's frame with ``slam.anchor: ground_truth``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import PurePath
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from . import linemap
from .errors import DataError, UsageError
from .geometry import quat_to_yaw, sensor_poses
from .gridmap import OccupancyGrid
from .lidar3d import (
    Closure3d,
    Slam3dResult,
    cloud_frames,
    map_points,
    obstacle_scans,
    run_slam3d,
    slam3d_truth_metrics,
    thin_cloud,
    transform_poses,
)
from .lines import Lines, lines_of_scans
from .posegraph import se2_between, se2_compose
from .progress import Progress, no_progress
from .results import (
    Figure,
    LineMapArtefact,
    PointMap,
    Segments,
    StageResult,
    Table,
    Trajectory,
)
from .sensors import lidar_mount, planar_mount, scan_motion, truth_at, truth_base_poses
from .slam2d import (
    SlamResult,
    map_quality,
    occupancy_grid,
    run_slam,
    slam_truth_metrics,
    stream_scan_points,
)
from .stages import BuildMapStage
from .streams import Dataset, interpolate_poses

F64 = NDArray[np.float64]
log = logging.getLogger("loctool")

#: the log streams `--poses` may name instead of a trajectory file
POSE_STREAMS = ("ground_truth", "odometry")


def choose_lidar(ds: Dataset, lidar: str) -> str:
    """The SLAM a grid map is built with: ``2d`` from LaserScans, ``3d`` from PointCloud2;
    ``auto`` takes 3d when the log has point clouds and no laser scans."""
    if lidar != "auto":
        return lidar
    chosen = "3d" if ds.get("pointcloud") is not None and ds.get("scan") is None else "2d"
    log.info("--lidar auto: %s", chosen)
    return chosen


def _log_name(ds: Dataset) -> str:
    """The log's file name, for figure titles."""
    return PurePath(ds.source).name


# -- 2D laser SLAM ------------------------------------------------------------------------

def build_grid_map(ds: Dataset, cfg: BuildMapStage, progress: Progress = no_progress
                   ) -> StageResult:
    """Offline 2D SLAM over the log's scans (inside the odometry's time range): scan points,
    SLAM, the map frame, the occupancy grid from the keyframes, and the loop closures,
    map quality and (with ground truth) accuracy."""
    t0 = time.perf_counter()
    motion = scan_motion(ds, cfg.robot, cfg.odometry.source)
    truth = truth_at(ds, motion.stamps)
    anchor = _map_anchor(ds, cfg, truth)           # refused before the SLAM, not after
    mount = planar_mount(ds, cfg.robot, motion.scans)
    points = stream_scan_points(motion.scans, motion.index, mount, cfg.slam)
    t_load = time.perf_counter() - t0
    slam = run_slam(motion.deltas, points, cfg.slam, progress)
    t1 = time.perf_counter()
    poses, kf_poses = se2_compose(anchor, slam.poses), se2_compose(anchor, slam.kf_poses)
    kf_scan_poses = poses[slam.keyframes]
    kf_points = [points[k] for k in slam.keyframes]
    grid, _ = occupancy_grid(kf_scan_poses, kf_points, cfg.slam, sensor_xy=mount[:2],
                             progress=progress)
    metrics = _grid_metrics(slam, grid, len(points),
                            {"load": t_load, **slam.times, "map": time.perf_counter() - t1})
    metrics.update(map_quality(grid, kf_scan_poses, kf_points))
    truth_xy = None
    if truth is not None:
        # the SLAM frame is the first pose's: compare in the truth's frame from its start
        metrics.update(slam_truth_metrics(slam, motion.deltas, truth))
        truth_xy = se2_compose(anchor, se2_between(truth[0], truth))[:, :2]
    metrics["map_frame"] = cfg.slam.anchor
    return _grid_result(ds, slam, motion.stamps, poses, kf_poses, grid, metrics, truth_xy)


def _grid_result(ds: Dataset, slam: SlamResult, stamps: NDArray[np.int64], poses: F64,
                 kf_poses: F64, grid: OccupancyGrid, metrics: dict[str, Any],
                 truth_xy: F64 | None) -> StageResult:
    """The 2D run's artefacts: a pose per scan, the grid, the keyframes' graph (at their
    optimised poses in the map frame), the loop closures (table, figure and markers)."""
    graph = slam.graph.copy()
    graph.poses = kf_poses
    accepted = [c for c in slam.closures if c.accepted]
    a = np.array([c.a for c in accepted], np.int64)
    b = np.array([c.b for c in accepted], np.int64)
    title = f"{_log_name(ds)}: {len(slam.keyframes)} keyframes, {len(accepted)} closures"
    return StageResult(
        metrics, _grid_summary(grid, slam, metrics),
        trajectory=Trajectory.planar(stamps, poses), grid=grid, graph=graph,
        tables={"loop_closures.csv": _closure_table(slam, stamps)},
        figures={"build_map.png": Figure("slam", {
            "grid": grid, "traj_xy": poses[:, :2],
            "closures": np.hstack([kf_poses[a, :2], kf_poses[b, :2]]), "truth_xy": truth_xy,
            "title": title})},
        # the closures between the keyframe scans' trajectory positions
        markers={"/loop_closures": Segments(np.hstack([poses[slam.keyframes[a], :2],
                                                       poses[slam.keyframes[b], :2]]))},
        notes=[f"{len(stamps)} scans from {ds.source}; {len(slam.keyframes)} keyframes"])


def _map_anchor(ds: Dataset, cfg: BuildMapStage, truth: F64 | None) -> F64:
    """The map frame's pose of the first scan: the origin, or the truth's first pose with
    slam.anchor ground_truth (the map frame becomes the truth's)."""
    if cfg.slam.anchor != "ground_truth":
        return np.zeros(3)
    if truth is None:
        raise DataError(f"{ds.source}: slam.anchor is ground_truth but the log has no "
                        "ground-truth stream; use slam.anchor=first_scan")
    return truth[0]


def _grid_metrics(slam: SlamResult, grid: OccupancyGrid, scans: int,
                  times: dict[str, float]) -> dict[str, Any]:
    """The SLAM run's counts, errors and times, and the map's size."""
    accepted = sum(c.accepted for c in slam.closures)
    return {"type": "grid", "scans": int(scans), "keyframes": int(len(slam.keyframes)),
            "front_end_failures": slam.front_failures,
            "uncertainty_scale": slam.uncertainty_scale,
            "closures_accepted": accepted, "closures_rejected": len(slam.closures) - accepted,
            "final_graph_error": slam.final_error, "time_s": times,
            "scans_per_second": scans / max(sum(slam.times.values()), 1e-9),
            "map": _map_size(grid)}


def _map_size(grid: OccupancyGrid) -> dict[str, Any]:
    return {"resolution": grid.resolution, "width": grid.shape[1], "height": grid.shape[0]}


def _grid_summary(grid: OccupancyGrid, slam: SlamResult, m: dict[str, Any]) -> str:
    line = (f"map {grid.shape[1]}x{grid.shape[0]} at {grid.resolution} m from "
            f"{len(slam.keyframes)} keyframes, {m['closures_accepted']} loop closures")
    if "ate_rmse_m" in m:
        line += f", ATE {m['ate_rmse_m']:.3f} m (odometry {m['ate_rmse_odometry_m']:.3f} m)"
    return line


def _closure_table(slam: SlamResult, stamps: NDArray[np.int64]) -> Table:
    """loop_closures.csv: every candidate, its keyframes' scan stamps, the matched relative
    pose (a in b's frame), the fit and the verdict."""
    cl = slam.closures
    kst = stamps[slam.keyframes]
    rel = np.array([c.rel for c in cl], float).reshape(-1, 3)
    return Table({"stamp_a_ns": kst[[c.a for c in cl]], "stamp_b_ns": kst[[c.b for c in cl]],
                  "x": rel[:, 0], "y": rel[:, 1], "theta": rel[:, 2],
                  "inliers": [c.inliers for c in cl], "rmse_m": [c.rmse for c in cl],
                  "accepted": [int(c.accepted) for c in cl], "reason": [c.reason for c in cl]},
                 {"stamp_a_ns": "%d", "stamp_b_ns": "%d", "x": "%.6f", "y": "%.6f",
                  "theta": "%.6f", "inliers": "%.3f", "rmse_m": "%.4f", "accepted": "%d",
                  "reason": None}, crlf=True)


# -- 3D LiDAR SLAM ------------------------------------------------------------------------

def build_lidar_map(ds: Dataset, cfg: BuildMapStage, progress: Progress = no_progress
                    ) -> StageResult:
    """3D SLAM over the log's point clouds: kiss-icp odometry, loop closure and the SE(3)
    graph; the keyframe clouds as a thinned point map, their obstacle band as a 2D
    occupancy grid, base_link's trajectory (TUM and KITTI) and (with ground truth) its
    accuracy."""
    lc = cfg.lidar3d
    t0 = time.perf_counter()
    pc = ds.get("pointcloud")
    if pc is None or len(pc) < 2:
        raise DataError(f"{ds.source}: --lidar 3d needs a sensor_msgs/PointCloud2 topic with "
                        "at least two clouds (set ingest.topics.pointcloud)")
    frames, times, tname = cloud_frames(pc)
    stamps = np.asarray(pc.stamps, np.int64)
    M = lidar_mount(ds, cfg.robot, pc.frame_id)
    t_load = time.perf_counter() - t0
    slam = run_slam3d(frames, times, lc, progress)
    t1 = time.perf_counter()
    base = transform_poses(M, slam.poses)            # base_link in the map frame
    kbase = transform_poses(M, slam.kf_poses)
    cloud = thin_cloud(map_points(slam.odometry.clouds, kbase, M), lc.map_voxel)
    # 2D projection: the obstacle band's points, ray cast from the sensor
    poses2, pts2 = obstacle_scans(slam.odometry.clouds, kbase, M, lc.obstacle_band)
    grid, _ = occupancy_grid(poses2, pts2, dataclasses.replace(
        cfg.slam, resolution=lc.grid_resolution), sensor_xy=(M[0, 3], M[1, 3]),
        progress=progress)
    metrics = _lidar_metrics(slam, grid, len(frames), len(cloud),
                             bool(tname) and lc.kiss.deskew,
                             {"load": t_load, **slam.times,
                              "outputs": time.perf_counter() - t1})
    ref = truth_base_poses(ds, stamps)
    if ref is not None:
        metrics.update(slam3d_truth_metrics(slam, base, transform_poses(
            M, slam.odometry.poses), ref))
    return _lidar_result(ds, slam, stamps, base, kbase, cloud, grid, metrics,
                         None if ref is None else ref[:, :2, 3])


def _lidar_metrics(slam: Slam3dResult, grid: OccupancyGrid, frames: int, map_points: int,
                   deskew: bool, times: dict[str, float]) -> dict[str, Any]:
    """The 3D run's counts, rates, errors and times, and the projection's size."""
    acc = [c for c in slam.closures if c.accepted]
    return {"type": "lidar3d", "frames": frames, "keyframes": int(len(slam.odometry.keyframes)),
            "deskew": deskew, "voxel_size_m": slam.odometry.voxel_size,
            "odometry_fps": frames / max(slam.odometry.time_s, 1e-9),
            "closures_accepted": len(acc), "closures_rejected": len(slam.closures) - len(acc),
            "closures_by_descriptor": sum(c.source == "descriptor" for c in acc),
            "final_graph_error": slam.final_error, "map_points": map_points,
            "time_s": times, "map": _map_size(grid)}


def _lidar_result(ds: Dataset, slam: Slam3dResult, stamps: NDArray[np.int64], base: F64,
                  kbase: F64, cloud: F64, grid: OccupancyGrid, m: dict[str, Any],
                  truth_xy: F64 | None) -> StageResult:
    """The 3D run's artefacts: trajectory (TUM and KITTI), point map, grid, graph, the
    loop closures (table, figure and markers)."""
    kf = slam.odometry.keyframes
    acc = [c for c in slam.closures if c.accepted]
    a = np.array([c.a for c in acc], np.int64)
    b = np.array([c.b for c in acc], np.int64)
    line = (f"3D map of {m['map_points']} points, {len(kf)} keyframes, {len(acc)} loop "
            f"closures, odometry {m['odometry_fps']:.0f} frames/s")
    if "ate_rmse_m" in m:
        line += (f", ATE {m['ate_rmse_m']:.3f} m (odometry alone "
                 f"{m['ate_rmse_odometry_m']:.3f} m)")
    title = f"{_log_name(ds)}: {len(kf)} keyframes, {len(acc)} closures (3D LiDAR)"
    return StageResult(
        m, line, trajectory=Trajectory(stamps, base[:, :3, 3],
                                       Rotation.from_matrix(base[:, :3, :3]).as_quat(), base),
        kitti=True, grid=grid, graph=slam.graph, cloud=PointMap(cloud),
        tables={"loop_closures.csv": _closure_table_3d(slam.closures, stamps[kf])},
        figures={"build_map.png": Figure("slam", {
            "grid": grid, "traj_xy": base[:, :2, 3],
            "closures": np.hstack([kbase[a, :2, 3], kbase[b, :2, 3]]), "truth_xy": truth_xy,
            "title": title})},
        markers={"/loop_closures": Segments(np.hstack([base[kf[a], :2, 3],
                                                       base[kf[b], :2, 3]]))},
        notes=[f"{len(stamps)} clouds from {ds.source}; {len(kf)} keyframes"])


def _closure_table_3d(closures: list[Closure3d], kf_stamps: NDArray[np.int64]) -> Table:
    """loop_closures.csv of the 3D run: the relative pose as translation and quaternion."""
    T = np.array([c.T for c in closures], float).reshape(-1, 4, 4)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat() if len(T) else np.zeros((0, 4))
    cols: dict[str, Any] = {"stamp_a_ns": kf_stamps[[c.a for c in closures]],
                            "stamp_b_ns": kf_stamps[[c.b for c in closures]]}
    cols.update({k: T[:, i, 3] for i, k in enumerate("xyz")})
    cols.update({k: q[:, i] for i, k in enumerate(("qx", "qy", "qz", "qw"))})
    cols.update({"fitness": [c.fitness for c in closures], "rmse_m": [c.rmse for c in closures],
                 "found_by": [c.source for c in closures],
                 "accepted": [int(c.accepted) for c in closures],
                 "reason": [c.reason for c in closures]})
    fmts: dict[str, str | None] = {"stamp_a_ns": "%d", "stamp_b_ns": "%d", "x": "%.6f",
                                   "y": "%.6f", "z": "%.6f", "qx": "%.8f", "qy": "%.8f",
                                   "qz": "%.8f", "qw": "%.8f", "fitness": "%.3f",
                                   "rmse_m": "%.4f", "found_by": None, "accepted": "%d",
                                   "reason": None}
    return Table(cols, fmts, crlf=True)


# -- line maps ------------------------------------------------------------------------------

@dataclass(frozen=True)
class PoseSource:
    """Where a line map's robot poses come from: the log's stream ``label`` (ground_truth
    or odometry) when ``trajectory`` is None, else the trajectory read from the file
    ``label``."""

    label: str
    trajectory: Trajectory | None = None


def build_line_map(ds: Dataset, poses: PoseSource, cfg: BuildMapStage,
                   rng: np.random.Generator, progress: Progress = no_progress
                   ) -> StageResult:
    """A line-feature map from the log's scans at the given base_link poses (interpolated
    to each scan): the scans' lines fused into features, those below the credibility
    threshold dropped."""
    scans = ds.require("scan")
    track = _pose_track(ds, poses)
    a = interpolate_poses(track.stamps, track.positions, track.quaternions,
                          np.asarray(scans.stamps),
                          int(cfg.ingest.max_interpolation_gap_s * 1e9))
    if not a.valid.any():
        raise DataError(f"no scan of {ds.source} lies inside the poses' time range "
                        f"({poses.label}); check the clocks and --poses")
    warnings = []
    if (~a.valid).any():
        warnings.append(f"{int((~a.valid).sum())} scan(s) outside the poses' range or across "
                        "a gap were skipped")
    sensor = sensor_poses(np.column_stack([a.position[:, :2], quat_to_yaw(a.orientation)]),
                          *planar_mount(ds, cfg.robot, scans))
    lines = _select_lines(lines_of_scans(scans, cfg.lines, rng), a.valid)
    m, cred = linemap.build_line_map(lines, sensor, linemap.scan_beams(scans), cfg.linemap,
                                     progress)
    keep = cred >= cfg.linemap.min_credibility
    kept, kept_cred = m.select(keep), cred[keep]
    metrics = {"type": "lines", "poses": poses.label, "scans": len(scans),
               "scans_used": int(a.valid.sum()), "lines_observed": len(lines),
               "features": len(kept), "features_dropped": int((~keep).sum()),
               "mean_credibility": float(kept_cred.mean()) if keep.any() else None}
    return StageResult(
        metrics, f"line map: {len(kept)} features ({int((~keep).sum())} dropped below "
        f"credibility {cfg.linemap.min_credibility})",
        line_map=LineMapArtefact(kept, kept_cred),
        figures={"map_lines.png": Figure("line_map", {
            "p0": kept.p0, "p1": kept.p1, "credibility": kept_cred,
            "trajectory_xy": a.position[a.valid, :2]})},
        warnings=warnings)


def _pose_track(ds: Dataset, poses: PoseSource) -> Trajectory:
    """The poses as a trajectory: the given one, or the log's stream of that name."""
    if poses.trajectory is not None:
        return poses.trajectory
    if poses.label not in POSE_STREAMS:
        raise UsageError(f"--poses {poses.label!r}: not a TUM file, nor one of the log's "
                        f"streams {', '.join(POSE_STREAMS)}")
    s = ds.require(poses.label, f" (--poses {poses.label})")
    return Trajectory(np.asarray(s.stamps), np.asarray(s["position"]),
                      np.asarray(s["orientation"]))


def _select_lines(lines: Lines, valid_scan: NDArray[np.bool_]) -> Lines:
    """The lines of the scans that have a pose."""
    keep = valid_scan[lines.scan]
    return Lines(*(getattr(lines, f.name)[keep] for f in dataclasses.fields(Lines)))
