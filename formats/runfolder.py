"""Atomic run folders: write into a temporary sibling, rename into place at the end.

A run that fails or is interrupted leaves no output folder behind; ``--force`` replaces
an existing one only once the new run has succeeded, and only if loctool wrote it (its
run.yaml says so) and it holds none of the run's inputs. ``.NAME.lock`` beside the output
keeps a second run out while one writes; temporary siblings carry host and pid, so a run
after a SIGKILL removes those of the dead process.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import hashlib
import json
import logging
import os
import platform
import re
import secrets
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from loctool.pipeline.errors import WRITE_ERRNOS, UsageError, os_error
from loctool.pipeline.schema import to_plain

from .scratch import HOST, OWNER, deferred_signals, owner_is_dead, run_scratch, sweep

SCHEMA_VERSION = 1
log = logging.getLogger("loctool")


def sha256_of(path: Path, chunk: int = 1 << 20) -> str:
    """sha256 of a file, or of a folder's files in sorted order (bags can be folders)."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for p in files:
        if path.is_dir():
            h.update(str(p.relative_to(path)).encode())
        with open(p, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
    return h.hexdigest()


def describe_input(path: Path) -> dict[str, Any]:
    """Path, size and sha256 of an input, as run.yaml records them."""
    p = Path(path)
    size = p.stat().st_size if p.is_file() else sum(
        q.stat().st_size for q in p.rglob("*") if q.is_file())
    return {"path": str(p.resolve()), "size_bytes": int(size), "sha256": sha256_of(p)}


# a temporary or moved-aside sibling: .NAME.tmp-HOST-PID-RANDOM, .NAME.old-HOST-PID-RANDOM
_TMP = re.compile(r"^\.(?P<stem>.+)\.tmp" + OWNER)
_OLD = re.compile(r"^\.(?P<stem>.+)\.old" + OWNER)
_SHORTENED = re.compile(r"~[0-9a-f]{16}$")   # a _stem() of a long name
SCRATCH = ".scratch"      # inside a run's temporary folder; removed before the final rename
AT_FDCWD, RENAME_NOREPLACE = -100, 1


def _stem(name: str) -> str:
    """NAME as part of a sibling's name: long names are shortened so the sibling's fits."""
    if len(name.encode()) <= 100:
        return name
    digest = hashlib.sha256(name.encode()).hexdigest()[:16]
    return f"{name.encode()[:60].decode(errors='ignore')}~{digest}"   # see _SHORTENED


def _dest(out: Path) -> Path:
    """The absolute output path, with symbolic links of its parent resolved."""
    p = Path(os.path.abspath(out))
    return p.parent.resolve() / p.name


def _lock_path(dest: Path) -> Path:
    return dest.parent / f".{_stem(dest.name)}.lock"


def _libc_renameat2() -> Any:
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn


_RENAMEAT2 = _libc_renameat2() if sys.platform.startswith("linux") else None


def rename_noreplace(src: Path, dst: Path) -> None:
    """Rename SRC to DST, raising FileExistsError rather than ever replacing DST."""
    if _RENAMEAT2 is not None:
        if _RENAMEAT2(AT_FDCWD, os.fsencode(src), AT_FDCWD, os.fsencode(dst),
                      RENAME_NOREPLACE) == 0:
            return
        err = ctypes.get_errno()
        if err not in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
            raise OSError(err, os.strerror(err), str(src), None, str(dst))
    # no RENAME_NOREPLACE here: rename(2) still never replaces a non-empty folder
    if os.path.lexists(dst):
        raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(dst))
    os.rename(src, dst)


@contextlib.contextmanager
def output_lock(path: Path) -> Iterator[None]:
    """Hold the lock of output PATH (``.NAME.lock`` beside it) for the block; UsageError
    when another process holds it. The kernel drops it when the holder dies (even SIGKILL)."""
    lock = _lock_path(_dest(Path(path)))
    fd = _acquire(lock, Path(path))
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(lock)   # before unlocking: a waiter then sees the file is gone, retries
        os.close(fd)


def _acquire(lock: Path, path: Path) -> int:
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
            os.close(fd)
            who = f" ({holder})" if holder else ""
            raise UsageError(f"another loctool run is writing {path}{who}; wait for it to "
                             "finish or choose another -o") from None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:  # else the previous holder removed the file between our open and flock
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"pid {os.getpid()} on {HOST}\n".encode(), 0)
            return fd
        os.close(fd)


def clear_stale(parent: Path) -> int:
    """Remove the temporary and moved-aside folders in PARENT left by dead loctool processes
    of this host (SIGKILL, power loss); how many. A moved-aside old run whose replacement
    never arrived is put back instead (or kept, when its name was shortened)."""
    parent = Path(parent)
    handled = 0
    for name in _entries(parent):
        m = _OLD.match(name)
        if m is None or not owner_is_dead(name, _OLD):
            continue
        target = parent / m["stem"]
        if target.exists():
            shutil.rmtree(parent / name, ignore_errors=True)
            handled += not (parent / name).exists()
        elif not _SHORTENED.search(m["stem"]):
            with contextlib.suppress(OSError):
                rename_noreplace(parent / name, target)
                handled += 1
    return handled + len(sweep(parent, _TMP))


