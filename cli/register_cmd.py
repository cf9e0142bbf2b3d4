"""`loctool register SOURCE TARGET -o OUT`: a quick two-scan check."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np
from loctool.formats.clouds import read_cloud
from loctool.pipeline.errors import DataError, UsageError
from loctool.pipeline.register3d import register as run_register
from loctool.pipeline.stages import RegisterStage

from .common import echo, log, resolve_config, run_folder, stage_options


@click.command()
@click.argument("source", type=click.Path(path_type=Path))
@click.argument("target", type=click.Path(path_type=Path))
@click.option("--init", "init_path", type=click.Path(exists=True, dir_okay=False,
              path_type=Path), default=None, help="A 4×4 initial guess (text), else identity.")
@stage_options
def register(source: Path, target: Path, init_path, configs, overrides, out, seed,
             force) -> None:
    """Register SOURCE onto TARGET (.pcd, .ply, KITTI .bin) and print T_target_source, the
    4×4 transform mapping source points into the target's frame (PCL's and fast_gicp's
    convention), and the fitness. OUT gets transform.txt and metrics.json."""
    cfg = resolve_config(RegisterStage, configs, overrides)
    init = None
    if init_path is not None:
        try:
            init = np.loadtxt(init_path).reshape(4, 4)
        except ValueError as err:
            raise UsageError(f"--init {init_path}: needs 16 numbers (a 4×4 matrix)") from err
        if not np.isfinite(init).all() or not np.allclose(init[3], [0, 0, 0, 1]):
            raise UsageError(f"--init {init_path}: needs a finite rigid 4×4 transform (last "
                             "row 0 0 0 1)")
    inputs = [source, target] + ([init_path] if init_path else [])
    with run_folder(out, "register", cfg, inputs=inputs, seed=seed, force=force) as rf:
        src, tgt = read_cloud(source), read_cloud(target)
        log.info("%s: %d points; %s: %d points", source, len(src), target, len(tgt))
        for path, pts in ((source, src), (target, tgt)):
            _check_extent(path, pts, cfg.register.voxels)
        res = run_register(src, tgt, cfg.register, init)
        np.savetxt(rf.path("transform.txt"), res.T, fmt="%.9f")
        rf.metrics.update(fitness=res.fitness, inlier_rmse_m=res.inlier_rmse,
                          correspondences=res.correspondences, levels=res.levels,
                          time_s=res.time_s, T_target_source=res.T.tolist(),
                          source_points=len(src), target_points=len(tgt))
    echo("T_target_source =\n" + "\n".join(" ".join(f"{v: .6f}" for v in row) for row in res.T)
         + f"\nfitness {res.fitness:.3f}, inlier RMSE {res.inlier_rmse:.3f} m; {out}")


def _check_extent(path: Path, pts: np.ndarray, voxels: tuple[float, ...]) -> None:
    """open3d indexes voxels with 32-bit integers: a cloud spanning more than 2^31 voxels
    (corrupt coordinates, or millimetres read as metres) fails inside it."""
    finest = min((v for v in voxels if v > 0), default=0.0)
    span = float(np.ptp(pts, axis=0).max())
    if finest > 0 and span / finest >= 2**31:
        raise DataError(f"{path}: the points span {span:.3g} m, more than 2^31 voxels of "
                        f"{finest:g} m; check the file's coordinates and units")
