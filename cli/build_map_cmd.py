"""`loctool build-map LOG -o OUT`: a grid map by 2D or 3D SLAM, or a line map from given
poses (--type lines); the runners are ``loctool.pipeline.mapping``'s."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click
import numpy as np

from loctool.formats import ReadOptions, load_dataset
from loctool.formats.trajectory import read_tum
from loctool.pipeline.mapping import (
    POSE_STREAMS,
    PoseSource,
    build_grid_map,
    build_lidar_map,
    build_line_map,
    choose_lidar,
)
from loctool.pipeline.results import StageResult, Trajectory
from loctool.pipeline.stages import BuildMapStage
from loctool.pipeline.streams import Dataset

from .common import progress, resolve_config, run_folder, stage_options, write


def _pose_source(poses: str) -> PoseSource:
    """--poses: one of the log's pose streams, or a TUM file read here."""
    if poses in POSE_STREAMS:
        return PoseSource(poses)
    p = Path(poses)
    if not p.is_file():
        raise click.UsageError(f"--poses {poses!r}: not a TUM file, nor ground_truth/odometry")
    return PoseSource(poses, Trajectory(*read_tum(p)))


def _run(ds: Dataset, cfg: BuildMapStage, map_type: str, lidar: str, poses: str,
         seed: int) -> StageResult:
    """The runner the options choose, on the loaded log."""
    if map_type == "lines":
        return build_line_map(ds, _pose_source(poses), cfg, np.random.default_rng(seed),
                              progress)
    if choose_lidar(ds, lidar) == "3d":
        return build_lidar_map(ds, cfg, progress)
    return build_grid_map(ds, cfg, progress)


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
def build_map(log_path: Path, map_type: str, lidar: str, poses: str, configs: tuple[Path, ...],
              overrides: tuple[str, ...], out: Path, seed: int, force: bool) -> None:
    """Build a map from LOG.

    grid (default): offline SLAM; OUT gets map.pgm + map.yaml (ROS map_server), map.png,
    trajectory.tum (every scan), graph.g2o, loop_closures.csv, build_map.png, metrics.json;
    with --lidar 3d also map.ply and trajectory_kitti.txt. The map frame is the first
    base_link pose. lines: a line map from given --poses."""
    cfg = resolve_config(BuildMapStage, configs, overrides)
    inputs: list[Any] = [log_path]
    if map_type == "lines" and Path(poses).is_file():
        inputs.append(Path(poses))
    with run_folder(out, "build-map", cfg, inputs=inputs, seed=seed, force=force) as rf:
        ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
        write(rf, _run(ds, cfg, map_type, lidar, poses, seed))
