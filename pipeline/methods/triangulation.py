"""`--method triangulation`: three-beacon ToTal fixes from the detected beacons, the odometry
in between (no filter)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..beacons import BeaconConfig, detections, triangulate_run
from ..ekf import EkfConfig
from ..errors import DataError
from ..localization import (
    LocalizationMethod,
    LocalizeRequest,
    associated_errors,
    known_start,
    trajectory_figure,
)
from ..mapfit import Assessment
from ..metrics import localization_metrics, rmse
from ..progress import Progress
from ..results import StageResult, Trajectory
from ..sensors import planar_mount, scan_motion


def run(req: LocalizeRequest, cfg: Any, rng: np.random.Generator, progress: Progress
        ) -> StageResult:
    """A pose per scan from ToTal fixes (the start from --initial-pose, the config's
    ekf.initial_pose or the first ground-truth pose, as the EKF's)."""
    ds, beacons = req.dataset, req.map.beacons
    if beacons is None:
        raise DataError(f"{req.map.source}: no beacons")
    motion = scan_motion(ds, cfg.robot, cfg.odometry.source)
    mount = planar_mount(ds, cfg.robot, motion.scans)
    start = known_start(req, motion, mount, cfg.ekf.initial_pose, cfg.ekf.initial_sigma,
                        cfg.beacons)
    s = start.motion
    det, bcfg = detections(s.scans, s.index, cfg.beacons)
    poses, covs, fixed = triangulate_run(s.stamps, s.deltas, det, beacons[:, :2], mount,
                                         start.pose, bcfg)
    metrics: dict[str, Any] = {
        "method": "triangulation", "scans": int(s.stamps.size), "fixes": int(fixed.sum()),
        "fix_rate": float(fixed.mean()), "detections": int(det.scan.size),
        "beacons_in_map": int(len(beacons))}
    truth_xy = None
    gt = ds.get("ground_truth")
    if gt is not None and len(gt) > 1:
        i_e, e = associated_errors(s.stamps, poses, gt)
        metrics.update(ate_rmse_m=rmse(e[:, :2]))
        f = fixed[i_e]
        if f.any():
            fm = localization_metrics(e[f], covs[i_e][f])
            metrics.update(ate_rmse_fixes_m=fm["ate_rmse_m"], nees_mean=fm.get("nees_mean"),
                           nees_share_inside_95=fm.get("nees_share_inside_95"))
        truth_xy = np.asarray(gt["position"])[:, :2]
    line = f"triangulation: {int(fixed.sum())} fixes in {s.stamps.size} scans"
    if "ate_rmse_m" in metrics:
        line += f", ATE {metrics['ate_rmse_m']:.3f} m"
    verdict = (Assessment(True, f"three beacons fixed the pose at {int(fixed.sum())} scans "
                          f"({fixed.mean():.0%})") if fixed.any() else
               Assessment(False, "no three-beacon fix: the map's beacons were never seen three "
                          "at a time (wrong beacon map, or beacons.* detection settings)"))
    metrics.update(verdict.metrics())
    fig = trajectory_figure(poses, None, truth_xy, f"triangulation: {int(fixed.sum())} fixes "
                            f"from {len(beacons)} beacons", "triangulation")
    return StageResult(metrics, line, Trajectory.planar(s.stamps, poses), covariances=covs,
                       figures={"localize.png": fig}, warnings=verdict.warnings("triangulation"))


METHOD = LocalizationMethod(
    name="triangulation", help="three-beacon ToTal fixes (a beacon map or world file)",
    map_kinds=("beacons", "world"),
    sections=(("ekf", EkfConfig, "EKF localization on a line map (its initial_pose and "
               "initial_sigma start triangulation too)"),
              ("beacons", BeaconConfig, "beacon detection and triangulation")),
    run=run)
