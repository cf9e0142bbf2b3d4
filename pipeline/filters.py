"""What the grid Markov and Monte Carlo filters share: the per-scan result, augmented MCL's
recovery monitor, and when an update runs (AMCL's update_min_d / update_min_a)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .geometry import compose2
from .gridmap import OccupancyGrid
from .mapfit import Assessment, ConvergenceConfig, assess, fit_metrics
from .metrics import filter_metrics, pose_errors
from .results import Figure, StageResult, Table, Trajectory

F64 = NDArray[np.float64]


@dataclass
class FilterResult:
    """Per scan: the estimate, its spread, what the filter did."""

    poses: F64                      # (S, 3) estimate (mean of the heaviest cluster)
    spread: F64                     # (S, 2) position spread (m), heading spread (rad)
    count: NDArray[np.int64]        # (S,) particles (MCL) or cells updated (grid)
    updated: NDArray[np.bool_]      # (S,) a sensor update ran at this scan
    converged: NDArray[np.bool_]    # (S,)
    recoveries: list[int] = field(default_factory=list)   # scans where recovery kicked in
    covariances: F64 = field(default_factory=lambda: np.zeros((0, 3, 3)))  # (S, 3, 3)
    snapshots: dict[int, tuple[Any, ...]] = field(default_factory=dict)
    work_s: float = 0.0             # time in the filter, excluding set-up
    fit: F64 = field(default_factory=lambda: np.zeros(0))          # (S,) map fit (NaN: none)
    fit_loglik: F64 = field(default_factory=lambda: np.zeros(0))   # (S,) per-beam log-lik
    mode_mass: F64 = field(default_factory=lambda: np.zeros(0))    # (S,) heaviest mode's mass

    @classmethod
    def blank(cls, updated: NDArray[np.bool_]) -> FilterResult:
        S = len(updated)
        return cls(np.zeros((S, 3)), np.zeros((S, 2)), np.zeros(S, np.int64), updated,
                   np.zeros(S, bool), covariances=np.zeros((S, 3, 3)),
                   fit=np.full(S, np.nan), fit_loglik=np.full(S, np.nan),
                   mode_mass=np.full(S, np.nan))


class RecoveryMonitor:
    """Augmented MCL's w_slow / w_fast over the average per-beam likelihood, with a dead
    band; the slow average never stays below the fast one (a global start's low
    likelihoods would otherwise hold it down for hundreds of updates, hiding a kidnapping
    that follows soon after)."""

    def __init__(self, alpha_slow: float, alpha_fast: float, ratio: float):
        self.a_s, self.a_f, self.ratio = alpha_slow, alpha_fast, ratio
        self.slow = self.fast = 0.0

    def update(self, w_avg: float) -> None:
        self.slow = w_avg if self.slow == 0 else self.slow + self.a_s * (w_avg - self.slow)
        self.fast = w_avg if self.fast == 0 else self.fast + self.a_f * (w_avg - self.fast)
        self.slow = max(self.slow, self.fast)

    def share(self) -> float:
        """The share of random particles (uniform belief) to add now."""
        if self.a_s <= 0 or self.slow <= 0:
            return 0.0
        return max(0.0, 1.0 - self.fast / (self.ratio * self.slow))


def accumulate_updates(deltas: F64, min_d: float, min_a: float) -> NDArray[np.bool_]:
    """Scans at which a filter update runs: the first, then whenever the motion since the
    last update exceeds ``min_d`` or ``min_a`` (AMCL's update_min_d / update_min_a)."""
    upd = np.zeros(len(deltas), bool)
    upd[0] = True
    acc = np.zeros(3)
    for k in range(1, len(deltas)):
        acc = compose2(acc, deltas[k])
        if np.hypot(acc[0], acc[1]) >= min_d or abs(acc[2]) >= min_a:
            upd[k] = True
            acc = np.zeros(3)
    return upd


# --------------------------------------------------------------------------------------------
# what a grid or MCL run hands back: status.csv, metrics, the belief figures


def snapshot_scans(stamps: NDArray[np.int64], times_s: tuple[float, ...]) -> tuple[int, ...]:
    """The scans at which belief snapshots are taken: the first at or after each time
    (seconds from the first scan) inside the run."""
    t = (stamps - stamps[0]) * 1e-9
    return tuple(sorted({int(np.searchsorted(t, s)) for s in times_s if 0 <= s <= t[-1]}))


def status_table(stamps: NDArray[np.int64], res: FilterResult, err: F64 | None, unit: str
                 ) -> Table:
    """status.csv: per scan whether it updated and converged, the spread, the cells or
    particles, and the error against the truth when known."""
    cols: dict[str, object] = {
        "stamp_ns": stamps.astype(np.int64), "updated": res.updated.astype(int),
        "converged": res.converged.astype(int), "spread_m": res.spread[:, 0],
        "spread_rad": res.spread[:, 1], unit: res.count.astype(np.int64)}
    fmts: dict[str, str | None] = {"stamp_ns": "%d", "updated": "%d", "converged": "%d",
                                   "spread_m": "%.4f", "spread_rad": "%.4f", unit: "%d"}
    if res.fit.size:
        cols.update(map_fit=res.fit, map_fit_loglik=res.fit_loglik, mode_mass=res.mode_mass)
        fmts.update(map_fit="%.4f", map_fit_loglik="%.4f", mode_mass="%.4f")
    if err is not None:
        cols.update(error_m=np.hypot(err[:, 0], err[:, 1]), error_rad=np.abs(err[:, 2]))
        fmts.update(error_m="%.4f", error_rad="%.4f")
    return Table(cols, fmts, crlf=True)


def filter_run_result(method: str, res: FilterResult, stamps: NDArray[np.int64],
                      dist: F64, truth: F64 | None, grid: OccupancyGrid, unit: str,
                      cc: ConvergenceConfig) -> StageResult:
    """The StageResult of a grid or MCL run: trajectory, status.csv, metrics, the belief
    snapshots (belief_TTTT.TTs.png) and localize.png."""
    err = pose_errors(res.poses, truth) if truth is not None else None
    metrics = filter_metrics(method, res, stamps, dist, err, unit)
    if res.fit.size:
        metrics.update(fit_metrics(res.fit, res.converged, res.updated))
    verdict = filter_assessment(res, cc)
    metrics.update(verdict.metrics())
    t_rel = (stamps - stamps[0]) * 1e-9
    figures = {}
    for k, snap in res.snapshots.items():
        title = f"{method}: belief at {t_rel[k]:.1f} s"
        belief, particles = (snap[0], None) if method == "grid" else (None, snap[0])
        if method != "grid":
            title += f" ({len(snap[0])} particles)"
        figures[f"belief_{t_rel[k]:07.2f}s.png"] = Figure("belief", {
            "cells": grid.cells, "resolution": grid.resolution, "origin": grid.origin,
            "belief_xy": belief, "particles": particles,
            "truth": truth[k] if truth is not None else None, "estimate": res.poses[k],
            "title": title})
    figures["localize.png"] = Figure("trajectory", {
        "est_xy": res.poses[:, :2], "covs": res.covariances,
        "truth_xy": truth[:, :2] if truth is not None else None, "every_m": 2.0,
        "title": f"{method}: {metrics['recoveries']} recoveries",
        "label": f"{method} estimate", "map_segments": None})
    line = f"{method}: {stamps.size} scans"
    if metrics.get("converged_at_s") is not None:
        line += (f", converged after {metrics['converged_at_s']:.1f} s / "
                 f"{metrics['converged_after_m']:.1f} m")
    else:
        line += ", never converged"
    if metrics.get("ate_rmse_m") is not None:
        line += f", ATE after convergence {metrics['ate_rmse_m']:.3f} m"
    line += "" if verdict.localized else " (not localized)"
    return StageResult(metrics, line, Trajectory.planar(stamps, res.poses),
                       tables={"status.csv": status_table(stamps, res, err, unit)},
                       figures=figures, warnings=verdict.warnings(method))


def sustained(lost: NDArray[np.bool_], updated: NDArray[np.bool_], updates: int
              ) -> NDArray[np.bool_]:
    """``lost`` (per scan) where its stretch spans at least ``updates`` filter updates: a
    mode that dips below converged_mass for an update or two in a turn has not lost the
    robot."""
    out = lost.copy()
    edge = np.diff(np.concatenate([[0], lost.astype(np.int8), [0]]))
    for a, b in zip(np.flatnonzero(edge == 1), np.flatnonzero(edge == -1)):
        if int(updated[a:b].sum()) < updates:
            out[a:b] = False
    return out


def filter_assessment(res: FilterResult, cc: ConvergenceConfig) -> Assessment:
    """A grid or MCL run's verdict: converged, lost (not converged for ``recovery_updates``
    updates or more in a row) for little of the log since, and the median map fit over the
    updates since its first convergence."""
    conv = np.nonzero(res.converged)[0]
    first = int(conv[0]) if conv.size else None
    fit = None
    if first is not None and res.fit.size:
        f = res.fit[first:][res.updated[first:] & np.isfinite(res.fit[first:])]
        fit = float(np.median(f)) if f.size else None
    lost = sustained(~res.converged, res.updated, cc.recovery_updates)
    return assess(first, lost, fit, cc, recoveries=len(res.recoveries))
