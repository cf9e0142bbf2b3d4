"""`loctool config show|validate`."""

from __future__ import annotations

import difflib
from pathlib import Path

import click

from loctool.formats.config import build, read_yaml, render_yaml, validate_sections
from loctool.pipeline.errors import UsageError
from loctool.pipeline.stages import SECTIONS, STAGES


def _stage_cls(stage: str) -> type:
    """The root config class of a stage named on the command line (a typo gets a hint)."""
    if stage not in STAGES:
        close = difflib.get_close_matches(stage, list(STAGES), n=1)
        hint = f"; did you mean `{close[0]}`?" if close else ""
        raise UsageError(f"unknown stage {stage!r} (stages: {', '.join(STAGES)}){hint}")
    return STAGES[stage]


@click.group()
def config() -> None:
    """Show or validate stage configurations."""


@config.command("show")
@click.argument("stage")
def show(stage: str) -> None:
    """Print STAGE's complete default config, a comment per key (units included)."""
    cls = _stage_cls(stage)
    click.echo(f"# loctool {stage}: default configuration (units in brackets)")
    click.echo(render_yaml(cls()))


@config.command("validate")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--stage", help="Validate against this stage's schema (default: any section).")
def validate(file: Path, stage: str | None) -> None:
    """Check FILE strictly: unknown keys, types and ranges at every depth."""
    data = read_yaml(file)
    if stage is not None:
        build(_stage_cls(stage), data, source=str(file))
    else:
        validate_sections(data, SECTIONS, str(file))
    click.echo(f"{file}: valid" + (f" for stage {stage}" if stage else ""))
