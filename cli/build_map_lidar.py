"""`loctool build-map LOG --lidar 3d -o OUT`: kiss-icp odometry, loop closure, SE(3) graph,
map.ply and a 2D occupancy projection."""

from __future__ import annotations

import csv
import dataclasses
import time

import numpy as np
from loctool.formats.clouds import write_ply
from loctool.formats.dataset import cloud_frames
from loctool.formats.graphio import write_graph
from loctool.formats.gridmap import save_map_png, write_grid_map
from loctool.formats.plots import plot_slam
from loctool.formats.trajectory import write_kitti, write_tum
from loctool.pipeline.errors import DataError
from loctool.pipeline.geometry import pose_matrices, se3_inv
from loctool.pipeline.lidar3d import (
    map_points,
    obstacle_scans,
    run_slam3d,
    slam3d_truth_metrics,
    transform_poses,
)
from loctool.pipeline.slam2d import occupancy_grid
from loctool.pipeline.streams import TfBuffer, interpolate_poses
from scipy.spatial.transform import Rotation

from .common import echo, log, progress


def lidar_mount(ds, cfg, frame: str) -> np.ndarray:
    """T_base_lidar from /tf_static, else identity (logged)."""
    tf = TfBuffer(ds.streams.get("tf"), ds.frames)
    m = tf.lookup_static(cfg.robot.base_frame, frame) if frame else None
    if m is None:
        log.warning("no static transform %s -> %s in the log: the LiDAR is taken to be at "
                    "base_link", cfg.robot.base_frame, frame or "(no frame id)")
        return np.eye(4)
    log.info("mounting of %s: t=%s", frame, np.round(m[0], 4).tolist())
    return pose_matrices(m[0], m[1])[0]


def truth_base_poses(ds, stamps: np.ndarray) -> np.ndarray | None:
    """The ground truth at the stamps as 4 × 4 base_link poses from its first (the map
    frame), or None without ground truth."""
    gt = ds.get("ground_truth")
    if gt is None or len(gt) < 2:
        return None
    a = interpolate_poses(np.array(gt.stamps), np.array(gt["position"]),
                          np.array(gt["orientation"]), stamps, 10**9)
    T = pose_matrices(a.position, a.orientation)
    return se3_inv(T[0]) @ T


def build_lidar_map(rf, ds, log_path, cfg) -> None:
    lc = cfg.lidar3d
    t0 = time.perf_counter()
    pc = ds.get("pointcloud")
    if pc is None or len(pc) < 2:
        raise DataError(f"{log_path}: --lidar 3d needs a sensor_msgs/PointCloud2 topic with "
                        "at least two clouds (set ingest.topics.pointcloud)")
    frames, times, tname = cloud_frames(pc)
    stamps = np.array(pc.stamps, np.int64)
    M = lidar_mount(ds, cfg, pc.frame_id)
    t_load = time.perf_counter() - t0
    log.info("%d clouds from %s (per-point time: %s); kiss-icp", len(frames), log_path,
             tname or "none")
    with progress("lidar odometry", len(frames)) as bar:
        res = run_slam3d(frames, times, lc, bar)
    t1 = time.perf_counter()
    # base_link in the map frame (the first base_link pose)
    base = transform_poses(M, res.poses)
    kbase = transform_poses(M, res.kf_poses)
    write_tum(rf.path("trajectory.tum"), stamps, base[:, :3, 3],
              Rotation.from_matrix(base[:, :3, :3]).as_quat())
    write_kitti(rf.path("trajectory_kitti.txt"), base)
    # the map: keyframe clouds in the map frame, voxel-thinned by open3d
    n_map = write_ply(rf.path("map.ply"), map_points(res.odometry.clouds, kbase, M),
                      lc.map_voxel)
    # 2D projection: the obstacle band's points, ray cast from the sensor
    poses2, pts2 = obstacle_scans(res.odometry.clouds, kbase, M, lc.obstacle_band)
    gcfg = dataclasses.replace(cfg.slam, resolution=lc.grid_resolution)
    grid, _ = occupancy_grid(poses2, pts2, gcfg, sensor_xy=(M[0, 3], M[1, 3]))
    write_grid_map(rf.path("map.yaml"), grid, "map.pgm")
    save_map_png(rf.path("map.png"), grid)
    write_graph(rf.path("graph.g2o"), res.graph)
    kst = stamps[res.odometry.keyframes]
    with open(rf.path("loop_closures.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["stamp_a_ns", "stamp_b_ns", "x", "y", "z", "qx", "qy", "qz", "qw",
                    "fitness", "rmse_m", "found_by", "accepted", "reason"])
        for c in res.closures:
            q = Rotation.from_matrix(c.T[:3, :3]).as_quat()
            w.writerow([int(kst[c.a]), int(kst[c.b]), *(f"{v:.6f}" for v in c.T[:3, 3]),
                        *(f"{v:.8f}" for v in q), f"{c.fitness:.3f}", f"{c.rmse:.4f}",
                        c.source, int(c.accepted), c.reason])
    acc = [c for c in res.closures if c.accepted]
    m = {"type": "lidar3d", "frames": len(frames), "keyframes": int(len(kst)),
         "deskew": bool(tname) and lc.kiss.deskew, "voxel_size_m": res.odometry.voxel_size,
         "odometry_fps": len(frames) / max(res.odometry.time_s, 1e-9),
         "closures_accepted": len(acc), "closures_rejected": len(res.closures) - len(acc),
         "closures_by_descriptor": sum(c.source == "descriptor" for c in acc),
         "final_graph_error": res.final_error, "map_points": n_map,
         "time_s": {"load": t_load, **res.times, "outputs": time.perf_counter() - t1},
         "map": {"resolution": grid.resolution, "width": grid.shape[1],
                 "height": grid.shape[0]}}
    truth_xy = None
    ref = truth_base_poses(ds, stamps)
    if ref is not None:
        m.update(slam3d_truth_metrics(res, base, transform_poses(M, res.odometry.poses), ref))
        truth_xy = ref[:, :2, 3]
    rf.metrics.update(m)
    plot_slam(rf.path("build_map.png"), grid, base[:, :2, 3],
              np.array([[kbase[c.a, 0, 3], kbase[c.a, 1, 3], kbase[c.b, 0, 3],
                         kbase[c.b, 1, 3]] for c in acc]).reshape(-1, 4), truth_xy,
              f"{log_path.name}: {len(kst)} keyframes, {len(acc)} closures (3D LiDAR)")
    line = (f"3D map of {n_map} points, {len(kst)} keyframes, {len(acc)} loop closures, "
            f"odometry {m['odometry_fps']:.0f} frames/s")
    if "ate_rmse_m" in m:
        line += (f", ATE {m['ate_rmse_m']:.3f} m (odometry alone "
                 f"{m['ate_rmse_odometry_m']:.3f} m)")
    echo(line + f"; {rf.out}/map.ply")
