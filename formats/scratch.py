"""Scratch and temporary folders named after their host and process, swept once that dies.

Every temporary folder loctool makes carries ``-HOST-PID-RANDOM`` in its name, so the next
run on the same host can tell that its owner is gone (a SIGKILL skips every cleanup) and
remove it; folders of other hosts sharing the disk (Dask workers) are never touched. Scratch
space (a raw log ingested before a stage reads it) lives inside the active run folder's
temporary folder, so it goes with it; outside a run it goes to the system temp dir as
``loctool-STEM-HOST-PID-RANDOM``, removed at exit and swept by later runs.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import re
import shutil
import signal
import socket
import tempfile
from collections.abc import Iterator
from contextvars import ContextVar
from pathlib import Path

# '-' may appear in a host name: names are parsed from the right (pid, then random part)
HOST = re.sub(r"[^A-Za-z0-9._-]", "_", socket.gethostname()) or "localhost"
OWNER = r"-(?P<host>[A-Za-z0-9._-]+)-(?P<pid>\d+)-[a-z0-9_]+$"
SYSTEM_SCRATCH = re.compile(r"^loctool-[a-z0-9]+" + OWNER)

_run_scratch: ContextVar[Path | None] = ContextVar("loctool_run_scratch", default=None)
_TEMP_DIRS: list[Path] = []
_critical = 0              # depth of deferred_signals() blocks
_pending: list[int] = []   # signals that arrived inside them


def owned_prefix(stem: str) -> str:
    """A ``tempfile.mkdtemp`` prefix naming this host and process: ``STEM-HOST-PID-``."""
    return f"{stem}-{HOST}-{os.getpid()}-"


def owner_is_dead(name: str, pattern: re.Pattern[str]) -> bool:
    """Whether NAME (matching PATTERN) belongs to a process of this host that has ended."""
    m = pattern.match(name)
    if m is None or m["host"] != HOST:
        return False
    pid = int(m["pid"])
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, ValueError):
        return False  # alive under another user, or not a pid we can judge: keep it
    return False


def sweep(parent: Path, pattern: re.Pattern[str]) -> list[Path]:
    """Remove the entries of PARENT named by PATTERN whose process has ended; the removed."""
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return []
    removed = []
    for entry in entries:
        if not owner_is_dead(entry.name, pattern):
            continue
        if entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                os.unlink(entry.path)
        if not os.path.lexists(entry.path):
            removed.append(Path(entry.path))
    return removed


@contextlib.contextmanager
def run_scratch(root: Path) -> Iterator[None]:
    """Within the block, :func:`scratch_dir` makes its folders under ROOT (a run's tmp)."""
    token = _run_scratch.set(root)
    try:
        yield
    finally:
        _run_scratch.reset(token)


def scratch_dir(stem: str) -> Path:
    """A new private scratch folder: in the active run's temporary folder, else in the
    system temp dir (removed at exit; swept by a later run if this process is killed)."""
    root = _run_scratch.get()
    if root is not None:
        root.mkdir(exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=f"{stem}-", dir=root))
    base = Path(tempfile.gettempdir())
    sweep(base, SYSTEM_SCRATCH)
    path = Path(tempfile.mkdtemp(prefix=owned_prefix(f"loctool-{stem}"), dir=base))
    _TEMP_DIRS.append(path)
    return path


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """Within the block, a signal whose handler asks :func:`defer_signal` waits until the
    block ends (a rename pair or a cleanup is never cut in half), then is raised again."""
    global _critical
    _critical += 1
    try:
        yield
    finally:
        _critical -= 1
        if _critical == 0 and _pending:
            signum = _pending[0]
            _pending.clear()
            signal.raise_signal(signum)


def defer_signal(signum: int) -> bool:
    """For a signal handler: inside :func:`deferred_signals` remember SIGNUM and say True."""
    if _critical:
        _pending.append(signum)
        return True
    return False


def _cleanup_temp() -> None:
    with deferred_signals():
        while _TEMP_DIRS:
            shutil.rmtree(_TEMP_DIRS.pop(), ignore_errors=True)


atexit.register(_cleanup_temp)
