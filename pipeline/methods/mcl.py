"""`--method mcl`: Monte Carlo localization (particle filter; global start, recovery)."""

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
from ..mcl import MclConfig, run_mcl
from ..progress import Progress
from ..results import StageResult
from ..sensors import truth_at


def run(req: LocalizeRequest, cfg: Any, rng: np.random.Generator, progress: Progress
        ) -> StageResult:
    """MCL over the log's scans (from --initial-pose, else a global start)."""
    mc: MclConfig = cfg.mcl
    grid = occupancy(req.map, mc.map_resolution, resample=False)
    b = beam_inputs(req, cfg, "mcl", mc.beams, mc.initial_sigma)
    res = run_mcl(b.motion.deltas, b.angles, b.ranges, b.range_max, grid, mc, rng, b.initial,
                  (b.mount[0], b.mount[1]), snapshot_scans(b.motion.stamps, req.snapshot_s),
                  progress)
    return filter_run_result("mcl", res, b.motion.stamps, path_distance(b.motion.deltas),
                             truth_at(req.dataset, b.motion.stamps), grid, "particles",
                             mc.convergence)


METHOD = LocalizationMethod(
    name="mcl", help="Monte Carlo localization (particle filter)",
    map_kinds=("grid", "world", "lines"),
    sections=(("mcl", MclConfig, "Monte Carlo localization"),),
    run=run)
