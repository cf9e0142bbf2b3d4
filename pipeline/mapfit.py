"""What the grid, MCL and EKF runs share to say whether they know where the robot is.

- **Map fit** of a scan at a pose: the share of its beams (those with an end point) whose
  end point lies within ``fit_tolerance`` of an occupied cell of the map (the likelihood
  field's distance, unknown cells included: a map_server map leaves the inside of thick
  walls unknown), and the scan's mean per-beam log-likelihood in that field (what the map
  predicts for it). End points off the map, or in unknown space far from the walls,
  explain nothing.
- **Converged**: one mode holds at least ``converged_mass`` of the posterior (MCL: the
  weighted particles within 1 m and 0.5 rad of the heaviest cluster; grid: the belief's
  mass there), that mode is tight (the method's ``converged_spread`` and
  ``converged_heading``) and the map explains at least ``converged_fit`` of the scan's beams
  at the estimate. A tight cluster while other clusters carry mass is not convergence.
- **Recovery on evidence** (``recovery: evidence``): a recovery starts only when the map
  stops explaining the scans: ``recovery_updates`` updates in a row whose fit is below
  the fit the converged filter saw (its running average) by ``recovery_drop``, or, for a
  filter that has concentrated on one mode, below ``converged_fit`` (committed to a pose
  the map does not explain). A low likelihood alone (a crowd, a glass wall, a sharper
  sensor) starts nothing while the fit holds. ``recovery: augmented`` keeps augmented MCL's
  w_slow / w_fast rule (AMCL's), ``off`` none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .gridmap import OccupancyGrid, distance_field, field_floor, log_likelihood_field
from .schema import param

F64 = NDArray[np.float64]

#: the heaviest mode's neighbourhood: particles or cells within this distance and heading
MODE_RADIUS_M = 1.0
MODE_RADIUS_RAD = 0.5


@dataclass(frozen=True)
class ConvergenceConfig:
    """The map-fit score, when a filter counts as converged, when it recovers."""

    fit_tolerance: float = param(0.2, "a beam is explained when its end point lies this close "
                                 "to an occupied cell", unit="m", min=0.0, min_exclusive=True)
    converged_mass: float = param(0.9, "converged: the heaviest mode holds this share of the "
                                  "posterior at least", min=0.0, max=1.0)
    converged_fit: float = param(0.5, "... and the map explains this share of the scan's "
                                 "beams at the estimate", min=0.0, max=1.0)
    recovery: str = param("evidence", "when to recover: evidence (the map stops explaining "
                          "the scans), augmented (augmented MCL's w_slow / w_fast) or off",
                          choices=("evidence", "augmented", "off"))
    recovery_drop: float = param(0.25, "evidence: the fit has fallen this far (a share of the "
                                 "beams) below the converged filter's average fit ...",
                                 min=0.0, min_exclusive=True, max=1.0)
    recovery_updates: int = param(10, "... for this many filter updates in a row", min=1)
    baseline_rate: float = param(0.05, "rate of the converged fit's running average",
                                 min=0.0, min_exclusive=True, max=1.0)


class MapFit:
    """The map-fit score of scans on one grid, for a laser at ``mount_xy`` in base_link."""

    def __init__(self, grid: OccupancyGrid, tolerance: float, range_max: float,
                 mount_xy: tuple[float, float] = (0.0, 0.0), sigma_hit: float = 0.15,
                 z_hit: float = 0.9, z_rand: float = 0.1,
                 llf: NDArray[np.float32] | None = None):
        """``llf``: the filter's own likelihood field of these parameters (H, W), so that it
        is not computed twice."""
        self.grid = grid
        # unknown cells by their distance too: the inside of a map_server map's thick walls
        # is unknown, and an end point a few cm into a wall is explained
        self.explained = (distance_field(grid, tolerance + grid.resolution) <= tolerance)
        self.llf = (log_likelihood_field(grid, sigma_hit, z_hit, z_rand, range_max)
                    if llf is None else llf)
        self.ll_out = field_floor(grid, sigma_hit, z_hit, z_rand, range_max)
        self.mount = (float(mount_xy[0]), float(mount_xy[1]))

    def score(self, pose: F64, ang: F64, rng: F64) -> tuple[float, float]:
        """(share of the beams explained, mean per-beam log-likelihood) of one scan at
        ``pose``, beams ``ang``, ``rng`` from the laser (NaN, inf: no end point); (nan,
        nan) for a scan without end points."""
        ok = np.isfinite(rng)
        mx, my = self.mount
        return self.score_points(pose, mx + rng[ok] * np.cos(ang[ok]),
                                 my + rng[ok] * np.sin(ang[ok]))

    def score_points(self, pose: F64, ex: F64, ey: F64) -> tuple[float, float]:
        """:meth:`score` of beam end points (ex, ey) given in base_link."""
        ok = np.isfinite(ex) & np.isfinite(ey)
        if not ok.any():
            return float("nan"), float("nan")
        c, s = np.cos(pose[2]), np.sin(pose[2])
        x = pose[0] + c * ex[ok] - s * ey[ok]
        y = pose[1] + s * ex[ok] + c * ey[ok]
        res, (x0, y0, _) = self.grid.resolution, self.grid.origin
        col = np.floor((x - x0) / res).astype(np.int64)
        row = np.floor((y - y0) / res).astype(np.int64)
        h, w = self.grid.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        row, col = np.where(inside, row, 0), np.where(inside, col, 0)
        hit = self.explained[row, col] & inside
        ll = np.where(inside, self.llf[row, col], self.ll_out)
        return float(hit.mean()), float(ll.mean())


def concentrated(mode_mass: float, spread: F64, cfg: ConvergenceConfig, max_spread: float,
                 max_heading: float) -> bool:
    """One tight mode holds most of the posterior (the first half of `converged`)."""
    return bool(mode_mass >= cfg.converged_mass and spread[0] < max_spread
                and spread[1] < max_heading)


class FitMonitor:
    """Recovery on evidence: fed each update's fit (share explained) and whether the filter
    is concentrated and converged; says when to start a recovery."""

    def __init__(self, cfg: ConvergenceConfig):
        self.cfg = cfg
        self.baseline: float | None = None
        self.low = 0          # updates in a row recovery_drop below the baseline
        self.unfit = 0        # updates in a row concentrated where the map does not fit

    def update(self, fit: float, is_concentrated: bool) -> bool:
        """True when a recovery should start now (the monitor then starts afresh)."""
        cfg = self.cfg
        if not np.isfinite(fit):
            return False
        base = self.baseline
        dropped = base is not None and fit < base - cfg.recovery_drop
        self.low = self.low + 1 if dropped else 0
        if is_concentrated and fit >= cfg.converged_fit and not dropped:
            # what the converged filter sees (a drop does not pull it down)
            self.baseline = fit if base is None else base + cfg.baseline_rate * (fit - base)
        self.unfit = self.unfit + 1 if is_concentrated and fit < cfg.converged_fit else 0
        if cfg.recovery != "evidence":
            return False
        if self.low >= cfg.recovery_updates or self.unfit >= cfg.recovery_updates:
            self.baseline, self.low, self.unfit = None, 0, 0
            return True
        return False


def fit_metrics(fit: F64, converged: NDArray[np.bool_], updated: NDArray[np.bool_]
                ) -> dict[str, float | None]:
    """metrics.json's map-fit figures: the median fit over the updates, over the converged
    ones, and the share of the updates the map explains poorly (< 0.5)."""
    f = fit[updated & np.isfinite(fit)]
    fc = fit[updated & converged & np.isfinite(fit)]
    return {"map_fit_median": float(np.median(f)) if f.size else None,
            "map_fit_converged_median": float(np.median(fc)) if fc.size else None,
            "map_fit_low_share": float((f < 0.5).mean()) if f.size else None}
