"""`--method grid`: Markov localization over an (x, y, θ) grid (global start, recovery)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ..filters import filter_run_result, snapshot_scans
from ..gridmap import select_beams
from ..localization import LocalizationMethod, LocalizeRequest, occupancy, path_distance
from ..markov import GridMarkovConfig, run_grid
from ..progress import Progress
from ..results import StageResult
from ..sensors import planar_mount, scan_motion, truth_at

log = logging.getLogger("loctool")


def run(req: LocalizeRequest, cfg: Any, rng: np.random.Generator, progress: Progress
        ) -> StageResult:
    """Grid Markov localization of the log's scans (from --initial-pose, else uniform)."""
    gc: GridMarkovConfig = cfg.grid
    grid = occupancy(req.map, gc.resolution, resample=True)
    ds = req.dataset
    motion = scan_motion(ds, cfg.robot, cfg.odometry.source)
    mount = planar_mount(ds, cfg.robot, motion.scans)
    ang, rng_, rmax = select_beams(motion.scans, motion.index, gc.beams, mount[2])
    initial = None if req.initial_pose is None else (np.asarray(req.initial_pose, float),
                                                     np.asarray(gc.initial_sigma))
    log.info("grid localization from %s over %d scans (%d beams each)",
             "an unknown start" if initial is None else f"pose {list(req.initial_pose or ())}",
             motion.stamps.size, gc.beams)
    ok = np.isfinite(rng_)
    ex = np.where(ok, mount[0] + rng_ * np.cos(ang), np.nan)
    ey = np.where(ok, mount[1] + rng_ * np.sin(ang), np.nan)
    res = run_grid(motion.deltas, ex, ey, float(np.nanmax(rmax)), grid, gc, initial,
                   snapshot_scans(motion.stamps, req.snapshot_s), progress)
    return filter_run_result("grid", res, motion.stamps, path_distance(motion.deltas),
                             truth_at(ds, motion.stamps), grid, "cells")


METHOD = LocalizationMethod(
    name="grid", help="Markov localization on an (x, y, θ) grid",
    map_kinds=("grid", "world", "lines"),
    sections=(("grid", GridMarkovConfig, "grid Markov localization"),),
    run=run)
