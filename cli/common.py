"""Options and helpers every stage command shares (thin: no computation here)."""

from __future__ import annotations

import contextlib
import logging
import sys
from pathlib import Path
from typing import Any, Callable, Iterator

import click

from loctool.formats.config import load_config
from loctool.formats.runfolder import RunFolder

log = logging.getLogger("loctool")


class State:
    """Global flags set by the top-level group (read by the error boundary)."""

    debug = False
    quiet = False
    mcap = False                       # --mcap: the run folder also gets result.mcap
    argv: list[str] = []


def stage_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """--config (repeatable), --set (repeatable), -o/--out, --seed, --force."""
    options = [
        click.option("--config", "configs", multiple=True,
                     type=click.Path(dir_okay=False, path_type=Path),
                     help="YAML config file; repeatable, later files override earlier ones."),
        click.option("--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE",
                     help="Override one config value (typed by the schema); repeatable."),
        click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
                     help="Output folder (created atomically)."),
        click.option("--seed", type=int, default=0, show_default=True,
                     help="Seed of every random choice of the run."),
        click.option("--force", is_flag=True,
                     help="Replace an existing non-empty output folder."),
        click.option("--mcap", is_flag=True, expose_value=False, is_eager=True,
                     callback=lambda ctx, p, v: setattr(State, "mcap", bool(v)),
                     help="Also write result.mcap (tf, path, map, markers) for Foxglove."),
    ]
    for opt in reversed(options):
        func = opt(func)
    return func


def resolve_config(cls: type, configs: tuple[Path, ...], overrides: tuple[str, ...],
                   base: dict[str, Any] | None = None) -> Any:
    """The stage's frozen config from defaults, files and overrides (strict)."""
    cfg = load_config(cls, configs, overrides, base=base)
    for f in configs:
        log.info("config file: %s", f)
    return cfg


@contextlib.contextmanager
def progress(length: int, label: str) -> Iterator[Callable[[int], None]]:
    """A progress bar on stderr when it is a terminal and not --quiet; else silent."""
    if State.quiet or not sys.stderr.isatty() or length <= 0:
        yield lambda n=1: None
        return
    with click.progressbar(length=length, label=label, file=sys.stderr) as bar:
        yield bar.update


def run_folder(out: Path, stage: str, config: Any, inputs: Any = (), seed: int | None = None,
               force: bool = False) -> RunFolder:
    """The stage's atomic output folder, recording the command line as typed."""
    return RunFolder(out, stage, config, inputs=inputs, seed=seed, force=force,
                     argv=list(State.argv) or list(sys.argv), mcap=State.mcap)


def echo(text: str) -> None:
    """Print a result line on stdout unless --quiet."""
    if not State.quiet:
        click.echo(text)
