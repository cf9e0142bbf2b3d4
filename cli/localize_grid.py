"""`loctool localize --method grid|mcl`: multi-hypothesis localization on an occupancy grid."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from loctool.formats.gridmap import check_grid_size, grid_from_map_file, resample_grid
from loctool.formats.plots import plot_belief, plot_trajectory
from loctool.formats.trajectory import write_tum
from loctool.pipeline.errors import UsageError
from loctool.pipeline.geometry import yaw_to_quat
from loctool.pipeline.gridmap import select_beams
from loctool.pipeline.metrics import filter_metrics, pose_errors

from .common import echo, log

GRID_KINDS = ("grid", "world", "lines")


def load_grid(map_path: Path, kind: str, method: str, cfg):
    """The occupancy grid the method runs on (rasterised from a world or line map)."""
    if kind not in GRID_KINDS:
        raise UsageError(f"--method {method} needs an occupancy grid (map.yaml), a world file "
                         f"or a line map; {map_path} is a {kind} map")
    res = cfg.grid.resolution if method == "grid" else 0.05
    grid = grid_from_map_file(map_path, kind, res)
    if method == "grid" and abs(grid.resolution - res) > 1e-9:
        log.info("map resolution %.3f m resampled to the belief's %.3f m", grid.resolution,
                 res)
        scale = grid.resolution / res
        check_grid_size(grid.shape[1] * scale, grid.shape[0] * scale,
                        f"{map_path} resampled to {res:g} m")
        grid = resample_grid(grid, res)
    return grid


def run_multi(rf, method: str, ds, scans, scan_idx, stamps, deltas, grid, mount, x0,
              truth_fn, cfg, seed, snapshot_s: tuple[float, ...]) -> None:
    """Run grid Markov or MCL and write trajectory.tum, status.csv, metrics.json and the
    belief snapshots."""
    sec = cfg.grid if method == "grid" else cfg.mcl
    ang, rng_, rmax = select_beams(scans, scan_idx, sec.beams, mount[2])
    rmax0 = float(np.nanmax(rmax))
    t_rel = (stamps - stamps[0]) * 1e-9
    snaps = tuple(sorted({int(np.searchsorted(t_rel, s)) for s in snapshot_s
                          if 0 <= s <= t_rel[-1]}))
    initial = None if x0 is None else (np.asarray(x0, float), np.asarray(sec.initial_sigma))
    log.info("%s localization from %s over %d scans (%d beams each)", method,
             "an unknown start" if x0 is None else f"pose {np.round(x0, 3).tolist()}",
             stamps.size, sec.beams)
    if method == "grid":
        from loctool.pipeline.markov import run_grid

        ok = np.isfinite(rng_)
        ex = np.where(ok, mount[0] + rng_ * np.cos(ang), np.nan)
        ey = np.where(ok, mount[1] + rng_ * np.sin(ang), np.nan)
        res = run_grid(deltas, ex, ey, rmax0, grid, sec, initial, snaps)
    else:
        from loctool.pipeline.mcl import run_mcl

        res = run_mcl(deltas, ang, rng_, rmax0, grid, sec, np.random.default_rng(seed),
                      initial, (mount[0], mount[1]), snaps)
    write_tum(rf.path("trajectory.tum"), stamps,
              np.column_stack([res.poses[:, :2], np.zeros(len(stamps))]),
              yaw_to_quat(res.poses[:, 2]))
    truth = truth_fn(stamps)
    err = pose_errors(res.poses, truth) if truth is not None else None
    unit = "cells" if method == "grid" else "particles"
    with open(rf.path("status.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["stamp_ns", "updated", "converged", "spread_m", "spread_rad", unit]
                   + (["error_m", "error_rad"] if err is not None else []))
        for k in range(stamps.size):
            row = [int(stamps[k]), int(res.updated[k]), int(res.converged[k]),
                   f"{res.spread[k, 0]:.4f}", f"{res.spread[k, 1]:.4f}", int(res.count[k])]
            if err is not None:
                row += [f"{np.hypot(*err[k, :2]):.4f}", f"{abs(err[k, 2]):.4f}"]
            w.writerow(row)
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(deltas[1:, 0], deltas[1:, 1]))])
    metrics = filter_metrics(method, res, stamps, dist, err, unit)
    rf.metrics.update(metrics)
    for k, snap in res.snapshots.items():
        tr = truth[k] if truth is not None else None
        name = rf.path(f"belief_{t_rel[k]:07.2f}s.png")
        title = f"{method}: belief at {t_rel[k]:.1f} s"
        if method == "grid":
            plot_belief(name, grid.cells, grid.resolution, grid.origin, snap[0], None, tr,
                        res.poses[k], title)
        else:
            plot_belief(name, grid.cells, grid.resolution, grid.origin, None, snap[0], tr,
                        res.poses[k], title + f" ({len(snap[0])} particles)")
    plot_trajectory(rf.path("localize.png"), res.poses[:, :2], res.covariances,
                    truth[:, :2] if truth is not None else None, 2.0,
                    f"{method}: {metrics['recoveries']} recoveries", label=f"{method} estimate",
                    map_segments=None)
    line = f"{method}: {stamps.size} scans"
    if metrics.get("converged_at_s") is not None:
        line += f", converged after {metrics['converged_at_s']:.1f} s / " \
                f"{metrics['converged_after_m']:.1f} m"
    else:
        line += ", never converged"
    if metrics.get("ate_rmse_m") is not None:
        line += f", ATE after convergence {metrics['ate_rmse_m']:.3f} m"
    echo(line + f"; {rf.out}")
