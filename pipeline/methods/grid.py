"""`--method grid`: Markov localization over an (x, y, θ) grid (global start, recovery)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..filters import filter_run_result, snapshot_scans
from ..localization import (
    LocalizationMethod,
    LocalizeRequest,
    beam_inputs,
    occupancy,
    path_distance,
)
from ..markov import GridMarkovConfig, run_grid
from ..progress import Progress
from ..results import StageResult
from ..sensors import truth_at


def run(req: LocalizeRequest, cfg: Any, rng: np.random.Generator, progress: Progress
        ) -> StageResult:
    """Grid Markov localization of the log's scans (from --initial-pose, else uniform)."""
    gc: GridMarkovConfig = cfg.grid
    grid = occupancy(req.map, gc.resolution, resample=True)
    b = beam_inputs(req, cfg, "grid", gc.beams, gc.initial_sigma)
    ok = np.isfinite(b.ranges)
    ex = np.where(ok, b.mount[0] + b.ranges * np.cos(b.angles), np.nan)
    ey = np.where(ok, b.mount[1] + b.ranges * np.sin(b.angles), np.nan)
    res = run_grid(b.motion.deltas, ex, ey, b.range_max, grid, gc, b.initial,
                   snapshot_scans(b.motion.stamps, req.snapshot_s), progress)
    return filter_run_result("grid", res, b.motion.stamps, path_distance(b.motion.deltas),
                             truth_at(req.dataset, b.motion.stamps), grid, "cells", gc.convergence)


METHOD = LocalizationMethod(
    name="grid", help="Markov localization on an (x, y, θ) grid",
    map_kinds=("grid", "world", "lines"),
    sections=(("grid", GridMarkovConfig, "grid Markov localization"),),
    run=run)
