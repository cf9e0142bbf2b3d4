"""The `loctool lines` stage as one call: the line features of every laser scan of a log,
lines.csv as a table, the figure of a few scans, the extraction's speed.

(Not in lines.py: results.py imports linemap.py, which imports lines.py.)
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .lines import Lines, LinesConfig, lines_of_scans
from .progress import Progress, no_progress
from .results import Figure, StageResult, Table
from .streams import Dataset, Stream

#: lines.csv's columns and their formats: what the file always held ("%.9g", "\n" rows)
LINES_CSV = {"stamp_ns": "%d", "alpha": "%.9g", "r": "%.9g", "cov_aa": "%.9g",
             "cov_ar": "%.9g", "cov_rr": "%.9g", "x0": "%.9g", "y0": "%.9g", "x1": "%.9g",
             "y1": "%.9g", "n_points": "%d"}


def extract_lines(ds: Dataset, cfg: LinesConfig, rng: np.random.Generator | None = None,
                  progress: Progress = no_progress) -> StageResult:
    """`loctool lines`: (α, r) lines with covariance from every scan of ``ds`` (``rng``
    for RANSAC), lines.csv, lines.png and the lines per scan and the time per scan."""
    scans = ds.require("scan")
    t0 = time.perf_counter()
    L = lines_of_scans(scans, cfg, rng, progress=progress)
    dt = time.perf_counter() - t0
    n = len(scans)
    per_scan = np.bincount(L.scan, minlength=n)
    ms = 1000 * dt / max(n, 1)
    metrics: dict[str, Any] = {
        "extractor": cfg.extractor, "scans": n, "lines": len(L),
        "lines_per_scan": float(per_scan.mean()),
        "lines_per_scan_max": int(per_scan.max()) if n else 0, "time_per_scan_ms": ms,
        "scans_per_second": n / dt if dt > 0 else None}
    summary = (f"{len(L)} lines from {n} scans ({per_scan.mean():.1f} per scan, "
               f"{ms:.2f} ms per scan)")
    return StageResult(metrics, summary, tables={"lines.csv": lines_table(scans, L)},
                       figures={"lines.png": _figure(scans, L)})


def lines_table(scans: Stream, L: Lines) -> Table:
    """lines.csv: each line's scan stamp, (α, r), its covariance, end points, point count."""
    values = [np.asarray(scans.stamps)[L.scan], L.alpha, L.r, L.cov[:, 0, 0], L.cov[:, 0, 1],
              L.cov[:, 1, 1], L.p0[:, 0], L.p0[:, 1], L.p1[:, 0], L.p1[:, 1], L.n_points]
    return Table(dict(zip(LINES_CSV, values)), dict(LINES_CSV))


def _figure(scans: Stream, L: Lines) -> Figure:
    """Four scans spread over the log, their valid points and the lines found in each."""
    n = len(scans)
    picks: NDArray[np.int64] = (np.unique(np.linspace(0, n - 1, 4).astype(int)) if n
                                else np.zeros(0, np.int64))
    shown, segs = [], []
    for k in picks:
        sc = scans.scan(int(k))
        ok = sc.valid
        a = sc.angles[ok]
        shown.append((f"scan {k} ({sc.stamp_ns * 1e-9:.2f} s)", sc.ranges[ok] * np.cos(a),
                      sc.ranges[ok] * np.sin(a)))
        m = L.scan == k
        segs.append(np.column_stack([L.p0[m], L.p1[m]]))
    return Figure("lines", {"scans": shown, "lines": segs})
