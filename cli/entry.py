"""The ``loctool`` console script: stop signals are handled from its first instruction on.

Importing the commands takes a second or more (numpy, scipy, click, the readers); a Ctrl-C
or SIGTERM in that time used to end in a KeyboardInterrupt traceback (exit -2) or a silent
death. Until :func:`loctool.cli.main.run` installs its own handlers nothing has been
written, so a signal here ends the process at once with the one line every stop prints.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Any

STOPS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))
NOTE = "loctool: interrupted by {}; no partial output was left behind\n"


def _exit_now(signum: int, frame: Any) -> None:
    os.write(2, NOTE.format(signal.Signals(signum).name).encode())
    os._exit(128 + signum)


def main() -> None:
    """Console-script entry point: handlers first, then the heavy imports, then the run."""
    for s in STOPS:
        if signal.getsignal(s) is not signal.SIG_IGN:  # nohup's SIGHUP stays ignored
            signal.signal(s, _exit_now)
    try:
        from .common import Interrupted
        from .main import run
    except Exception as exc:  # a broken install or a bug at import: one line unless --debug
        if "--debug" in sys.argv[1:]:
            raise
        what = " ".join(str(exc).split())
        sys.stderr.write(f"loctool: internal error: {type(exc).__name__}: {what} (rerun with "
                         "--debug for the traceback and report it)\n")
        sys.exit(1)
    try:
        code = run()
    except Interrupted as exc:  # landed as run() was restoring the handlers
        os.write(2, NOTE.format(exc.signame).encode())
        code = exc.exit_code
    # the run is over, its output complete or removed: let the exit cleanup (scratch
    # folders, atexit) finish rather than die half-way through it
    for s in STOPS:
        signal.signal(s, signal.SIG_IGN)
    sys.exit(code)
