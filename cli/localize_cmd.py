"""`loctool localize LOG --method ekf --map map_lines.yaml -o OUT`."""

from __future__ import annotations

import time
from pathlib import Path

import click
import numpy as np
from loctool.formats import ReadOptions, load_dataset
from loctool.formats.maps import read_line_map
from loctool.formats.plots import plot_trajectory
from loctool.formats.trajectory import write_tum
from loctool.pipeline.ekf import lost_intervals, run_ekf
from loctool.pipeline.errors import DataError, UsageError
from loctool.pipeline.geometry import yaw_to_quat
from loctool.pipeline.lines import lines_of_scans
from loctool.pipeline.metrics import localization_metrics, nis_share_inside, planar_errors, rmse
from loctool.pipeline.odometry import motion_increments, motion_source, relative_motion
from loctool.pipeline.stages import LocalizeStage
from loctool.pipeline.streams import interpolate_poses
from scipy.spatial.transform import Rotation

from .common import echo, log, resolve_config, run_folder, stage_options
from .odometry_cmd import planar_mount


def _increments(ds, cfg):
    source = motion_source(ds, cfg.odometry.source)
    log.info("motion from %s", source)
    return motion_increments(ds, cfg.robot, source)


def _scans_in_odometry(ds, cfg, log_path):
    """The scan stream, the indices and stamps of its scans inside the odometry's time
    range (the others cannot be predicted to), and the odometry increments."""
    scans = ds.require("scan")
    stamps = np.array(scans.stamps)
    inc = _increments(ds, cfg)
    inside = (stamps >= inc.stamps[0]) & (stamps <= inc.stamps[-1])
    if (~inside).any():
        log.warning("%d scan(s) outside the odometry's time range are not localized",
                    int((~inside).sum()))
    if inside.sum() < 2:
        raise DataError(f"{log_path}: fewer than two scans inside the odometry's time range")
    return scans, np.nonzero(inside)[0], stamps[inside], inc


def _errors(stamps, poses, gt):
    yaw = Rotation.from_quat(np.array(gt["orientation"])).as_euler("ZYX")[:, 0]
    return planar_errors(stamps, poses, np.array(gt.stamps), np.array(gt["position"])[:, :2],
                         yaw)


def _parse_pose(text: str) -> tuple[float, float, float]:
    try:
        x, y, th = (float(v) for v in text.split(","))
    except ValueError as err:
        raise UsageError(f"--initial-pose {text!r} must be x,y,theta (m, m, rad)") from err
    return x, y, th


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--method", type=click.Choice(["ekf", "triangulation", "grid", "mcl",
                                            "topological"]), required=True,
              help="ekf: Kalman filter on a line map; triangulation: three-beacon ToTal fixes; "
                   "grid: Markov localization on an (x, y, θ) grid; mcl: particle filter; "
                   "topological: Markov localization over a topological map's nodes.")
@click.option("--map", "map_path", required=True, type=click.Path(exists=True, dir_okay=False,
              path_type=Path), help="The map: map_lines.yaml (ekf; grid and mcl rasterise "
              "it), a beacon map or world.yaml (triangulation, ekf), a map_server map.yaml or "
              "world.yaml (grid, mcl), a topological map (topological). The kind is "
              "recognised from the file's keys.")
@click.option("--initial-pose", "initial_pose", default=None, metavar="X,Y,THETA",
              help="Initial pose in the map frame (m, m, rad), or `triangulation` (a "
                   "three-beacon fix from --beacons seeds the filter).")
@click.option("--beacons", "beacons_path", default=None, type=click.Path(
              exists=True, dir_okay=False, path_type=Path),
              help="Beacon map (or world file) for --initial-pose triangulation.")
@click.option("--snapshots", default="0,5,20", metavar="T1,T2,...",
              help="grid, mcl: belief_*.png at these times (s from the first scan).")
