"""What `loctool calibrate` reads besides logs: the square-path tape file (the return errors
measured by hand), the logs inside `loctool simulate` folders, and the direction a
simulated run's truth.yaml records.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from loctool.pipeline.calibration import SquareRuns
from loctool.pipeline.errors import ConfigError, FormatError

from .config import read_yaml, short_repr

#: the keys of a square-path measurement file
MEASURE_KEYS = {"square_side", "wheelbase", "wheel_diameter", "cw", "ccw"}


def read_square_path_tape(path: Path, nominal: SquareRuns) -> SquareRuns:
    """A measurement YAML: square_side, wheelbase, wheel_diameter (m; each defaults to
    ``nominal``'s) and the return errors ``cw``, ``ccw`` (lists of [ex, ey] in m). Every
    value is checked (finite, lengths > 0, errors smaller than the side) as a ConfigError
    naming the file and the key."""
    data = read_yaml(path)
    if not isinstance(data, dict) or not {"square_side", "cw", "ccw"} & set(data):
        raise ConfigError(f"{path} must have square_side, wheelbase, wheel_diameter, cw and "
                          "ccw (lists of [ex, ey] in m)")
    unknown = set(data) - MEASURE_KEYS
    if unknown:
        raise ConfigError(f"unknown key `{sorted(unknown, key=str)[0]}` in {path}; valid "
                          f"keys: {', '.join(sorted(MEASURE_KEYS))}")
    L = _positive(data, "square_side", nominal.square_side, path)
    b = _positive(data, "wheelbase", nominal.wheelbase, path)
    D = _positive(data, "wheel_diameter", nominal.wheel_diameter, path)
    return replace(nominal, square_side=L, wheelbase=b, wheel_diameter=D,
                   cw=_errors(data, "cw", L, path), ccw=_errors(data, "ccw", L, path))


def _positive(data: dict[str, Any], key: str, default: float, path: Path) -> float:
    """A finite length > 0 from the measurement file (the default when absent)."""
    value = data.get(key, default)
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{path}: `{key}` must be a length in m, got {short_repr(value)}"
                          ) from err
    if not (math.isfinite(out) and out > 0):
        raise ConfigError(f"{path}: `{key}` must be a finite length > 0 m, got "
                          f"{short_repr(value)}")
    return out


def _errors(data: dict[str, Any], key: str, side: float, path: Path) -> np.ndarray:
    """The return-position errors (n, 2) [ex, ey] of one direction: finite, and smaller
    than the square's side (UMBmark's geometry assumes small errors; 1e300 is a typo)."""
    rows = data.get(key) or []
    if not isinstance(rows, list):
        raise ConfigError(f"{path}: `{key}` must be a list of [ex, ey] in m, got "
                          f"{short_repr(rows)}")
    out = []
    for i, e in enumerate(rows):
        try:
            ex, ey = (float(v) for v in e)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{path}: `{key}[{i}]`: each error must be [ex, ey] in m, got "
                              f"{short_repr(e)}") from err
        if not (math.isfinite(ex) and math.isfinite(ey)):
            raise ConfigError(f"{path}: `{key}[{i}]` must be finite, got {short_repr(e)}")
        if math.hypot(ex, ey) >= side:
            raise ConfigError(f"{path}: `{key}[{i}]` = {short_repr(e)} m is not smaller than "
                              f"the square's side ({side:g} m); check the units (m) and "
                              "square_side")
        out.append([ex, ey])
    return np.array(out).reshape(-1, 2)


def simulated_logs(inputs: Iterable[Path]) -> list[Path]:
    """Logs, and folders written by `loctool simulate` (the log of each of their run_*/)."""
    out = []
    for p in inputs:
        runs = sorted(p.glob("run_*")) if p.is_dir() else []
        if runs:
            for r in runs:
                logs = [q for q in r.iterdir() if q.name.startswith("log")]
                if logs:
                    out.append(logs[0])
        else:
            out.append(p)
    return out


def truth_direction(log_path: Path) -> str | None:
    """The direction (cw, ccw) the truth.yaml beside a simulated log records, else None; a
    damaged truth.yaml is a FormatError naming it."""
    truth = log_path.parent / "truth.yaml"
    if not truth.is_file():
        return None
    fix = ("restore it from `loctool simulate`, or delete it to take the run's direction "
           "from its odometry")
    try:
        data = read_yaml(truth)
    except ConfigError as err:
        raise FormatError(f"{err}; {fix}") from err
    if data is not None and not isinstance(data, dict):
        raise FormatError(f"{truth} is not a simulated run's truth (a mapping with "
                          f"`direction`); {fix}")
    d = (data or {}).get("direction")
    return d if d in ("cw", "ccw") else None
