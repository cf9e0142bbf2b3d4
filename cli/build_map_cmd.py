"""`loctool build-map LOG --type lines --poses TRAJ.tum|ground_truth|odometry -o OUT`."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np
from loctool.formats import ReadOptions, load_dataset
from loctool.formats.maps import write_line_map
from loctool.formats.plots import plot_line_map
from loctool.formats.trajectory import read_tum
from loctool.pipeline.errors import DataError
from loctool.pipeline.geometry import sensor_poses
from loctool.pipeline.linemap import build_line_map
from loctool.pipeline.lines import lines_of_scans
from loctool.pipeline.stages import BuildMapStage
from loctool.pipeline.streams import interpolate_poses
from scipy.spatial.transform import Rotation

from .common import echo, log, resolve_config, run_folder, stage_options
from .odometry_cmd import mount_of


def _poses(ds, poses: str, log_path: Path):
    if poses in ("ground_truth", "odometry"):
        s = ds.require(poses, f" (--poses {poses})")
        return np.array(s.stamps), np.array(s["position"]), np.array(s["orientation"])
    p = Path(poses)
    if not p.is_file():
        raise click.UsageError(f"--poses {poses!r}: not a TUM file, nor ground_truth/odometry")
    return read_tum(p)


@click.command("build-map")
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--type", "map_type", type=click.Choice(["grid", "lines"]), default="grid",
              show_default=True, help="grid: 2D laser SLAM (scan matching, loop closure, "
              "pose graph) to an occupancy grid; lines: a line-feature map from given poses.")
@click.option("--lidar", type=click.Choice(["auto", "2d", "3d"]), default="auto",
              show_default=True, help="grid maps: 2d from LaserScans, 3d from PointCloud2 "
              "(kiss-icp); auto: 3d when the log has point clouds and no laser scans.")
@click.option("--poses", default="ground_truth", show_default=True,
              help="Robot poses in the map frame: a TUM file, or the log's ground_truth or "
                   "odometry stream.")
@stage_options
def build_map(log_path: Path, map_type: str, lidar: str, poses: str, configs, overrides,
              out, seed, force) -> None:
    """Build a map from LOG.

    grid (default): offline SLAM; OUT gets map.pgm + map.yaml (ROS map_server), map.png,
    trajectory.tum (every scan), graph.g2o, loop_closures.csv, build_map.png, metrics.json;
    with --lidar 3d also map.ply and trajectory_kitti.txt. The map frame is the first
    base_link pose. lines: a line map from given --poses."""
    cfg = resolve_config(BuildMapStage, configs, overrides)
    inputs = [log_path] + ([Path(poses)] if Path(poses).is_file() else [])
    if map_type == "grid":
        from .build_map_lidar import build_lidar_map
        from .build_map_slam import build_grid_map

        with run_folder(out, "build-map", cfg, inputs=[log_path], seed=seed,
                        force=force) as rf:
            ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
            if lidar == "auto":
                lidar = "3d" if ds.get("pointcloud") is not None and \
                    ds.get("scan") is None else "2d"
                log.info("--lidar auto: %s", lidar)
            if lidar == "3d":
                build_lidar_map(rf, ds, log_path, cfg)
            else:
                build_grid_map(rf, log_path, cfg, ds)
        return
    with run_folder(out, "build-map", cfg, inputs=inputs, seed=seed, force=force) as rf:
        ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
        scans = ds.require("scan")
        st, pos, quat = _poses(ds, poses, log_path)
        a = interpolate_poses(st, pos, quat, np.array(scans.stamps),
                              int(cfg.ingest.max_interpolation_gap_s * 1e9))
        if not a.valid.any():
            raise DataError(f"no scan of {log_path} lies inside the poses' time range "
                            f"({poses}); check the clocks and --poses")
        if (~a.valid).any():
            log.warning("%d scan(s) outside the poses' range or across a gap were skipped",
                        int((~a.valid).sum()))
        mount = mount_of(ds, cfg.robot, cfg.robot.laser, scans.frame_id)
        yaw = Rotation.from_quat(a.orientation).as_euler("ZYX")[:, 0]
        m_yaw = Rotation.from_quat(mount.rotation).as_euler("ZYX")[0]
        sensor = sensor_poses(np.column_stack([a.position[:, :2], yaw]),
                              float(mount.translation[0]), float(mount.translation[1]), m_yaw)
        L = lines_of_scans(scans, cfg.lines, np.random.default_rng(seed))
        keep = a.valid[L.scan]
        from loctool.pipeline.lines import Lines

        L = Lines(*(getattr(L, f)[keep] for f in ("scan", "alpha", "r", "cov", "p0", "p1",
                                                    "n_points")))
        ranges = []
        for k in range(len(scans)):
            sc = scans.scan(k)
            ranges.append((sc.angles, np.asarray(sc.ranges, float)))
        valid_idx = np.nonzero(a.valid)[0]
        sel = np.isin(L.scan, valid_idx)
        m, cred = build_line_map(L, sensor, ranges, cfg.linemap)
        keep_f = cred >= cfg.linemap.min_credibility
        from loctool.pipeline.linemap import LineMap

        kept = LineMap(m.alpha[keep_f], m.r[keep_f], m.cov[keep_f], m.p0[keep_f], m.p1[keep_f],
                       m.n_s[keep_f], m.n_u[keep_f])
        write_line_map(rf.path("map_lines.yaml"), kept, cred[keep_f])
        plot_line_map(rf.path("map_lines.png"), kept.p0, kept.p1, cred[keep_f],
                      a.position[a.valid, :2])
        rf.metrics.update(type=map_type, poses=poses, scans=len(scans),
                          scans_used=int(a.valid.sum()), lines_observed=int(sel.sum()),
                          features=len(kept), features_dropped=int((~keep_f).sum()),
                          mean_credibility=float(cred[keep_f].mean()) if keep_f.any() else None)
    echo(f"line map: {len(kept)} features ({int((~keep_f).sum())} dropped below credibility "
         f"{cfg.linemap.min_credibility}); {out}/map_lines.yaml")
