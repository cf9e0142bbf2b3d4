"""`loctool odometry LOG -o OUT [--fuse imu]`."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np
from loctool.formats import ReadOptions, load_dataset
from loctool.formats.plots import plot_trajectory
from loctool.formats.trajectory import write_tum
from loctool.pipeline.odometry import compare_with_truth, dead_reckon, truth_in_odometry_frame
from loctool.pipeline.robot import Mount
from loctool.pipeline.stages import OdometryStage
from loctool.pipeline.streams import TfBuffer, sensor_mount

from .common import echo, log, progress, resolve_config, run_folder, stage_options


def mount_of(ds, robot, mount: Mount, frame: str):
    """The sensor's mounting, /tf_static first, then the robot profile; logged."""
    from loctool.pipeline.geometry import rpy_to_quat

    tf = TfBuffer(ds.streams.get("tf"), ds.frames)
    m = sensor_mount(tf, robot.base_frame, frame or mount.frame_id, (mount.x, mount.y, mount.z),
                     rpy_to_quat(mount.roll, mount.pitch, mount.yaw))
    log.info("mounting of %s: from %s (t=%s, q=%s)", frame or mount.frame_id, m.source,
             np.round(m.translation, 4).tolist(), np.round(m.rotation, 4).tolist())
    return m


def planar_mount(ds, robot, scans) -> tuple[float, float, float]:
    """The laser's planar mounting (x, y, yaw) in base_link."""
    from scipy.spatial.transform import Rotation

    m = mount_of(ds, robot, robot.laser, scans.frame_id)
    return (float(m.translation[0]), float(m.translation[1]),
            float(Rotation.from_quat(m.rotation).as_euler("ZYX")[0]))


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--fuse", type=click.Choice(["none", "imu"]), default=None,
              help="Fuse the IMU (gyro yaw rate in 2D, or full orientation in 3D).")
@click.option("--ground-truth", "ground_truth", type=click.Path(exists=True, dir_okay=False,
              path_type=Path), help="TUM trajectory file to use as ground truth.")
@stage_options
def odometry(log_path: Path, fuse, ground_truth, configs, overrides, out, seed, force) -> None:
    """Dead reckoning with the chapter's error model (covariance propagation)."""
    extra = (f"odometry.fuse={fuse}",) if fuse else ()
    cfg = resolve_config(OdometryStage, configs, overrides + extra)
    inputs = [log_path] + ([ground_truth] if ground_truth else [])
    with run_folder(out, "odometry", cfg, inputs=inputs, seed=seed, force=force) as rf:
        with progress("reading", 1) as bar:
            ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot, ground_truth))
            bar(1)
        imu = ds.get("imu")
        mount_q = None
        if cfg.odometry.fuse == "imu" and imu is not None:
            mount_q = mount_of(ds, cfg.robot, cfg.robot.imu, imu.frame_id).rotation
        res = dead_reckon(ds, cfg.odometry, cfg.robot, mount_q)
        for n in res.notes:
            log.info("%s", n)
        write_tum(rf.path("trajectory.tum"), res.stamps, res.positions, res.orientations)
        np.save(rf.path("covariances.npy"), res.covariances)
        steps = np.linalg.norm(np.diff(res.positions, axis=0), axis=1)
        metrics = {"mode": res.mode, "source": res.source, "poses": int(res.stamps.size),
                   "path_length_m": float(steps.sum()),
                   "final_position_m": res.positions[-1].tolist()}
        gt = ds.get("ground_truth")
        truth_xy = None
        if gt is not None and len(gt) > 1:
            m = compare_with_truth(res, np.array(gt.stamps), np.array(gt["position"]),
                                   np.array(gt["orientation"]))
            metrics.update(m)
            truth_xy = truth_in_odometry_frame(res, np.array(gt["position"]),
                                               np.array(gt["orientation"]))[:, :2]
        rf.metrics.update(metrics)
        cov2 = res.covariances[:, :2, :2]
        plot_trajectory(rf.path("odometry.png"), res.positions[:, :2], cov2, truth_xy,
                        cfg.odometry.ellipse_every_m,
                        f"odometry ({res.source}, {res.mode})")
    line = f"odometry: {res.stamps.size} poses, {metrics['path_length_m']:.2f} m"
    if "final_position_error_m" in metrics:
        line += (f", final error {metrics['final_position_error_m']:.3f} m "
                 f"({metrics['drift_percent']:.2f}% of distance)")
    echo(line + f"; outputs in {out}")
