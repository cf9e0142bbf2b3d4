"""`loctool info LOG` and `loctool ingest LOG -o DATASET`."""

from __future__ import annotations

import json
from pathlib import Path

import click

from loctool.formats.dataset import ingest_log, log_report
from loctool.formats.logs import ReadOptions
from loctool.pipeline.stages import IngestStage

from .common import echo, progress, resolve_config, run_folder, stage_options, write


def _strict(strict: bool) -> tuple[str, ...]:
    return ("ingest.strict=true",) if strict else ()


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--config", "configs", multiple=True, type=click.Path(dir_okay=False,
              path_type=Path), help="YAML config file (topics, joints); repeatable.")
@click.option("--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE",
              help="Override one config value; repeatable.")
@click.option("--strict", is_flag=True, help="A truncated or partly unreadable log is an error.")
def info(log_path: Path, as_json: bool, configs: tuple[Path, ...], overrides: tuple[str, ...],
         strict: bool) -> None:
    """Topics, types, counts, rates and validation findings of LOG."""
    cfg = resolve_config(IngestStage, configs, overrides + _strict(strict))
    rep = log_report(log_path, ReadOptions(cfg.ingest, cfg.robot), progress)
    if as_json:
        click.echo(json.dumps(rep.as_dict(), indent=2))
        return
    for line in rep.lines():
        echo(line)


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--strict", is_flag=True, help="A truncated or partly unreadable log is an error.")
@click.option("--ground-truth", "ground_truth", type=click.Path(exists=True, dir_okay=False,
              path_type=Path), help="TUM trajectory file to use as the ground-truth stream.")
@stage_options
def ingest(log_path: Path, strict: bool, ground_truth: Path | None,
           configs: tuple[Path, ...], overrides: tuple[str, ...], out: Path, seed: int,
           force: bool) -> None:
    """Normalise LOG into a dataset folder of memory-mappable .npy streams."""
    cfg = resolve_config(IngestStage, configs, overrides + _strict(strict))
    opts = ReadOptions(cfg.ingest, cfg.robot, ground_truth)
    inputs = [log_path] + ([ground_truth] if ground_truth else [])
    with run_folder(out, "ingest", cfg, inputs=inputs, seed=seed, force=force) as rf:
        res = ingest_log(log_path, rf.tmp, opts, progress, sha256=rf.input_sha256(0))
        write(rf, res.stage_result(log_path))
