"""Retro-reflective beacons: detection in laser scans, and localization by triangulation."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from itertools import combinations, permutations

import numpy as np
from numpy.typing import NDArray

from .errors import DataError, UsageError
from .geometry import mount_pose, unmount, wrap_angle
from .schema import param
from .streams import Stream
from .triangulation import total_with_covariance

log = logging.getLogger("loctool")

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class BeaconConfig:
    """Beacon detection and `loctool localize --method triangulation`."""

    intensity_threshold: float = param(500.0, "a beam brighter than this hit a beacon", min=0.0)
    radius: float = param(0.05, "beacon radius added to the surface range", unit="m", min=0.0)
    sigma_bearing: float = param(0.005, "bearing noise of a detected beacon", unit="rad",
                                 min=0.0, min_exclusive=True)
    sigma_range: float = param(0.06, "range noise of a detected beacon (where the beam hits "
                               "the pole varies by up to a radius)", unit="m", min=0.0,
                               min_exclusive=True)
    gate_bearing: float = param(0.15, "largest bearing difference to a predicted beacon",
                                unit="rad", min=0.0, min_exclusive=True)
    gate_range: float = param(0.5, "largest range difference to a predicted beacon", unit="m",
                              min=0.0, min_exclusive=True)
    max_jump: float = param(0.5, "a fix further than this from the odometry prediction, made "
                            "less than 5 s after the last fix, is rejected as a mis-association",
                            unit="m", min=0.0, min_exclusive=True)


@dataclass(frozen=True)
class Detections:
    """Beacons seen in scans: scan index, range (to the centre) and bearing (sensor frame)."""

    scan: NDArray[np.int64]
    range: F64
    bearing: F64


def detect(ranges: F64, angles: F64, intensities: F64, cfg: BeaconConfig) -> Detections:
    """Runs of consecutive bright beams in (B, n) scans, each one beacon (vectorised)."""
    bright = np.nan_to_num(intensities, nan=0.0) > cfg.intensity_threshold
    bright &= np.isfinite(ranges)
    B, n = bright.shape
    pad = np.zeros((B, 1), bool)
    edges = np.diff(np.concatenate([pad, bright, pad], axis=1).astype(np.int8), axis=1)
    sb, sj = np.nonzero(edges == 1)
    eb, ej = np.nonzero(edges == -1)
    flat = ranges.reshape(-1)
    ang = angles.reshape(-1)
    start, stop = sb * n + sj, eb * n + ej
    lens = stop - start
    c = np.concatenate([[0.0], np.cumsum(np.where(np.isfinite(flat), flat, 0.0))])
    ca = np.concatenate([[0.0], np.cumsum(ang)])
    rng = (c[stop] - c[start]) / lens + cfg.radius
    brg = (ca[stop] - ca[start]) / lens
    return Detections(sb.astype(np.int64), rng, wrap_angle(brg))


def detect_in_scans(scans, scan_idx: NDArray[np.int64], cfg: BeaconConfig
                    ) -> tuple[Detections, BeaconConfig]:
    """Beacons in the scans ``scan_idx`` of a scan Stream (Detections index that selection),
    and the config with the bearing noise raised to what the beam spacing implies: a
    bearing is quantised to the spacing, so its noise is at least inc/√12."""
    off = np.asarray(scans["offsets"])
    nb = np.diff(off)
    if np.unique(nb[scan_idx]).size != 1:
        raise UsageError("beacon detection needs scans of one beam count")
    n = int(nb[scan_idx][0])
    pos = off[scan_idx][:, None] + np.arange(n)[None, :]
    R = np.asarray(scans["ranges"])[pos]
    intensity = np.asarray(scans["intensities"])[pos]
    if np.isnan(intensity).all():
        raise DataError(f"{scans.topic} has no intensities: beacons cannot be detected")
    inc_all = np.asarray(scans["angle_increment"])[scan_idx]
    A = np.asarray(scans["angle_min"])[scan_idx, None] + inc_all[:, None] * np.arange(n)[None, :]
    det = detect(R, A.astype(np.float64), intensity, cfg)
    inc = float(np.median(np.abs(inc_all)))
    if inc / np.sqrt(12) > cfg.sigma_bearing:
        cfg = dataclasses.replace(cfg, sigma_bearing=inc / np.sqrt(12))
    return det, cfg


def triangulate_run(stamps: NDArray[np.int64], deltas: F64, det: Detections, beacons: F64,
                    mount: tuple[float, float, float], x0: F64, cfg: BeaconConfig
                    ) -> tuple[F64, F64, NDArray[np.bool_]]:
    """A pose per scan: a ToTal fix from three associated beacons, else the odometry
    prediction from the last pose. Returns (poses (N, 3), covariances (N, 3, 3), fixed)."""
    if len(beacons) < 3:
        raise DataError("triangulation needs a map with at least three beacons")
    n = stamps.size
    poses = np.zeros((n, 3))
    covs = np.full((n, 3, 3), np.nan)
    fixed = np.zeros(n, bool)
    order = np.argsort(det.scan, kind="stable")
    bounds = np.searchsorted(det.scan[order], np.arange(n + 1))
    mth = mount[2]
    x = np.array(x0, float)
    last_fix_ns = int(stamps[0])
    rejected = 0
    for k in range(n):
        if k > 0:
            c, s = np.cos(x[2]), np.sin(x[2])
            d = deltas[k]
            x = np.array([x[0] + c * d[0] - s * d[1], x[1] + s * d[0] + c * d[1],
                          float(wrap_angle(x[2] + d[2]))])
        sel = order[bounds[k]:bounds[k + 1]]
        if sel.size >= 3:
            xs, ys, ths, _, _ = mount_pose(x, mount)
            pb = wrap_angle(np.arctan2(beacons[:, 1] - ys, beacons[:, 0] - xs) - ths)
            pr = np.hypot(beacons[:, 0] - xs, beacons[:, 1] - ys)
            db = np.abs(wrap_angle(det.bearing[sel][:, None] - pb[None, :]))
            dr = np.abs(det.range[sel][:, None] - pr[None, :])
            cost = np.where((db < cfg.gate_bearing) & (dr < cfg.gate_range), db, np.inf)
            best = np.argmin(cost, axis=1)
            ok = np.isfinite(cost[np.arange(sel.size), best])
            pairs: dict[int, int] = {}
            for j, i in zip(np.nonzero(ok)[0], best[ok]):
                if i not in pairs or cost[j, i] < cost[pairs[i], i]:
                    pairs[int(i)] = int(j)
            if len(pairs) >= 3:
                # the three with the widest spread of bearings (best conditioned)
                ids = list(pairs)
                trio = max(combinations(ids, 3), key=lambda t: _spread(
                    det.bearing[sel][[pairs[i] for i in t]]))
                brg = det.bearing[sel][[pairs[i] for i in trio]] + mth
                try:
                    fix, P = total_with_covariance(beacons[list(trio)], brg, cfg.sigma_bearing)
                except DataError:
                    fix = None
                if fix is not None:
                    # the fix is the sensor's position with the robot's heading (the
                    # bearings given to ToTal already include the mounting's yaw)
                    robot = unmount(fix + [0.0, 0.0, mount[2]], mount)
                    recent = int(stamps[k]) - last_fix_ns < 5_000_000_000
                    if recent and np.hypot(*(robot[:2] - x[:2])) > cfg.max_jump:
                        rejected += 1
                    else:
                        x = robot
                        covs[k] = P
                        fixed[k] = True
                        last_fix_ns = int(stamps[k])
        poses[k] = x
    return poses, covs, fixed


def _spread(b: F64) -> float:
    """Smallest angular gap between sorted bearings: larger is better conditioned."""
    s = np.sort(np.mod(b, 2 * np.pi))
    gaps = np.diff(np.concatenate([s, [s[0] + 2 * np.pi]]))
    return float(np.min(np.minimum(gaps, 2 * np.pi - gaps)))


def global_fix(rng: F64, brg: F64, beacons: F64, mount: tuple[float, float, float],
               cfg: BeaconConfig) -> tuple[F64, F64] | None:
    """A robot pose from one scan's detections without any prior: every ordered triple of
    map beacons is tried for the three best-spread detections (ToTal), and the one whose
    predicted ranges (and other detections' bearings) agree best wins. None if no triple is
    consistent with the gates."""
    if rng.size < 3 or len(beacons) < 3:
        return None
    trio = max(combinations(range(rng.size), 3), key=lambda t: _spread(brg[list(t)]))
    t = list(trio)
    mth = mount[2]
    best, best_cost = None, np.inf
    for ids in permutations(range(len(beacons)), 3):
        try:
            fix, P = total_with_covariance(beacons[list(ids)], brg[t] + mth, cfg.sigma_bearing)
        except DataError:
            continue
        pr = np.hypot(beacons[list(ids), 0] - fix[0], beacons[list(ids), 1] - fix[1])
        dr = np.abs(pr - rng[t])
        if np.any(dr > cfg.gate_range):
            continue
        cost = float(np.sum(dr ** 2))
        # the remaining detections must point at some beacon too
        rest = [k for k in range(rng.size) if k not in t]
        if rest:
            pb = wrap_angle(np.arctan2(beacons[:, 1] - fix[1], beacons[:, 0] - fix[0])
                            - fix[2] - mth)
            db = np.abs(wrap_angle(brg[rest][:, None] - pb[None, :])).min(axis=1)
            if np.any(db > cfg.gate_bearing):
                continue
            cost += float(np.sum(db ** 2))
        if cost < best_cost:
            best_cost, best = cost, (fix, P)
    if best is None:
        return None
    fix, P = best
    return unmount(fix + [0.0, 0.0, mount[2]], mount), P


# --------------------------------------------------------------------------------------------
# the start of a run from a known pose (ekf, triangulation), possibly a ToTal fix


def detections(scans: Stream, index: NDArray[np.int64], cfg: BeaconConfig
               ) -> tuple[Detections, BeaconConfig]:
    """Beacons detected in the selected scans, and the config with the bearing noise the
    beam spacing implies (logged when it was raised)."""
    det, used = detect_in_scans(scans, index, cfg)
    if used.sigma_bearing != cfg.sigma_bearing:
        log.info("bearing noise %.4f rad from the beam spacing", used.sigma_bearing)
    return det, used


def first_fix(det: Detections, beacons: F64, mount: tuple[float, float, float],
              cfg: BeaconConfig, max_scans: int = 200) -> tuple[int, F64, F64]:
    """The first of the first ``max_scans`` scans with a three-beacon ToTal fix: (its index
    in the selection, the pose, its covariance); a DataError when none has one."""
    for k in np.unique(det.scan)[:max_scans]:
        m = det.scan == k
        found = global_fix(det.range[m], det.bearing[m], beacons[:, :2], mount, cfg)
        if found is not None:
            log.info("initial pose from a ToTal fix at scan %d: %s", int(k),
                     np.round(found[0], 3))
            return int(k), found[0], found[1]
    raise DataError("no three-beacon fix in the first scans: give --initial-pose x,y,theta")
