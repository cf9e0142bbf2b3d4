"""Options and helpers every stage command shares (thin: no computation here)."""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import click

from loctool.formats.config import load_config
from loctool.formats.results import write_result
from loctool.formats.runfolder import RunFolder
from loctool.formats.scratch import defer_signal
from loctool.pipeline.progress import Tick
from loctool.pipeline.results import StageResult
from loctool.pipeline.stages import SECTIONS

log = logging.getLogger("loctool")


class State:
    """Global flags set by the top-level group (read by the error boundary)."""

    debug = False
    quiet = False
    mcap = False                       # --mcap: the run folder also gets result.mcap
    argv: list[str] = []
    configs: list[Path] = []           # --config files of the command (run_folder protects)


# the signals that stop a run the way Ctrl-C does (SIGHUP: the terminal closed)
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, n))


class Interrupted(BaseException):
    """SIGINT, SIGTERM or SIGHUP arrived: raised from the handler so that every context
    manager cleans up on the way out; the process then exits with 128 + signum."""

    def __init__(self, signum: int):
        self.signum = signum
        self.exit_code = 128 + signum
        self.signame = signal.Signals(signum).name
        super().__init__(f"interrupted by {self.signame}")


def _raise_interrupted(signum: int, frame: Any) -> None:
    if not defer_signal(signum):   # a rename pair or a cleanup in progress finishes first
        raise Interrupted(signum)


@contextlib.contextmanager
def stop_signals_raise() -> Iterator[None]:
    """Within the block SIGINT/SIGTERM/SIGHUP raise :class:`Interrupted` (main thread only:
    Python runs handlers there); the previous handlers are back afterwards. A signal ignored
    on entry stays ignored (``nohup``, a batch's pool workers)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _raise_interrupted) for s in STOP_SIGNALS
                if signal.getsignal(s) is not signal.SIG_IGN}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)


def _remember_configs(ctx: click.Context, param: click.Parameter,
                      value: tuple[Path, ...]) -> tuple[Path, ...]:
    State.configs = list(value)
    return value


def stage_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """--config (repeatable), --set (repeatable), -o/--out, --seed, --force."""
    options = [
        click.option("--config", "configs", multiple=True,
                     type=click.Path(dir_okay=False, path_type=Path),
                     callback=_remember_configs,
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
    """The stage's frozen config from defaults, files and overrides (strict; a file may also
    hold other stages' sections, as a robot profile does, each checked by its own class)."""
    cfg = load_config(cls, configs, overrides, base=base, shared=SECTIONS)
    for f in configs:
        log.info("config file: %s", f)
    return cfg


def _counters(values: dict[str, Any]) -> str:
    parts = []
    for k, v in values.items():
        parts.append(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}")
    return ", ".join(parts)


@contextlib.contextmanager
def progress(label: str, total: int | None = None) -> Iterator[Tick]:
    """The CLI's :class:`loctool.pipeline.progress.Progress`: click's bar on stderr with the
    stage's counters beside it, only on a terminal and without --quiet; else silent. An
    unknown total (None) shows the count so far instead of a bar."""
    if State.quiet or not sys.stderr.isatty():
        yield _silent
        return
    shown: dict[str, Any] = {}
    if not total:
        yield from _counter(label, shown)
        return
    bar: Any
    with click.progressbar(length=total, label=label, file=sys.stderr,
                           item_show_func=lambda _: _counters(shown) or None,
                           show_pos=True) as bar:
        def tick(n: int = 1, **counters: Any) -> None:
            shown.update(counters)
            bar.update(n)

        yield tick


def _counter(label: str, shown: dict[str, Any]) -> Iterator[Tick]:
    """A line that counts up (a loop of unknown length), redrawn at most 10 times a second."""
    done, last = [0], [0.0]

    def draw(final: bool = False) -> None:
        extra = _counters(shown)
        sys.stderr.write(f"\r{label}  {done[0]}" + (f"  {extra}" if extra else "") + "\033[K"
                         + ("\n" if final else ""))
        sys.stderr.flush()

    def tick(n: int = 1, **counters: Any) -> None:
        done[0] += n
        shown.update(counters)
        if time.monotonic() - last[0] > 0.1:
            last[0] = time.monotonic()
            draw()

    try:
        yield tick
    finally:
        draw(final=True)


def _silent(n: int = 1, **counters: Any) -> None:
    """A tick that shows nothing (not a terminal, or --quiet)."""


def run_folder(out: Path, stage: str, config: Any, inputs: Any = (), seed: int | None = None,
               force: bool = False) -> RunFolder:
    """The stage's atomic output folder, recording the command line as typed (the --config
    files are protected like inputs: never inside or replaced by -o)."""
    return RunFolder(out, stage, config, inputs=inputs, seed=seed, force=force,
                     argv=list(State.argv) or list(sys.argv),
                     protect=list(State.configs))


def write(rf: RunFolder, res: StageResult) -> None:
    """Hand a stage's result to formats/ (every artefact, result.mcap with --mcap) and print
    its summary line with the run folder."""
    write_result(rf, res, State.mcap)
    echo(f"{res.summary}; {rf.out}")


def echo(text: str) -> None:
    """Print a result line on stdout unless --quiet."""
    if not State.quiet:
        click.echo(text)
