"""Declarative parameters for the frozen stage-config dataclasses.

Every stage owns a frozen dataclass whose fields are declared with :func:`param` (a leaf
with documentation, unit and range) or :func:`section` (a nested dataclass). The strict
YAML loader in ``loctool.formats.config`` reads this metadata; nothing here does I/O.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, TypeVar

T = TypeVar("T")


def param(
    default: Any,
    doc: str,
    *,
    unit: str | None = None,
    min: float | None = None,
    max: float | None = None,
    min_exclusive: bool = False,
    choices: tuple[Any, ...] | None = None,
) -> Any:
    """A leaf parameter with its documentation, unit and allowed range."""
    meta = {
        "doc": doc,
        "unit": unit,
        "min": min,
        "max": max,
        "min_exclusive": min_exclusive,
        "choices": choices,
    }
    return dataclasses.field(default=default, metadata=meta)


def section(factory: Callable[[], T], doc: str) -> Any:
    """A nested config section (a frozen dataclass) with its documentation."""
    return dataclasses.field(default_factory=factory, metadata={"doc": doc, "section": True})


def to_plain(obj: Any) -> Any:
    """A config dataclass as plain dicts/lists/scalars (for run.yaml and hashing)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_plain(v) for v in obj]
    return obj
