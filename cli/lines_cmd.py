"""`loctool lines LOG -o OUT`."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from loctool.formats import ReadOptions, load_dataset
from loctool.pipeline.features import extract_lines
from loctool.pipeline.stages import LinesStage

from .common import progress, resolve_config, run_folder, stage_options, write


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@stage_options
def lines(log_path: Path, configs: tuple[Path, ...], overrides: tuple[str, ...], out: Path,
          seed: int, force: bool) -> None:
    """Line features (alpha, r) with covariance from every laser scan of LOG."""
    cfg = resolve_config(LinesStage, configs, overrides)
    with run_folder(out, "lines", cfg, inputs=[log_path], seed=seed, force=force) as rf:
        ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
        write(rf, extract_lines(ds, cfg.lines, np.random.default_rng(seed), progress))
