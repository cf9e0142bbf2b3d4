"""Atomic run folders: write into a temporary sibling, rename into place at the end.

A run that fails or is interrupted leaves no output folder behind; ``--force`` replaces
an existing one only once the new run has succeeded.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import yaml

from loctool.pipeline.errors import UsageError
from loctool.pipeline.schema import to_plain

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


def check_out_dir(out: Path, force: bool) -> None:
    """Refuse (exit 2) to write into an existing non-empty folder without --force."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"output {out} exists and is not a folder; choose another -o/--out")
    if out.exists() and any(out.iterdir()) and not force:
        raise UsageError(f"output folder {out} is not empty; pass --force to replace it")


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


@dataclass
class RunFolder:
    """The output folder of one stage run; use as a context manager."""

    out: Path
    stage: str
    config: Any = None
    inputs: Iterable[Path] = ()
    seed: int | None = None
    force: bool = False
    argv: list[str] = field(default_factory=lambda: list(sys.argv))
    mcap: bool = False                 # also write result.mcap from the artefacts
    metrics: dict[str, Any] = field(default_factory=dict)
    tmp: Path = field(init=False)
    _t0: float = field(init=False, default=0.0)
    _start: str = field(init=False, default="")
    _handler: logging.Handler | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        check_out_dir(self.out, self.force)

    def path(self, name: str) -> Path:
        """Where an artefact goes while the run is in progress."""
        return self.tmp / name

    def __enter__(self) -> "RunFolder":
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.tmp-", dir=self.out.parent))
        self._t0 = time.perf_counter()
        self._start = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self._handler = logging.FileHandler(self.tmp / "run.log", encoding="utf-8")
        self._handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self._handler.setLevel(logging.DEBUG)
        log.addHandler(self._handler)
        self._inputs = [describe_input(Path(p)) for p in self.inputs]
        log.info("loctool %s: writing %s", self.stage, self.out)
        return self

    def _close_log(self) -> None:
        if self._handler is not None:
            log.removeHandler(self._handler)
            self._handler.close()
            self._handler = None

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            self._close_log()
            shutil.rmtree(self.tmp, ignore_errors=True)
            return
        try:
            self._finish()
        except BaseException:
            self._close_log()
            shutil.rmtree(self.tmp, ignore_errors=True)
            raise

    def _finish(self) -> None:
        if self.mcap:
            from .resultmcap import write_result_mcap

            self.metrics["result_mcap"] = write_result_mcap(self.tmp, self.tmp / "result.mcap")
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
        (self.tmp / "run.yaml").write_text(yaml.safe_dump(_jsonable(run), sort_keys=False))
        old = None
        if self.out.exists():
            old = self.out.with_name(f".{self.out.name}.old-{os.getpid()}")
            os.replace(self.out, old)
        os.replace(self.tmp, self.out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
