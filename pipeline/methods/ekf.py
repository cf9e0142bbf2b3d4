"""`--method ekf`: the chapter's EKF on a line map, or with range–bearing beacon observations
when the map holds beacons (a beacon map or a world file)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..beacons import BeaconConfig, detections
from ..ekf import EkfConfig, EkfResult, lost_intervals, run_beacon_ekf, run_ekf
from ..errors import DataError
from ..gridmap import rasterise_segments, select_beams
from ..lines import Lines, LinesConfig, lines_of_scans
from ..localization import (
    KnownStart,
    LocalizationMethod,
    LocalizeRequest,
    associated_errors,
    known_start,
    trajectory_figure,
)
from ..mapfit import Assessment, ConvergenceConfig, MapFit, assess
from ..metrics import localization_metrics, nis_share_inside
from ..progress import Progress
from ..results import StageResult, Trajectory
from ..sensors import ScanMotion, check_profile, planar_mount, scan_motion
from ..streams import Dataset

#: beams of each scan the map fit is scored on (as many as MCL and grid use by default)
FIT_BEAMS = 60


def _scan_lines(motion: ScanMotion, cfg: LinesConfig, rng: np.random.Generator, first: int
                ) -> Lines:
    """The line features of every scan, indexed by the scans of the motion selection from
    ``first`` on."""
    L = lines_of_scans(motion.scans, cfg, rng)
    remap = np.full(len(motion.scans), -1)
    remap[motion.index] = np.arange(motion.index.size)
    sel = remap[L.scan] >= first
    return Lines(remap[L.scan[sel]] - first, L.alpha[sel], L.r[sel], L.cov[sel], L.p0[sel],
                 L.p1[sel], L.n_points[sel])


def run(req: LocalizeRequest, cfg: Any, rng: np.random.Generator, progress: Progress
        ) -> StageResult:
    """Localize the log's scans with the EKF from a known start."""
    ds, m = req.dataset, req.map
    if m.kind == "lines":
        check_profile(ds, cfg.robot, cfg.lines)
    motion = scan_motion(ds, cfg.robot, cfg.odometry.source)
    mount = planar_mount(ds, cfg.robot, motion.scans)
    start = known_start(req, motion, mount, cfg.ekf.initial_pose, cfg.ekf.initial_sigma,
                        cfg.beacons)
    t0 = time.perf_counter()
    if m.kind == "lines":
        if m.line_map is None or m.credibility is None:
            raise DataError(f"{m.source}: no line map")
        L = _scan_lines(motion, cfg.lines, rng, start.first)
        s = start.motion
        res = run_ekf(s.stamps, s.deltas, s.delta_covs, L, m.line_map, m.credibility, mount,
                      start.pose, start.covariance, cfg.ekf, progress)
        segs = np.column_stack([m.line_map.p0, m.line_map.p1])
        segs = segs[np.all(np.isfinite(segs), axis=1)]
        out = _result(ds, start, res, time.perf_counter() - t0, "ekf", segs, len(m.line_map))
        if len(segs):
            _add_map_fit(out, s, mount, segs, res.poses, cfg.ekf.convergence)
        _assess(out, res, cfg.ekf.convergence, "of the observed lines matched to the map")
        return out
    if m.beacons is None:
        raise DataError(f"{m.source}: no beacons")
    res = _beacon_run(start, m.beacons, mount, cfg.ekf, cfg.beacons, progress)
    out = _result(ds, start, res, time.perf_counter() - t0, "ekf-beacons", None,
                  len(m.beacons))
    _assess(out, res, cfg.ekf.convergence, "of the observed beacons matched to the map")
    return out


def _assess(out: StageResult, res: EkfResult, cc: ConvergenceConfig, words: str) -> None:
    """metrics.json's localized and its reason (the EKF starts converged; lost as its
    monitor says; fit: the match rate), and the run's one warning line when not: a line
    map that explains less than converged_fit of the beams at the poses fails it too."""
    v = assess(0, res.lost, out.metrics["match_rate"], cc, words)
    beams = out.metrics.get("map_fit_median")
    if v.localized and beams is not None and beams < cc.converged_fit:
        v = Assessment(False, f"the map explains only {beams:.0%} of the beams at its poses "
                       f"(median; converged_fit {cc.converged_fit:.0%}): the filter is lost "
                       "or the map does not match the log; check the initial pose and the map")
    out.metrics.update(v.metrics())
    out.warnings.extend(v.warnings(out.metrics["method"]))
    if not v.localized:
        out.summary += " (not localized)"