def _entries(parent: Path) -> list[str]:
    try:
        return os.listdir(parent)
    except OSError:
        return []


def is_run_folder(path: Path) -> bool:
    """Whether PATH is a folder loctool wrote: its run.yaml names loctool's version and stage."""
    path = Path(path)
    marker = path / "run.yaml"
    try:
        if path.is_symlink() or not marker.is_file() or marker.stat().st_size > 1 << 24:
            return False
        run = yaml.safe_load(marker.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return False
    return isinstance(run, dict) and isinstance(run.get("loctool_version"), str) \
        and isinstance(run.get("stage"), str)


def check_out_dir(out: Path, force: bool, inputs: Iterable[Path] = ()) -> None:
    """Refuse (exit 2) an -o that a run may not write: in a file, the current folder or one
    of its parents, inside an input or holding one, non-empty without --force, or (with
    --force) a folder loctool did not write."""
    out = Path(out)
    dest = _dest(out)
    _check_place(out, dest)
    _check_inputs(out, dest, inputs)
    if dest.is_symlink():
        raise UsageError(f"output {out} is a symbolic link; give the folder it points to "
                         f"({os.path.realpath(dest)}) or another -o")
    if dest.exists() and not dest.is_dir():
        raise UsageError(f"output {out} exists and is not a folder; choose another -o/--out")
    if dest.is_dir() and any(dest.iterdir()):
        if not force:
            raise UsageError(f"output folder {out} is not empty; pass --force to replace it")
        if not is_run_folder(dest):
            raise UsageError(f"--force refuses to replace {out}: it is not a loctool run folder "
                             "(no run.yaml of a loctool run in it); choose another -o")


def _check_place(out: Path, dest: Path) -> None:
    with contextlib.suppress(OSError):
        cwd = Path.cwd().resolve()
        if dest == cwd or dest in cwd.parents:
            raise UsageError(f"output {out} is the current folder or holds it; give the name "
                             "of a new folder, e.g. -o results")
    above = dest.parent
    for above in dest.parents:
        if above.exists():
            if not above.is_dir():
                raise UsageError(f"cannot create output folder {out}: {above} is a file, not "
                                 "a folder; choose another -o")
            break
    try:
        limit = os.pathconf(above, "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = 255
    if len(dest.name.encode()) > limit:
        raise UsageError(f"output folder name {dest.name[:40]}... is {len(dest.name.encode())} "
                         f"bytes, more than the {limit} the file system allows; choose a "
                         "shorter -o")


def _check_inputs(out: Path, dest: Path, inputs: Iterable[Path]) -> None:
    for p in inputs:
        for src in {Path(os.path.abspath(p)), Path(p).resolve()}:
            if dest == src or src in dest.parents:
                raise UsageError(f"output {out} is inside the input {p}; choose an -o outside "
                                 "the inputs")
            if dest in src.parents and dest.exists():
                raise UsageError(f"output folder {out} holds the input {p}; choose another -o "
                                 "(replacing it would delete the input)")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None  # JSON has no NaN; null means "not available"
    return obj


def write_json(path: Path, data: Any) -> None:
    """JSON with sorted keys and a trailing newline (stable for diffs and hashing)."""
    path.write_text(json.dumps(_jsonable(data), indent=2, sort_keys=True) + "\n")


class _RunLog(logging.FileHandler):
    """run.log; a failed write (disk full) is kept to fail the run, not printed as a traceback."""

    failure: OSError | None = None

    def handleError(self, record: logging.LogRecord) -> None:
        err = sys.exc_info()[1]
        if not isinstance(err, OSError):
            super().handleError(record)   # a bad log call: logging's own report
        elif self.failure is None:
            self.failure = err


@dataclass
class RunFolder:
    """The output folder of one stage run; use as a context manager.

    Inside the block artefacts go to a temporary sibling ``.NAME.tmp-HOST-PID-RANDOM``,
    ``.NAME.lock`` keeps other runs out, and scratch space lives in the temporary folder;
    on success it is renamed into place (never over anything loctool did not write)."""

    out: Path
    stage: str
    config: Any = None
    inputs: Iterable[Path] = ()
    seed: int | None = None
    force: bool = False
    argv: list[str] = field(default_factory=lambda: list(sys.argv))
    metrics: dict[str, Any] = field(default_factory=dict)
    protect: Iterable[Path] = ()       # other files the run reads (config files): not recorded
    tmp: Path = field(init=False)
    dest: Path = field(init=False)     # the absolute output path the run renames into
    _t0: float = field(init=False, default=0.0)
    _start: str = field(init=False, default="")
    _handler: _RunLog | None = field(init=False, default=None)
    _stack: contextlib.ExitStack | None = field(init=False, default=None)
    _published: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.inputs = [Path(p) for p in self.inputs]
        self.protect = [Path(p) for p in self.protect]
        self.dest = _dest(self.out)
        check_out_dir(self.out, self.force, [*self.inputs, *self.protect])

    def path(self, name: str) -> Path:
        """Where an artefact goes while the run is in progress."""
        return self.tmp / name

    def input_sha256(self, i: int) -> str:
        """The sha256 of input ``i``, as run.yaml records it (computed once, on entry)."""
        return str(self._inputs[i]["sha256"])

    def __enter__(self) -> RunFolder:
        with contextlib.ExitStack() as stack:
            made = [p for p in self.dest.parents if not p.exists()]
            self.dest.parent.mkdir(parents=True, exist_ok=True)
            stack.callback(self._remove_parents, made)   # a failed run leaves them not
            stack.enter_context(output_lock(self.out))
            check_out_dir(self.out, self.force, [*self.inputs, *self.protect])  # now locked
            clear_stale(self.dest.parent)
            with deferred_signals():  # the folder is never made without its removal set up
                self.tmp = Path(tempfile.mkdtemp(
                    prefix=f".{_stem(self.dest.name)}.tmp-{HOST}-{os.getpid()}-",
                    dir=self.dest.parent))
                stack.callback(self._discard)
            self._open_log()
            stack.callback(self._close_log)
            stack.enter_context(run_scratch(self.tmp / SCRATCH))
            self._t0 = time.perf_counter()
            self._start = datetime.now(timezone.utc).isoformat(timespec="seconds")
            self._inputs = [describe_input(p) for p in self.inputs]
            log.info("loctool %s: writing %s", self.stage, self.out)
            self._stack = stack.pop_all()
        return self

    def _open_log(self) -> None:
        self._handler = _RunLog(self.tmp / "run.log", encoding="utf-8")
        self._handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self._handler.setLevel(logging.DEBUG)
        log.addHandler(self._handler)

    def _close_log(self) -> None:
        if self._handler is not None:
            log.removeHandler(self._handler)
            self._handler.close()
            failure, self._handler = self._handler.failure, None
            if failure is not None:
                raise failure

    def _remove_parents(self, made: list[Path]) -> None:
        """The folders above -o this run created, nearest first, if it failed (and they
        are still empty)."""
        if not self._published:
            for p in made:
                with contextlib.suppress(OSError):
                    p.rmdir()

    def _discard(self) -> None:
        if self._published:
            return
        with deferred_signals():
            shutil.rmtree(self.tmp, ignore_errors=True)

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        stack, self._stack = self._stack, None
        try:
            with stack or contextlib.ExitStack():  # then: scratch off, log closed, tmp gone, unlock
                if exc is None:
                    self._finish()
        except OSError as err:
            raise self._write_error(err) from err
        if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:
            raise self._write_error(exc) from exc

    def _write_error(self, err: OSError) -> BaseException:
        """A disk-full or read-only error names the run folder and the artefact."""
        if err.errno not in WRITE_ERRNOS:
            return err
        part = ""
        if err.filename and Path(str(err.filename)).is_relative_to(self.tmp):
            part = f" ({Path(str(err.filename)).relative_to(self.tmp)})"
        return os_error(err, writing=f"{self.out}{part}")

    def _finish(self) -> None:
        wall = time.perf_counter() - self._t0
        metrics = {"schema_version": SCHEMA_VERSION, "stage": self.stage, **self.metrics,
                   "wall_time_s": round(wall, 6)}
        write_json(self.tmp / "metrics.json", metrics)
        from importlib.metadata import version

        run = {
            "loctool_version": version("loctool"),
            "stage": self.stage,
            "command_line": self.argv,
            "config": to_plain(self.config) if self.config is not None else None,
            "inputs": self._inputs,
            "seed": self.seed,
            "start_time": self._start,
            "wall_time_s": round(wall, 6),
            "python_version": platform.python_version(),
            "numpy_version": np.__version__,
        }
        log.info("finished in %.3f s", wall)
        self._close_log()
        shutil.rmtree(self.tmp / SCRATCH, ignore_errors=True)
        # run.yaml last: it marks a complete loctool run folder (what --force may replace)
        with open(self.tmp / "run.yaml", "w", encoding="utf-8") as fh:
            fh.write(yaml.safe_dump(_jsonable(run), sort_keys=False))
        with deferred_signals():
            self._publish()

    def _publish(self) -> None:
        """Rename the finished run into place; an old run (--force) is moved aside first
        and deleted only once the new one is in."""
        check_out_dir(self.out, self.force, [*self.inputs, *self.protect])
        dest, old = self.dest, None
        if dest.is_dir():
            if any(dest.iterdir()):
                old = dest.with_name(f".{_stem(dest.name)}.old-{HOST}-{os.getpid()}-"
                                     f"{secrets.token_hex(4)}")
                rename_noreplace(dest, old)
            else:
                os.rmdir(dest)  # an empty folder given as -o is taken over, as always
        try:
            rename_noreplace(self.tmp, dest)
            self._published = True
        except BaseException as err:
            if old is not None:
                with contextlib.suppress(OSError):
                    rename_noreplace(old, dest)
            if isinstance(err, FileExistsError):
                raise UsageError(f"output {self.out} appeared while this run was writing it; "
                                 "choose another -o or rerun with --force") from err
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
