"""`loctool register SOURCE TARGET -o OUT`: a quick two-scan check."""

from __future__ import annotations

from pathlib import Path

import click

from loctool.formats.clouds import read_cloud
from loctool.formats.trajectory import read_rigid_transform
from loctool.pipeline.errors import UsageError
from loctool.pipeline.register3d import register_clouds
from loctool.pipeline.stages import RegisterStage

from .common import resolve_config, run_folder, stage_options, write


@click.command()
@click.argument("source", type=click.Path(path_type=Path))
@click.argument("target", type=click.Path(path_type=Path))
@click.option("--init", "init_path", type=click.Path(exists=True, dir_okay=False,
              path_type=Path), default=None, help="A 4×4 initial guess (text), else identity.")
@stage_options
def register(source: Path, target: Path, init_path: Path | None, configs: tuple[Path, ...],
             overrides: tuple[str, ...], out: Path, seed: int, force: bool) -> None:
    """Register SOURCE onto TARGET (.pcd, .ply, KITTI .bin) and print T_target_source, the
    4×4 transform mapping source points into the target's frame (PCL's and fast_gicp's
    convention), and the fitness. OUT gets transform.txt and metrics.json."""
    cfg = resolve_config(RegisterStage, configs, overrides)
    init = None if init_path is None else read_rigid_transform(
        init_path, f"--init {init_path}", UsageError)
    inputs = [source, target] + ([init_path] if init_path else [])
    with run_folder(out, "register", cfg, inputs=inputs, seed=seed, force=force) as rf:
        src, tgt = read_cloud(source), read_cloud(target)
        write(rf, register_clouds(src, tgt, cfg.register, init, (str(source), str(target))))
