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
  stops explaining the scans (the fit over the beams it has a say on,
  :meth:`MapFit.known_fit`): ``recovery_updates`` updates in a row whose fit is below
  the fit the converged filter saw (its running average) by ``recovery_drop``, or, for a
  filter that has concentrated on one mode, below ``converged_fit`` (committed to a pose
  the map does not explain). A low likelihood alone (a crowd, a glass wall, a sharper
  sensor) starts nothing while the fit holds, and a recovery needs a pose that explains
  the recent scans better than any near the estimate (:meth:`RivalCheck.better`).
  ``recovery: augmented`` keeps augmented MCL's
  w_slow / w_fast rule (AMCL's), ``off`` none.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .geometry import compose2, wrap_angle
from .gridmap import (
    FreeSpace,
    OccupancyGrid,
    distance_field,
    field_floor,
    log_likelihood_field,
)
from .posegraph import se2_between
from .schema import param

F64 = NDArray[np.float64]

#: the heaviest mode's neighbourhood: particles or cells within this distance and heading
MODE_RADIUS_M = 1.0
MODE_RADIUS_RAD = 0.5
#: the poses about an estimate a recovery's rival must beat: ±0.8 m by 0.1 m, ±0.1 rad
LOCAL_LATTICE = np.stack(np.meshgrid(np.linspace(-0.8, 0.8, 17), np.linspace(-0.8, 0.8, 17),
                                     np.linspace(-0.1, 0.1, 9), indexing="ij"), -1).reshape(-1, 3)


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
    recovery_drop: float = param(0.2, "evidence: the fit's short running mean has fallen this "
                                 "far (a share of the beams) below the converged filter's "
                                 "average fit ...",
                                 min=0.0, min_exclusive=True, max=1.0)
    recovery_updates: int = param(10, "... for this many filter updates in a row", min=1)
    rival_candidates: int = param(500_000, "converged also needs the mode to be the only pose "
                                  "that explains the recent scans: this many poses drawn over "
                                  "the free space look for another (0: no such check)", min=0)
    rival_scans: int = param(20, "... the scans of the last this many updates, each at the "
                             "pose the odometry since carries the candidate back to", min=1)
    rival_margin: float = param(0.05, "... a pose whose mean fit over them comes within this "
                                "of the mode's is a rival: not converged while one exists",
                                min=0.0, max=1.0)
    baseline_rate: float = param(0.05, "rate at which the converged fit's running average rises "
                                 "(it falls ten times slower)",
                                 min=0.0, min_exclusive=True, max=1.0)
    localized_fit: float = param(0.7, "metrics.json's localized: true needs the map to explain "
                                 "this share of the beams at the estimate (median over the "
                                 "updates from the first convergence; ekf: the share of the "
                                 "observed lines matched) ...", min=0.0, max=1.0)
    localized_lost: float = param(0.1, "... and the filter lost (not converged for "
                                  "recovery_updates updates in a row or more; ekf: lost) for "
                                  "at most this share of the scans from its first convergence",
                                  min=0.0, max=1.0)


class MapFit:
    """The map-fit score of scans on one grid, for a laser at ``mount_xy`` in base_link."""

    def __init__(self, grid: OccupancyGrid, tolerance: float, range_max: float,
                 mount_xy: tuple[float, float] = (0.0, 0.0), sigma_hit: float = 0.15,
                 z_hit: float = 0.9, z_rand: float = 0.1,
                 llf: NDArray[np.float32] | None = None):
        """``llf``: the filter's own likelihood field of these parameters (H, W), so that it
        is not computed twice."""
        self.grid = grid
        self.tolerance = float(tolerance)
        # unknown cells by their distance too: the inside of a map_server map's thick walls
        # is unknown, and an end point a few cm into a wall is explained
        self.explained = (distance_field(grid, tolerance + grid.resolution) <= tolerance)
        # an end point the map contradicts: in space it knows to be free, far from any wall
        self.contradicted = grid.free & ~self.explained
        self.llf = (log_likelihood_field(grid, sigma_hit, z_hit, z_rand, range_max)
                    if llf is None else llf)
        self.ll_out = field_floor(grid, sigma_hit, z_hit, z_rand, range_max)
        self.mount = (float(mount_xy[0]), float(mount_xy[1]))

    def score(self, pose: F64, ang: F64, rng: F64) -> tuple[float, float]:
        """(share of the beams explained, mean per-beam log-likelihood) of one scan at
        ``pose``, beams ``ang``, ``rng`` from the laser (NaN, inf: no end point); (nan,
        nan) for a scan without end points."""
        return self.score_points(pose, *self.end_points(ang, rng))

    def end_points(self, ang: F64, rng: F64) -> tuple[F64, F64]:
        """The end points in base_link of the beams with one (laser at ``mount_xy``)."""
        ok = np.isfinite(rng)
        mx, my = self.mount
        return mx + rng[ok] * np.cos(ang[ok]), my + rng[ok] * np.sin(ang[ok])

    def score_points(self, pose: F64, ex: F64, ey: F64) -> tuple[float, float]:
        """:meth:`score` of beam end points (ex, ey) given in base_link."""
        ok = np.isfinite(ex) & np.isfinite(ey)
        if not ok.any():
            return float("nan"), float("nan")
        row, col, inside = self._cells(np.asarray(pose, float)[None], ex[ok], ey[ok])
        hit = self.explained[row, col] & inside
        ll = np.where(inside, self.llf[row, col], self.ll_out)
        return float(hit.mean()), float(ll.mean())

    def known_fit(self, pose: F64, ex: F64, ey: F64) -> float:
        """The share explained of the end points (ex, ey) in base_link on which the map has
        a say at ``pose``. It has a say on a beam it explains, and on one it contradicts:
        the end point lies in space the map knows to be free, far from a wall (a short
        return), or the beam passed through a wall on its way (:meth:`passes`). A beam
        that leaves the known space before reaching its end point counts for neither. NaN
        when fewer than a tenth of the beams are such (or there are none). Where the robot
        enters a part the map never saw the fit falls, but this share holds: a recovery
        there would only trade the pose for one that explains the scans by chance."""
        ok = np.isfinite(ex) & np.isfinite(ey)
        if not ok.any():
            return float("nan")
        ex, ey = ex[ok], ey[ok]
        pose = np.asarray(pose, float)
        row, col, inside = self._cells(pose[None], ex, ey)
        hit = (self.explained[row, col] & inside)[0]
        short = (self.contradicted[row, col] & inside)[0]
        hits = int(hit.sum())
        said = hits + int((~hit & (short | self.passes(pose, ex, ey))).sum())
        return hits / said if said and said >= 0.1 * ex.size else float("nan")

    def passes(self, pose: F64, ex: F64, ey: F64) -> NDArray[np.bool_]:
        """Which beams to the end points (ex, ey) in base_link (finite) pass through an
        occupied cell more than ``tolerance`` before their end point, seen from ``pose``
        (rays from the laser at ``mount_xy``, sampled a cell apart)."""
        mx, my = self.mount
        dx, dy = ex - mx, ey - my
        r = np.hypot(dx, dy)
        if not r.size:
            return np.zeros(0, bool)
        res = self.grid.resolution
        s = np.arange(int(np.ceil(r.max() / res)) + 1) * res
        f = np.minimum(s[None, :] / np.maximum(r[:, None], 1e-9), 1.0)
        before = s[None, :] < r[:, None] - self.tolerance
        row, col, inside = self._cells(np.asarray(pose, float)[None],
                                       (mx + f * dx[:, None]).ravel(),
                                       (my + f * dy[:, None]).ravel())
        occ = (self.grid.occupied[row, col] & inside).reshape(f.shape)
        return np.asarray((occ & before).any(axis=1))

    def shares(self, poses: F64, ex: F64, ey: F64) -> F64:
        """The share of the end points (ex, ey) in base_link (finite) that the map explains,
        for each of the poses (N, 3) at once."""
        if not ex.size:
            return np.zeros(len(poses))
        row, col, inside = self._cells(poses, ex, ey)
        return (self.explained[row, col] & inside).mean(axis=1)

    def _cells(self, poses: F64, ex: F64, ey: F64
               ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        """The grid cells (N, B) of the end points seen from each pose, (0, 0) where off the
        map, and which are on it."""
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        x = poses[:, 0:1] + c * ex - s * ey
        y = poses[:, 1:2] + s * ex + c * ey
        res, (x0, y0, _) = self.grid.resolution, self.grid.origin
        col = np.floor((x - x0) / res).astype(np.int64)
        row = np.floor((y - y0) / res).astype(np.int64)
        h, w = self.grid.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        return np.where(inside, row, 0), np.where(inside, col, 0), inside


class RivalCheck:
    """The second half of "one mode": no pose outside the filter's mode explains the recent
    scans as well as the mode does. A filter whose posterior lost a mirror image of its
    mode (a symmetric building: the evidence could never tell them apart, but discretisation
    or a particle set's chance drifts one way) is otherwise as sure of the wrong one as of
    the right one.

    Fed every update's odometry pose and beam end points; asked when the filter would count
    as converged. ``rival_candidates`` poses drawn uniformly over the free cells are scored
    on 12 beams of the current scan; the best 32 outside the mode's neighbourhood are
    refined over a 5 × 5 × 5 lattice (±0.2 m, ±0.06 rad) and, as the mode, scored over the
    last ``rival_scans`` updates, each candidate carried back by the odometry since. A rival
    within ``rival_margin`` of the mode's mean fit keeps the filter unconverged; the check
    is repeated every ``rival_scans`` / 2 updates while one exists, and starts afresh when
    the estimate jumps (a recovery, another mode winning)."""

    def __init__(self, fitter: MapFit, cfg: ConvergenceConfig, seed: int = 0):
        self.fitter, self.cfg = fitter, cfg
        g = fitter.grid
        self.free = FreeSpace(g) if cfg.rival_candidates and g.free.any() else None
        self.hist: deque[tuple[F64, F64, F64]] = deque(maxlen=cfg.rival_scans)
        self.rng = np.random.default_rng(seed)
        self.checked: F64 | None = None     # the mode found unique, carried by odometry
        self.ambiguous_at: int | None = None
        self.updates = 0
        self.last_rival: float | None = None
        self.rivals = np.zeros((0, 3))      # the last check's best rivals, carried along

    def push(self, odo: F64, ex: F64, ey: F64) -> None:
        """One update's odometry pose and its beam end points in base_link (NaN: none)."""
        ok = np.isfinite(ex) & np.isfinite(ey)
        if self.hist:
            step = se2_between(self.hist[-1][0], odo)
            if self.checked is not None:
                self.checked = compose2(self.checked, step)
            self.rivals = compose2(self.rivals, step)
        self.hist.append((np.asarray(odo, float).copy(), ex[ok], ey[ok]))
        self.updates += 1

    def unique(self, est: F64) -> bool:
        """Whether the filter's mode ``est`` has no rival (checked now if need be)."""
        cfg = self.cfg
        if self.free is None or not self.hist:
            return True
        if self.checked is not None:
            d = self.checked - est
            if np.hypot(d[0], d[1]) < MODE_RADIUS_M and abs(wrap_angle(d[2])) < MODE_RADIUS_RAD:
                self.checked = np.asarray(est, float).copy()
                return True
            self.checked = None               # the estimate jumped: check again
            self.rivals = np.zeros((0, 3))
        if (self.ambiguous_at is not None
                and self.updates - self.ambiguous_at < max(1, cfg.rival_scans // 2)):
            return False
        rival, mine = self._best_rival(np.asarray(est, float))
        self.last_rival = rival
        if rival >= mine - cfg.rival_margin:
            self.ambiguous_at = self.updates
            return False
        self.ambiguous_at, self.checked = None, np.asarray(est, float).copy()
        return True

    def better(self, est: F64, need: float | None = None) -> bool:
        """Whether a pose away from ``est`` explains the scans of the last
        ``recovery_updates`` updates better than ``est`` or any pose within 0.8 m and
        0.1 rad of it does: the evidence a recovery needs besides a falling fit (after a
        kidnapping into a look-alike room the true pose may fit them only a few beams in a
        hundred better). Where the map explains the scans less well at the right pose (a
        crowd, furniture moved, a place mapped from afar), no pose does better and the
        filter keeps its pose; after a kidnapping the true pose does. ``need``: the rival
        must also explain at least this share (the map explains a kidnapped robot's scans
        at its true pose as well as it did before; where it explains them poorly at the
        truth, a pose elsewhere that does a little better is chance)."""
        if self.free is None or not self.hist:
            return True
        est = np.asarray(est, float)
        last = self.cfg.recovery_updates
        rival, _ = self._best_rival(est, last)
        self.checked = None                   # whatever happens next, check afresh
        if need is not None and rival < need:
            return False
        # the estimate stands for the poses about it: a filter whose fit fell has often
        # slid off the truth a little way (a wheel slipped), and the truth is near
        near = est + LOCAL_LATTICE
        fit = self._history_fit(near, last)
        return bool(rival > fit.max())

    def _history_fit(self, poses: F64, last: int | None = None) -> F64:
        """Mean share explained over the history (its ``last`` updates), for current poses
        (N, 3)."""
        odo_now = self.hist[-1][0]
        hist = list(self.hist)[-last:] if last else self.hist
        tot = np.zeros(len(poses))
        for odo, ex, ey in hist:
            back = compose2(poses, se2_between(odo_now, odo))
            tot += self.fitter.shares(back, ex, ey)
        return tot / len(hist)

    def _best_rival(self, est: F64, last: int | None = None) -> tuple[float, float]:
        _, ex, ey = self.hist[-1]
        if ex.size == 0 or self.free is None:
            return 0.0, 1.0
        cand = self.free.sample(self.cfg.rival_candidates, self.rng)
        far = ((np.hypot(cand[:, 0] - est[0], cand[:, 1] - est[1]) >= MODE_RADIUS_M)
               | (np.abs(wrap_angle(cand[:, 2] - est[2])) >= MODE_RADIUS_RAD))
        cand = cand[far]
        sel = np.linspace(0, ex.size - 1, min(12, ex.size)).round().astype(int)
        score = np.concatenate([self.fitter.shares(cand[i:i + 50_000], ex[sel], ey[sel])
                                for i in range(0, len(cand), 50_000)])   # ~10 MB at a time
        top = np.concatenate([self.rivals, cand[np.argsort(-score)[:32]]])
        o = np.linspace(-1.0, 1.0, 5)
        lattice = np.stack(np.meshgrid(0.2 * o, 0.2 * o, 0.06 * o, indexing="ij"), -1)
        near = (top[:, None, :] + lattice.reshape(1, -1, 3)).reshape(-1, 3)
        near = near[(np.hypot(near[:, 0] - est[0], near[:, 1] - est[1]) >= MODE_RADIUS_M)
                    | (np.abs(wrap_angle(near[:, 2] - est[2])) >= MODE_RADIUS_RAD)]
        cur = self.fitter.shares(near, ex, ey)
        best = near[np.argsort(-cur)[:32]]
        hf = self._history_fit(best, last)
        # the best 8 once more on a lattice four times finer, scored over the history (the
        # mode is the filter's own best pose; a rival a few cm off would look worse)
        best = best[np.argsort(-hf)[:8]]
        fine = (best[:, None, :] + 0.25 * lattice.reshape(1, -1, 3)).reshape(-1, 3)
        hf = self._history_fit(fine, last)
        self.rivals = fine[np.argsort(-hf)[:8]]
        return float(hf.max()), float(self._history_fit(est[None], last)[0])


def concentrated(mode_mass: float, spread: F64, cfg: ConvergenceConfig, max_spread: float,
                 max_heading: float) -> bool:
    """One tight mode holds most of the posterior (the first half of `converged`)."""
    return bool(mode_mass >= cfg.converged_mass and spread[0] < max_spread
                and spread[1] < max_heading)


class FitMonitor:
    """Recovery on evidence: fed each update's fit and whether the filter is concentrated;
    says when to start a recovery. The filters feed it the fit over the beams the map has a
    say on (:meth:`MapFit.known_fit`) rather than the share explained, so that a part of
    the building the map never saw starts no recovery. The fit is judged by its short running
    mean (over about ``recovery_updates`` updates), so that a fit wavering about the
    threshold, as at a wrong pose that half fits, is a drop, and one good scan does not
    restart the count."""

    def __init__(self, cfg: ConvergenceConfig):
        self.cfg = cfg
        self.baseline: float | None = None
        self.recent: float | None = None     # the fit's short running mean
        self.low = 0          # updates in a row the recent fit is recovery_drop below
        self.unfit = 0        # updates in a row concentrated where the map does not fit
        self.tracked: float | None = None   # the baseline when the last recovery started

    @property
    def dropped(self) -> bool:
        """The recent fit lies ``recovery_drop`` below what the converged filter saw: the
        filter does not count as converged meanwhile."""
        return (self.baseline is not None and self.recent is not None
                and self.recent < self.baseline - self.cfg.recovery_drop)

    @property
    def need(self) -> float | None:
        """What a recovery's rival must explain (:meth:`RivalCheck.better`): the fit the
        filter tracked with when the last recovery started, less ``recovery_drop``; None
        before any."""
        return None if self.tracked is None else self.tracked - self.cfg.recovery_drop

    def update(self, fit: float, is_concentrated: bool) -> bool:
        """True when a recovery should start now (the monitor then starts afresh)."""
        cfg = self.cfg
        if not np.isfinite(fit):
            return False
        rate = 2.0 / (cfg.recovery_updates + 1)
        self.recent = fit if self.recent is None else self.recent + rate * (fit - self.recent)
        dropped = self.dropped
        self.low = self.low + 1 if dropped else 0
        base = self.baseline
        if (is_concentrated and fit >= cfg.converged_fit and not dropped
                and (base is None or fit >= base - cfg.recovery_drop)):
            # what the converged filter sees: quick to rise, ten times slower to fall (a
            # drop does not pull it down; a fit that half holds erodes it slowly)
            rate = cfg.baseline_rate * (1.0 if base is None or fit >= base else 0.1)
            self.baseline = fit if base is None else base + rate * (fit - base)
        self.unfit = (self.unfit + 1 if is_concentrated and self.recent < cfg.converged_fit
                      else 0)
        if cfg.recovery != "evidence":
            return False
        if self.low >= cfg.recovery_updates or self.unfit >= cfg.recovery_updates:
            if self.baseline is not None:   # (a trigger before re-converging keeps it)
                self.tracked = self.baseline
            self.baseline, self.recent, self.low, self.unfit = None, None, 0, 0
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


@dataclass(frozen=True)
class Assessment:
    """A run's verdict on itself: ``localized`` and the reason, in words."""

    localized: bool
    reason: str

    def metrics(self) -> dict[str, bool | str]:
        """metrics.json's keys."""
        return {"localized": self.localized, "localized_reason": self.reason}

    def warnings(self, method: str) -> list[str]:
        """The one warning line of a run that did not localize."""
        return [] if self.localized else [f"{method} did not localize: {self.reason}"]


def assess(first: int | None, lost: NDArray[np.bool_], fit: float | None,
           cc: ConvergenceConfig, fit_words: str = "of the beams explained by the map",
           recoveries: int = 0) -> Assessment:
    """Whether a run localized the robot: it converged (``first``: the first converged scan,
    None: never), was ``lost`` (per scan) for at most ``localized_lost`` of the scans from
    then on, and the map explains ``fit`` ≥ ``localized_fit`` there (the median map fit;
    the EKF's share of matched lines)."""
    if first is None:
        return Assessment(False, "never converged: the map never explained the scans from one "
                          "pose (wrong map, wrong laser mounting, or a start the map does not "
                          "show)")
    share = float(lost[first:].mean()) if lost.size > first else 0.0
    rec = f", {recoveries} recover{'y' if recoveries == 1 else 'ies'}" if recoveries else ""
    if share > cc.localized_lost:
        return Assessment(False, f"lost for {share:.0%} of the scans after converging{rec} "
                          f"(localized_lost {cc.localized_lost:.0%}): the map or the robot "
                          "profile does not match the log")
    if fit is None or not np.isfinite(fit) or fit < cc.localized_fit:
        words = "no map fit" if fit is None or not np.isfinite(fit) else \
            f"only {fit:.0%} {fit_words}"
        return Assessment(False, f"{words} at the estimate (median; localized_fit "
                          f"{cc.localized_fit:.0%}): wrong map, or the estimate is off")
    return Assessment(True, f"converged, lost for {share:.0%} of the scans after{rec}, "
                      f"{fit:.0%} {fit_words}")
