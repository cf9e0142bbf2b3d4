"""The `loctool` entry point: global flags and the error boundary."""

from __future__ import annotations

import contextlib
import logging
import sys
import traceback
import warnings
from collections.abc import Iterator, Sequence
from importlib.metadata import version
from pathlib import Path
from typing import Any

import click

from loctool.pipeline.errors import LoctoolError, os_error

from . import (
    batch_cmd,
    build_map_cmd,
    calibrate_cmd,
    config_cmd,
    evaluate_cmd,
    lines_cmd,
    localize_cmd,
    logs_cmd,
    odometry_cmd,
    optimize_cmd,
    register_cmd,
    simulate_cmd,
)
from .common import Interrupted, State, stop_signals_raise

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
@click.pass_context
def cli(ctx: click.Context, debug: bool, verbose: int, quiet: bool) -> None:
    """loctool: robot logs in, localization and mapping results out."""
    ctx.obj = {"run": run}          # batch runs its jobs through the same entry point
    State.debug = debug
    State.quiet = quiet
    _setup_logging(verbose, quiet)


for _cmd in (config_cmd.config, calibrate_cmd.calibrate, logs_cmd.info, logs_cmd.ingest,
             simulate_cmd.simulate, odometry_cmd.odometry, lines_cmd.lines,
             build_map_cmd.build_map, localize_cmd.localize, optimize_cmd.optimize,
             register_cmd.register, evaluate_cmd.evaluate, batch_cmd.batch):
    cli.add_command(_cmd)


# click >= 8.2 raises this for a group called without a command (8.1 prints the help itself)
_HELP_FOR_NO_ARGS: Any = getattr(click.exceptions, "NoArgsIsHelpError", ())


def run(argv: Sequence[str] | None = None) -> int:
    """Run the CLI and return its exit code: 0 ok, 1 data/run error, 2 usage/config, 128+N
    stopped by signal N (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP)."""
    State.debug = False
    State.mcap = False
    State.configs = []
    args = list(sys.argv[1:] if argv is None else argv)
    State.argv = ["loctool", *args]
    with stop_signals_raise(), _warnings_logged():
        try:
            return _dispatch(args, "--debug" in args)
        except Interrupted as exc:  # also when it lands while an error is being reported
            return _interrupted(exc.signame, exc.exit_code)


def _dispatch(args: list[str], debug: bool) -> int:
    """The error boundary: every failure becomes one line on stderr and an exit code."""
    try:
        # with standalone_mode=False click returns ctx.exit()'s code instead of raising it
        rv = cli.main(args=args, prog_name="loctool", standalone_mode=False)
        return rv if isinstance(rv, int) else 0
    except click.exceptions.Exit as exc:
        return int(exc.exit_code)
    except _HELP_FOR_NO_ARGS as exc:  # `loctool` or `loctool config` alone: the help text
        exc.show(file=sys.stderr)
        return int(exc.exit_code)
    except click.UsageError as exc:
        where = exc.ctx.command_path if exc.ctx is not None else "loctool"
        _error(f"{_one_line(exc.format_message())} ({where} --help)")
        return int(exc.exit_code)
    except click.ClickException as exc:
        _error(_one_line(exc.format_message()))
        return int(exc.exit_code)
    except (click.exceptions.Abort, KeyboardInterrupt):
        return _interrupted("SIGINT", 130)
    except LoctoolError as exc:
        _traceback(debug)
        _error(str(exc))
        return exc.exit_code
    except OSError as exc:  # a file operation the commands did not foresee: errno → message
        _traceback(debug)
        err = os_error(exc)
        _error(str(err))
        return err.exit_code
    except Exception as exc:  # noqa: BLE001 - a bug: still one line unless --debug
        _traceback(debug)
        click.echo(f"loctool: internal error: {type(exc).__name__}: {_one_line(str(exc))} "
                   "(rerun with --debug for the traceback and report it)", err=True)
        return 1


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _error(message: str) -> None:
    click.echo(f"loctool: error: {_one_line(message)}", err=True)


def _traceback(debug: bool) -> None:
    if debug or State.debug:
        traceback.print_exc()


def _interrupted(signame: str, code: int) -> int:
    click.echo(f"loctool: interrupted by {signame}; no partial output was left behind", err=True)
    return code


@contextlib.contextmanager
def _warnings_logged() -> Iterator[None]:
    """Python warnings (numpy, scipy, ...) go to the loctool logger, so to stderr and
    run.log: one line each, each text once per run."""
    seen: set[tuple[str, str]] = set()

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: Any = None, line: str | None = None) -> None:
        text = _one_line(str(message))
        if (category.__name__, text) not in seen:
            seen.add((category.__name__, text))
            log.warning("%s: %s (%s:%d)", category.__name__, text, Path(filename).name, lineno)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield
