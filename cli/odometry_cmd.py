"""`loctool odometry LOG -o OUT [--fuse imu]`."""

from __future__ import annotations

from pathlib import Path

import click

from loctool.formats import ReadOptions, load_dataset
from loctool.pipeline.odometry import odometry as run_odometry
from loctool.pipeline.sensors import mount_of
from loctool.pipeline.stages import OdometryStage

from .common import progress, resolve_config, run_folder, stage_options, write


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--fuse", type=click.Choice(["none", "imu"]), default=None,
              help="Fuse the IMU (gyro yaw rate in 2D, or full orientation in 3D).")
@click.option("--ground-truth", "ground_truth", type=click.Path(exists=True, dir_okay=False,
              path_type=Path), help="TUM trajectory file to use as ground truth.")
@stage_options
def odometry(log_path: Path, fuse: str | None, ground_truth: Path | None,
             configs: tuple[Path, ...], overrides: tuple[str, ...], out: Path, seed: int,
             force: bool) -> None:
    """Dead reckoning with the chapter's error model (covariance propagation)."""
    extra = (f"odometry.fuse={fuse}",) if fuse else ()
    cfg = resolve_config(OdometryStage, configs, overrides + extra)
    inputs = [log_path] + ([ground_truth] if ground_truth else [])
    with run_folder(out, "odometry", cfg, inputs=inputs, seed=seed, force=force) as rf:
        with progress("reading", 1) as bar:
            ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot, ground_truth))
            bar(1)
        imu = ds.get("imu") if cfg.odometry.fuse == "imu" else None
        mount = None if imu is None else mount_of(ds, cfg.robot, cfg.robot.imu, imu.frame_id)
        write(rf, run_odometry(ds, cfg.odometry, cfg.robot,
                               None if mount is None else mount.rotation))