@stage_options
def localize(log_path: Path, method: str, map_path: Path, initial_pose, beacons_path,
             snapshots, configs, overrides, out, seed, force) -> None:
    """Localize the robot of LOG in a map.

    ekf and triangulation start from a known pose (--initial-pose, the config, or the first
    ground-truth pose); grid and mcl start from an unknown pose (global localization)
    unless --initial-pose is given; topological starts uniform over the nodes."""
    cfg = resolve_config(LocalizeStage, configs, overrides)
    ek = cfg.ekf
    seed_fix = initial_pose == "triangulation"
    if seed_fix and beacons_path is None:
        raise UsageError("--initial-pose triangulation needs --beacons BEACONS.yaml")
    given_pose = _parse_pose(initial_pose) if initial_pose not in (None, "triangulation") \
        else None
    with run_folder(out, "localize", cfg, inputs=[log_path, map_path] + (
                    [beacons_path] if beacons_path else []), seed=seed,
                    force=force) as rf:
        from loctool.formats.maps import map_kind, read_beacon_map

        kind = map_kind(map_path)
        if method in ("grid", "mcl", "topological"):
            _multi(rf, method, kind, log_path, map_path, given_pose, snapshots, cfg, seed)
            return
        use_beacons = method == "triangulation" or kind in ("beacons", "world")
        if use_beacons:
            beacons = read_beacon_map(map_path)
            if method == "ekf":
                log.info("%s holds beacons: the range-bearing EKF", map_path)
        elif kind == "lines":
            lmap, cred, _ = read_line_map(map_path)
        else:
            raise UsageError(f"--method {method} cannot use the {kind} map {map_path}; give "
                             "a line map (map_lines.yaml) or a beacon map")
        ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
        scans, scan_idx, stamps, inc = _scans_in_odometry(ds, cfg, log_path)
        deltas, dcov = relative_motion(inc, stamps)
        L = lines_of_scans(scans, cfg.lines, np.random.default_rng(seed))
        remap = np.full(len(scans), -1)
        remap[scan_idx] = np.arange(scan_idx.size)
        from loctool.pipeline.lines import Lines

        sel = remap[L.scan] >= 0
        L = Lines(remap[L.scan[sel]], L.alpha[sel], L.r[sel], L.cov[sel], L.p0[sel],
                  L.p1[sel], L.n_points[sel])
        mnt = planar_mount(ds, cfg.robot, scans)
        gt = ds.get("ground_truth")
        if seed_fix:
            from loctool.formats.maps import read_beacon_map
            from loctool.pipeline.beacons import global_fix

            det, bcfg = _detections(scans, scan_idx, cfg)
            bmap = read_beacon_map(beacons_path)[:, :2]
            k0, found = None, None
            for k in np.unique(det.scan)[:200]:
                m_ = det.scan == k
                found = global_fix(det.range[m_], det.bearing[m_], bmap, mnt, bcfg)
                if found is not None:
                    k0 = int(k)
                    break
            if found is None:
                raise DataError("no three-beacon fix in the first scans: give --initial-pose "
                                "x,y,theta")
            log.info("initial pose from a ToTal fix at scan %d: %s", k0, np.round(found[0], 3))
            # start the filter at that scan
            stamps, deltas, dcov = stamps[k0:], deltas[k0:], dcov[k0:]
            deltas[0] = 0.0
            keep = L.scan >= k0
            L = Lines(L.scan[keep] - k0, L.alpha[keep], L.r[keep], L.cov[keep], L.p0[keep],
                      L.p1[keep], L.n_points[keep])
            scan_idx = scan_idx[k0:]
            given_pose = found[0]
        if given_pose is not None:
            x0 = np.array(given_pose)
        elif ek.initial_pose is not None:
            x0 = np.array(ek.initial_pose)
        elif gt is not None:
            a = interpolate_poses(np.array(gt.stamps), np.array(gt["position"]),
                                  np.array(gt["orientation"]), stamps[:1], 10**9)
            x0 = np.array([a.position[0, 0], a.position[0, 1],
                           Rotation.from_quat(a.orientation[0]).as_euler("ZYX")[0]])
            log.info("initial pose from the first ground-truth pose: %s", np.round(x0, 3))
        else:
            raise UsageError("give the initial pose: --initial-pose x,y,theta (or "
                             "ekf.initial_pose); the log has no ground truth to take it from")
        P0 = np.diag(np.square(ek.initial_sigma))
        if seed_fix:
            P0 = found[1] + np.diag([1e-6, 1e-6, 1e-6])
        if method == "triangulation":
            _triangulation(rf, ds, scans, scan_idx, stamps, deltas, beacons, mnt, x0, cfg)
            return
        if use_beacons:
            _beacon_ekf(rf, ds, scans, scan_idx, stamps, deltas, dcov, beacons, mnt, x0, P0,
                        cfg)
            return
        t0 = time.perf_counter()
        res = run_ekf(stamps, deltas, dcov, L, lmap, cred, mnt, x0, P0, ek)
        dt = time.perf_counter() - t0
        segs = np.column_stack([lmap.p0, lmap.p1])
        segs = segs[np.all(np.isfinite(segs), axis=1)]
        _write_ekf(rf, ds, stamps, res, dt, method, segs, len(lmap))


