"""Helpers shared by the benchmark scripts (not part of the installed package)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from loctool.formats import ReadOptions, load_dataset
from loctool.formats.config import load_config
from loctool.pipeline.odometry import relative_motion
from loctool.pipeline.sensors import motion_increments_of, truth_at


def best_of(fn: Callable[[], object], repeat: int = 5) -> float:
    """Median wall time of ``fn`` over ``repeat`` runs, in seconds."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def side_by_side(a: Callable[[], object], b: Callable[[], object], repeat: int = 5
                 ) -> tuple[float, float, float]:
    """Alternate a and b ``repeat`` times; (median a, median b, median of the ratios a/b).

    The machines are noisy, so both run in the same process, interleaved.
    """
    ta, tb, ratios = [], [], []
    for _ in range(repeat):
        t = time.perf_counter()
        a()
        x = time.perf_counter() - t
        t = time.perf_counter()
        b()
        y = time.perf_counter() - t
        ta.append(x)
        tb.append(y)
        ratios.append(x / y)
    return statistics.median(ta), statistics.median(tb), statistics.median(ratios)


def load_run(log, stage_cls):
    """A log's scan stream, scan stamps, odometry between scans, true planar poses at the
    scans (None without ground truth) and the odometry increments, as the commands see
    them (`odometry.source` honoured, pipeline.sensors' rules)."""
    cfg = load_config(stage_cls, [], [])
    ds = load_dataset(log, ReadOptions(cfg.ingest, cfg.robot))
    scans = ds.require("scan")
    stamps = np.array(scans.stamps)
    inc = motion_increments_of(ds, cfg.robot, cfg.odometry.source)
    deltas, _ = relative_motion(inc, stamps)
    return scans, stamps, deltas, truth_at(ds, stamps), inc