def _add_map_fit(out: StageResult, motion: ScanMotion, mount: tuple[float, float, float],
                 segs: np.ndarray, poses: np.ndarray, cc: ConvergenceConfig) -> None:
    """metrics.json's map fit of the scans at the EKF's poses against the line map's
    segments (rasterised at 5 cm): the share of the beams the map explains."""
    grid = rasterise_segments(segs, 0.05)
    ang, rng_, rmax = select_beams(motion.scans, motion.index, FIT_BEAMS, mount[2])
    fitter = MapFit(grid, cc.fit_tolerance, float(np.nanmax(rmax)), (mount[0], mount[1]))
    fit = np.array([fitter.score(poses[k], ang[k], rng_[k])[0] for k in range(len(poses))])
    ok = np.isfinite(fit)
    med = float(np.median(fit[ok])) if ok.any() else None
    low = float((fit[ok] < cc.converged_fit).mean()) if ok.any() else None
    out.metrics.update(map_fit_median=med, map_fit_low_share=low)


def _beacon_run(start: KnownStart, beacons: np.ndarray, mount: tuple[float, float, float],
                ek: EkfConfig, bc: BeaconConfig, progress: Progress) -> EkfResult:
    """The EKF with range–bearing updates of the detected beacons."""
    s = start.motion
    det, bcfg = detections(s.scans, s.index, bc)
    return run_beacon_ekf(s.stamps, s.deltas, s.delta_covs, det.scan, det.range, det.bearing,
                          beacons[:, :2], mount, start.pose, start.covariance, ek,
                          bcfg.sigma_range, bcfg.sigma_bearing, progress)


def _result(ds: Dataset, start: KnownStart, res: EkfResult, dt: float, method: str,
            segs: np.ndarray | None, n_map: int) -> StageResult:
    """trajectory, covariances, metrics and localize.png of an EKF run."""
    stamps = start.motion.stamps
    upd = res.nis_dof > 0
    metrics: dict[str, Any] = {
        "method": method, "scans": int(stamps.size), "updates": int(upd.sum()),
        "match_rate": float(res.matched.sum() / max(res.observed.sum(), 1)),
        "rejected_matches": int(res.rejected.sum()),
        "nis_mean_normalised": float(np.nanmean(res.nis[upd] / res.nis_dof[upd]))
        if upd.any() else None,
        "nis_share_inside_95": nis_share_inside(res.nis, res.nis_dof),
        "lost_intervals_ns": lost_intervals(stamps, res.lost),
        "steps_per_second": stamps.size / dt if dt > 0 else None,
    }
    truth_xy = None
    gt = ds.get("ground_truth")
    if gt is not None and len(gt) > 1:
        i_e, e = associated_errors(stamps, res.poses, gt)
        metrics.update(localization_metrics(e, res.covariances[i_e]))
        truth_xy = np.asarray(gt["position"])[:, :2]
    line = f"localized {stamps.size} scans, match rate {metrics['match_rate']:.2f}"
    if "ate_rmse_m" in metrics:
        line += f", ATE {metrics['ate_rmse_m']:.3f} m"
    fig = trajectory_figure(res.poses, res.covariances, truth_xy,
                            f"EKF on {n_map} map features", "EKF estimate", segs)
    return StageResult(metrics, line, Trajectory.planar(stamps, res.poses), covariances=
                       res.covariances, figures={"localize.png": fig})


METHOD = LocalizationMethod(
    name="ekf", help="Kalman filter on a line map (or beacons: a beacon map or world file)",
    map_kinds=("lines", "beacons", "world"),
    sections=(("lines", LinesConfig, "line extraction"),
              ("ekf", EkfConfig, "EKF localization on a line map"),
              ("beacons", BeaconConfig, "beacon detection and triangulation")),
    run=run)
