"""Declarative parameters for the frozen stage-config dataclasses.

Every stage owns a frozen dataclass whose fields are declared with :func:`param` (a leaf
with documentation, unit and range) or :func:`section` (a nested dataclass). The strict
YAML loader in ``loctool.formats.config`` reads this metadata; nothing here does I/O.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, TypeVar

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


def require(condition: bool, message: str) -> None:
    """Raise the ValueError of a failed cross-field check in a config's ``__post_init__``
    (the strict loader turns it into a ConfigError naming the section)."""
    if not condition:
        raise ValueError(message)


def check_order(cfg: Any, low: str, high: str, strict: bool = True) -> None:
    """``cfg.low`` below ``cfg.high`` (or equal to it unless ``strict``)."""
    lo, hi = getattr(cfg, low), getattr(cfg, high)
    require(lo < hi if strict else lo <= hi,
            f"{low} ({lo:g}) must be {'<' if strict else '<='} {high} ({hi:g}); raise {high} "
            f"or lower {low}")


def check_items(cfg: Any, name: str, positive: bool = False) -> None:
    """Every value of the tuple ``cfg.name`` >= 0 (> 0 when ``positive``: a std or a size
    that is divided by)."""
    values = getattr(cfg, name)
    bad = [v for v in values if (v <= 0 if positive else v < 0)]
    require(not bad, f"{name} values must be {'> 0' if positive else '>= 0'}, got "
            f"{list(values)}")


def check_interval(cfg: Any, name: str) -> None:
    """The pair ``cfg.name`` is an interval: first value below the second."""
    lo, hi = getattr(cfg, name)
    require(lo < hi, f"{name} must be [low, high] with low < high, got [{lo:g}, {hi:g}]")


def check_levels(cfg: Any, sizes: str, distances: str) -> None:
    """Coarse-to-fine registration levels: one voxel (>= 0) and one pairing distance (> 0)
    per level, at least one level."""
    v, d = getattr(cfg, sizes), getattr(cfg, distances)
    require(len(v) > 0 and len(v) == len(d),
            f"{sizes} and {distances} need one value per level (at least one), got "
            f"{len(v)} and {len(d)}")
    check_items(cfg, sizes)
    check_items(cfg, distances, positive=True)
