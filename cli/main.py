"""The `loctool` entry point: global flags and the error boundary."""

from __future__ import annotations

import logging
import sys
import traceback
from importlib.metadata import version
from typing import Sequence

import click

from loctool.pipeline.errors import LoctoolError

from .common import State

log = logging.getLogger("loctool")


def _setup_logging(verbose: int, quiet: bool) -> None:
    log.setLevel(logging.DEBUG)
    for h in list(log.handlers):
        if getattr(h, "_loctool_stderr", False):
            log.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler._loctool_stderr = True  # type: ignore[attr-defined]
    level = logging.ERROR if quiet else (
        logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG)
    handler.setLevel(level)
    handler.setFormatter(logging.Formatter("loctool: %(levelname)s: %(message)s"))
    log.addHandler(handler)
    log.propagate = False


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(version("loctool"), prog_name="loctool")
@click.option("--debug", is_flag=True, help="Show tracebacks on errors.")
@click.option("-v", "--verbose", count=True, help="More messages on stderr (-vv: debug).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr; no progress bars.")
def cli(debug: bool, verbose: int, quiet: bool) -> None:
    """loctool: robot logs in, localization and mapping results out."""
    State.debug = debug
    State.quiet = quiet
    _setup_logging(verbose, quiet)


def _register() -> None:
    from . import (batch_cmd, build_map_cmd, calibrate_cmd, config_cmd, evaluate_cmd, lines_cmd,
                   localize_cmd, logs_cmd, odometry_cmd, optimize_cmd, register_cmd,
                   simulate_cmd)

    cli.add_command(config_cmd.config)
    cli.add_command(calibrate_cmd.calibrate)
    for cmd in (logs_cmd.info, logs_cmd.ingest, simulate_cmd.simulate, odometry_cmd.odometry,
                lines_cmd.lines, build_map_cmd.build_map, localize_cmd.localize,
                optimize_cmd.optimize, register_cmd.register, evaluate_cmd.evaluate,
                batch_cmd.batch):
        cli.add_command(cmd)


_register()


def run(argv: Sequence[str] | None = None) -> int:
    """Run the CLI and return its exit code (0 ok, 1 data/run error, 2 usage/config)."""
    State.debug = False
    State.mcap = False
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    State.argv = ["loctool", *args]
    try:
        cli.main(args=args, prog_name="loctool", standalone_mode=False)
        return 0
    except click.exceptions.Exit as exc:
        return int(exc.exit_code)
    except click.ClickException as exc:
        exc.show(file=sys.stderr)
        return int(exc.exit_code)
    except (click.exceptions.Abort, KeyboardInterrupt):
        click.echo("loctool: interrupted; no output was written", err=True)
        return 130
    except LoctoolError as exc:
        if debug or State.debug:
            traceback.print_exc()
        click.echo(f"loctool: error: {exc}", err=True)
        return exc.exit_code
    except Exception as exc:  # a bug: still one line unless --debug
        if debug or State.debug:
            traceback.print_exc()
        click.echo(f"loctool: internal error: {type(exc).__name__}: {exc} "
                   "(rerun with --debug for the traceback and report it)", err=True)
        return 1


def main() -> None:
    """Console-script entry point."""
    sys.exit(run())
