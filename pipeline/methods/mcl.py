"""`--method mcl`: Monte Carlo localization (particle filter; global start, recovery)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ..filters import filter_run_result, snapshot_scans
from ..gridmap import select_beams
from ..localization import LocalizationMethod, LocalizeRequest, occupancy, path_distance
from ..mcl import MclConfig, run_mcl
from ..progress import Progress
from ..results import StageResult
from ..sensors import planar_mount, scan_motion, truth_at

log = logging.getLogger("loctool")


def run(req: LocalizeRequest, cfg: Any, rng: np.random.Generator, progress: Progress
        ) -> StageResult:
    """MCL over the log's scans (from --initial-pose, else a global start)."""
    mc: MclConfig = cfg.mcl
    grid = occupancy(req.map, mc.map_resolution, resample=False)
    ds = req.dataset
    motion = scan_motion(ds, cfg.robot, cfg.odometry.source)
    mount = planar_mount(ds, cfg.robot, motion.scans)
    ang, rng_, rmax = select_beams(motion.scans, motion.index, mc.beams, mount[2])
    initial = None if req.initial_pose is None else (np.asarray(req.initial_pose, float),
                                                     np.asarray(mc.initial_sigma))
    log.info("mcl localization from %s over %d scans (%d beams each)",
             "an unknown start" if initial is None else f"pose {list(req.initial_pose or ())}",
             motion.stamps.size, mc.beams)
    res = run_mcl(motion.deltas, ang, rng_, float(np.nanmax(rmax)), grid, mc, rng, initial,
                  (mount[0], mount[1]), snapshot_scans(motion.stamps, req.snapshot_s),
                  progress)
    return filter_run_result("mcl", res, motion.stamps, path_distance(motion.deltas),
                             truth_at(ds, motion.stamps), grid, "particles")


METHOD = LocalizationMethod(
    name="mcl", help="Monte Carlo localization (particle filter)",
    map_kinds=("grid", "world", "lines"),
    sections=(("mcl", MclConfig, "Monte Carlo localization"),),
    run=run)
