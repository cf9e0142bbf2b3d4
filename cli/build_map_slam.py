"""`loctool build-map LOG -o OUT` (--type grid, the default): offline 2D laser SLAM."""

from __future__ import annotations

import csv
import time

import numpy as np
from loctool.formats import ReadOptions, load_dataset
from loctool.formats.graphio import write_graph
from loctool.formats.gridmap import save_map_png, write_grid_map
from loctool.formats.plots import plot_slam
from loctool.formats.trajectory import write_tum
from loctool.pipeline.errors import DataError
from loctool.pipeline.geometry import yaw_to_quat
from loctool.pipeline.odometry import relative_motion
from loctool.pipeline.posegraph import se2_between, se2_compose
from loctool.pipeline.slam2d import (
    map_quality,
    occupancy_grid,
    run_slam,
    scan_points,
    slam_truth_metrics,
)

from .common import echo, log, progress


def build_grid_map(rf, log_path, cfg, ds=None) -> None:
    from .localize_cmd import _scans_in_odometry, _truth_fn
    from .odometry_cmd import planar_mount

    sc = cfg.slam
    t0 = time.perf_counter()
    if ds is None:
        ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
    scans, idx, stamps, inc = _scans_in_odometry(ds, cfg, log_path)
    deltas, _ = relative_motion(inc, stamps)
    mnt = planar_mount(ds, cfg.robot, scans)
    off = np.asarray(scans["offsets"])
    amin, ainc = np.asarray(scans["angle_min"]), np.asarray(scans["angle_increment"])
    rmax = np.asarray(scans["range_max"], float)
    R = scans["ranges"]
    pts = []
    for k in idx:
        r = np.asarray(R[off[k]:off[k + 1]], float)
        a = amin[k] + ainc[k] * np.arange(r.size)
        pts.append(scan_points(r, a, mnt, sc.range_min, min(sc.range_max, rmax[k] - 1e-3),
                               sc.voxel))
    t_load = time.perf_counter() - t0
    log.info("%d scans from %s; SLAM", len(pts), log_path)
    with progress("front end", len(pts)) as bar:
        res = run_slam(deltas, pts, sc, bar)
    t1 = time.perf_counter()
    truth = _truth_fn(ds)(stamps)
    anchor = np.zeros(3)
    if sc.anchor == "ground_truth":
        if truth is None:
            raise DataError(f"{log_path}: slam.anchor is ground_truth but the log has no "
                            "ground-truth stream; use slam.anchor=first_scan")
        anchor = truth[0]                   # the map frame becomes the truth's
    poses_out, kf_out = se2_compose(anchor, res.poses), se2_compose(anchor, res.kf_poses)
    kp = poses_out[res.keyframes]
    kpts = [pts[k] for k in res.keyframes]
    grid, _ = occupancy_grid(kp, kpts, sc, sensor_xy=(mnt[0], mnt[1]))
    t_map = time.perf_counter() - t1
    write_grid_map(rf.path("map.yaml"), grid, "map.pgm")
    save_map_png(rf.path("map.png"), grid)
    write_tum(rf.path("trajectory.tum"), stamps,
              np.column_stack([poses_out[:, :2], np.zeros(len(stamps))]),
              yaw_to_quat(poses_out[:, 2]))
    g = res.graph
    g.poses = kf_out
    write_graph(rf.path("graph.g2o"), g)
    with open(rf.path("loop_closures.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["stamp_a_ns", "stamp_b_ns", "x", "y", "theta", "inliers", "rmse_m",
                    "accepted", "reason"])
        for c in res.closures:
            w.writerow([int(stamps[res.keyframes[c.a]]), int(stamps[res.keyframes[c.b]]),
                        f"{c.rel[0]:.6f}", f"{c.rel[1]:.6f}", f"{c.rel[2]:.6f}",
                        f"{c.inliers:.3f}", f"{c.rmse:.4f}", int(c.accepted), c.reason])
    acc = [c for c in res.closures if c.accepted]
    m = {"type": "grid", "scans": int(len(pts)), "keyframes": int(len(res.keyframes)),
         "front_end_failures": res.front_failures,
         "uncertainty_scale": res.uncertainty_scale,
         "closures_accepted": len(acc), "closures_rejected": len(res.closures) - len(acc),
         "final_graph_error": res.final_error,
         "time_s": {"load": t_load, **res.times, "map": t_map},
         "scans_per_second": len(pts) / max(sum(res.times.values()), 1e-9),
         "map": {"resolution": grid.resolution, "width": grid.shape[1],
                 "height": grid.shape[0]}}
    m.update(map_quality(grid, kp, kpts))
    truth_xy = None
    if truth is not None:
        # the SLAM frame is the first pose's: compare in the truth's frame from its start
        m.update(slam_truth_metrics(res, deltas, truth))
        truth_xy = se2_compose(anchor, se2_between(truth[0], truth))[:, :2]
    m["map_frame"] = sc.anchor
    rf.metrics.update(m)
    plot_slam(rf.path("build_map.png"), grid, poses_out[:, :2],
              np.array([[kf_out[c.a, 0], kf_out[c.a, 1], kf_out[c.b, 0],
                         kf_out[c.b, 1]] for c in acc]).reshape(-1, 4), truth_xy,
              f"{log_path.name}: {len(res.keyframes)} keyframes, {len(acc)} closures")
    line = (f"map {grid.shape[1]}x{grid.shape[0]} at {grid.resolution} m from "
            f"{len(res.keyframes)} keyframes, {len(acc)} loop closures")
    if "ate_rmse_m" in m:
        line += f", ATE {m['ate_rmse_m']:.3f} m (odometry {m['ate_rmse_odometry_m']:.3f} m)"
    echo(line + f"; {rf.out}/map.yaml")