def _snapshot_times(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError as err:
        raise UsageError(f"--snapshots {text!r} must be comma-separated seconds") from err


def _truth_fn(ds):
    """stamps -> (S, 3) true planar poses, or None without ground truth."""
    gt = ds.get("ground_truth")
    if gt is None or len(gt) < 2:
        return lambda stamps: None

    def at(stamps):
        a = interpolate_poses(np.array(gt.stamps), np.array(gt["position"]),
                              np.array(gt["orientation"]), stamps, 10**9)
        yaw = Rotation.from_quat(a.orientation).as_euler("ZYX")[:, 0]
        return np.column_stack([a.position[:, :2], yaw])
    return at


def _multi(rf, method, kind, log_path, map_path, given_pose, snapshots, cfg, seed) -> None:
    """grid, mcl and topological: the multi-hypothesis methods."""
    snaps = _snapshot_times(snapshots)
    if method == "topological":
        from .localize_topo import run_topological

        run_topological(rf, kind, log_path, map_path, cfg)
        return
    from .localize_grid import load_grid, run_multi

    grid = load_grid(map_path, kind, method, cfg)
    ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
    scans, scan_idx, stamps, inc = _scans_in_odometry(ds, cfg, log_path)
    deltas, _ = relative_motion(inc, stamps)
    mnt = planar_mount(ds, cfg.robot, scans)
    run_multi(rf, method, ds, scans, scan_idx, stamps, deltas, grid, mnt, given_pose,
              _truth_fn(ds), cfg, seed, snaps)


def _write_ekf(rf, ds, stamps, res, dt, method, segs, n_map) -> None:
    """trajectory.tum, covariances.npy, metrics.json, localize.png of an EKF run."""
    gt = ds.get("ground_truth")
    pos = np.column_stack([res.poses[:, :2], np.zeros(len(stamps))])
    write_tum(rf.path("trajectory.tum"), stamps, pos, yaw_to_quat(res.poses[:, 2]))
    np.save(rf.path("covariances.npy"), res.covariances)
    upd = res.nis_dof > 0
    metrics = {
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
    if gt is not None and len(gt) > 1:
        i_e, e = _errors(stamps, res.poses, gt)
        metrics.update(localization_metrics(e, res.covariances[i_e]))
        truth_xy = np.array(gt["position"])[:, :2]
    rf.metrics.update(metrics)
    plot_trajectory(rf.path("localize.png"), res.poses[:, :2], res.covariances, truth_xy,
                    2.0, f"EKF on {n_map} map features", label="EKF estimate",
                    map_segments=segs)
    line = f"localized {stamps.size} scans, match rate {metrics['match_rate']:.2f}"
    if "ate_rmse_m" in metrics:
        line += f", ATE {metrics['ate_rmse_m']:.3f} m"
    echo(line + f"; {rf.out}")


def _detections(scans, scan_idx, cfg):
    """Beacons in the scans, and the beacon config with the bearing noise it implies."""
    from loctool.pipeline.beacons import detect_in_scans

    det, bcfg = detect_in_scans(scans, scan_idx, cfg.beacons)
    if bcfg.sigma_bearing != cfg.beacons.sigma_bearing:
        log.info("bearing noise %.4f rad from the beam spacing", bcfg.sigma_bearing)
    return det, bcfg


def _beacon_ekf(rf, ds, scans, scan_idx, stamps, deltas, dcov, beacons, mount, x0, P0,
                cfg) -> None:
    """--method ekf with a beacon map: range-bearing updates."""
    from loctool.pipeline.ekf import run_beacon_ekf

    det, bcfg = _detections(scans, scan_idx, cfg)
    t0 = time.perf_counter()
    res = run_beacon_ekf(stamps, deltas, dcov, det.scan, det.range, det.bearing,
                         beacons[:, :2], mount, x0, P0, cfg.ekf, bcfg.sigma_range,
                         bcfg.sigma_bearing)
    dt = time.perf_counter() - t0
    _write_ekf(rf, ds, stamps, res, dt, "ekf-beacons", None, len(beacons))


def _triangulation(rf, ds, scans, scan_idx, stamps, deltas, beacons, mount, x0, cfg) -> None:
    """--method triangulation: ToTal fixes from detected beacons, odometry in between."""
    from loctool.pipeline.beacons import triangulate_run

    det, bcfg = _detections(scans, scan_idx, cfg)
    poses, covs, fixed = triangulate_run(stamps, deltas, det, beacons[:, :2], mount, x0, bcfg)
    pos3 = np.column_stack([poses[:, :2], np.zeros(len(stamps))])
    write_tum(rf.path("trajectory.tum"), stamps, pos3, yaw_to_quat(poses[:, 2]))
    np.save(rf.path("covariances.npy"), covs)
    metrics = {"method": "triangulation", "scans": int(stamps.size),
               "fixes": int(fixed.sum()), "fix_rate": float(fixed.mean()),
               "detections": int(det.scan.size), "beacons_in_map": int(len(beacons))}
    gt = ds.get("ground_truth")
    truth_xy = None
    if gt is not None and len(gt) > 1:
        i_e, e = _errors(stamps, poses, gt)
        metrics.update(ate_rmse_m=rmse(e[:, :2]))
        f = fixed[i_e]
        if f.any():
            fm = localization_metrics(e[f], covs[i_e][f])
            metrics.update(ate_rmse_fixes_m=fm["ate_rmse_m"], nees_mean=fm.get("nees_mean"),
                           nees_share_inside_95=fm.get("nees_share_inside_95"))
        truth_xy = np.array(gt["position"])[:, :2]
    rf.metrics.update(metrics)
    plot_trajectory(rf.path("localize.png"), poses[:, :2], None, truth_xy, 2.0,
                    f"triangulation: {int(fixed.sum())} fixes from {len(beacons)} beacons",
                    label="triangulation")
    echo(f"triangulation: {int(fixed.sum())} fixes in {stamps.size} scans"
         + (f", ATE {metrics['ate_rmse_m']:.3f} m" if "ate_rmse_m" in metrics else ""))
