"""Helpers shared by the benchmark scripts (not part of the installed package)."""

from __future__ import annotations

import statistics
import time
from typing import Callable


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
