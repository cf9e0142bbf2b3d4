"""The progress convention every long loop follows: ``with progress(label, total) as tick``.

A runner takes a :data:`Progress` (the CLI passes a bar on stderr, only on a terminal,
silent with ``-q``; a library caller passes nothing) and calls ``tick(n, **counters)`` as
its loop advances: ``n`` units done (scans, particles, candidates, jobs) and the stage's own
counters to show beside the bar (``closures=12``, ``spread_m=0.4``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from contextlib import AbstractContextManager
from typing import Any, Protocol


class Tick(Protocol):
    """Advance a bar by ``n`` units and show the stage's counters."""

    def __call__(self, n: int = 1, **counters: Any) -> None: ...


class Progress(Protocol):
    """Open a bar of ``total`` units (None: unknown) labelled ``label``."""

    def __call__(self, label: str, total: int | None = None) -> AbstractContextManager[Tick]: ...


def _ignore(n: int = 1, **counters: Any) -> None:
    """A tick that shows nothing."""


@contextlib.contextmanager
def no_progress(label: str, total: int | None = None) -> Iterator[Tick]:
    """The Progress of a library call: nothing is shown."""
    yield _ignore
