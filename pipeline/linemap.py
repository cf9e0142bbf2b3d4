"""Line maps: scan lines fused across poses, each feature with the chapter's credibility.

Each scan's lines are moved to the map frame with the scan's sensor pose (its uncertainty
added through the Jacobian), matched to the map's features by Mahalanobis distance (and
overlap along the line), and fused in information form. A feature counts n_s scans that
matched it and n_u scans that predicted it (in range, facing, not occluded by what the scan
measured) but did not see it; its credibility is c = 1 − exp(−(n_s/a − n_u/b)), and features
below the threshold are dropped (map maintenance in changing environments).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from .geometry import wrap_angle
from .lines import Lines
from .progress import Progress, no_progress
from .schema import param
from .streams import Stream

F64 = NDArray[np.float64]

LINE_MAP_FORMAT_VERSION = 1


@dataclass(frozen=True)
class LineMapConfig:
    """`loctool build-map --type lines` (predict_min_beams at most 100000)."""

    match_chi2: float = param(0.999, "gate: a line matches a feature inside this chi2(2) "
                              "quantile of their (alpha, r) difference", min=0.0, max=1.0)
    overlap_margin: float = param(0.5, "largest gap along the line between a new line and "
                                  "the feature it extends", unit="m", min=0.0)
    pose_sigma_xy: float = param(0.01, "position uncertainty of the given poses", unit="m",
                                 min=0.0)
    pose_sigma_theta: float = param(0.005, "heading uncertainty of the given poses", unit="rad",
                                    min=0.0)
    credibility_a: float = param(2.0, "a in c = 1 - exp(-(n_s/a - n_u/b))", min=0.0,
                                 min_exclusive=True)
    credibility_b: float = param(2.0, "b in c = 1 - exp(-(n_s/a - n_u/b))", min=0.0,
                                 min_exclusive=True)
    min_credibility: float = param(0.5, "features below this credibility are dropped", max=1.0)
    predict_max_range: float = param(8.0, "a feature further than this is not predicted "
                                     "visible", unit="m", min=0.0, min_exclusive=True)
    predict_max_incidence: float = param(1.2, "nor one seen at a grazing angle beyond this",
                                         unit="rad", min=0.0, max=1.5708)
    predict_min_beams: int = param(8, "nor one that fewer beams than this would fall on",
                                   min=1, max=100_000)


@dataclass
class LineMap:
    """Map features (K of them) in the map frame."""

    alpha: F64
    r: F64
    cov: F64   # (K, 2, 2)
    p0: F64    # (K, 2)
    p1: F64
    n_s: NDArray[np.int64]
    n_u: NDArray[np.int64]

    def credibility(self, a: float, b: float) -> F64:
        """The chapter's c_t = 1 − exp(−(n_s/a − n_u/b))."""
        return 1.0 - np.exp(-(self.n_s / a - self.n_u / b))

    def __len__(self) -> int:
        return int(self.alpha.size)

    def select(self, keep: NDArray[np.bool_]) -> LineMap:
        """The features where ``keep`` is true."""
        return LineMap(self.alpha[keep], self.r[keep], self.cov[keep], self.p0[keep],
                       self.p1[keep], self.n_s[keep], self.n_u[keep])


def scan_beams(scans: Stream) -> list[tuple[F64, F64]]:
    """Every scan's (beam angles, ranges) of a scan stream, for the visibility prediction:
    all beams computed in one pass over the ragged columns, then split per scan."""
    off = np.asarray(scans["offsets"], np.int64)
    n = np.diff(off)
    if not len(n):
        return []
    owner = np.repeat(np.arange(len(n)), n)
    beam = np.arange(off[-1] - off[0]) - np.repeat(off[:-1] - off[0], n)
    angles = np.asarray(scans["angle_min"])[owner] + \
        np.asarray(scans["angle_increment"])[owner] * beam
    ranges = np.asarray(scans["ranges"])[off[0]:off[-1]].astype(float)
    cuts = np.cumsum(n)[:-1]
    return list(zip(np.split(angles, cuts), np.split(ranges, cuts)))


def to_map(lines: Lines, sel: NDArray[np.int64], pose: F64, sxy: float, sth: float
           ) -> tuple[F64, F64, F64, F64, F64]:
    """Lines ``sel`` of a scan taken at sensor pose (x, y, θ) in the map frame:
    α_w = α + θ, r_w = r + x cos α_w + y sin α_w, covariance J Σ Jᵀ + pose terms."""
    x, y, th = pose
    a = wrap_angle(lines.alpha[sel] + th)
    r = lines.r[sel] + x * np.cos(a) + y * np.sin(a)
    c, s = math.cos(th), math.sin(th)
    R = np.array([[c, -s], [s, c]])
    p0 = lines.p0[sel] @ R.T + [x, y]
    p1 = lines.p1[sel] @ R.T + [x, y]
    lever = -x * np.sin(a) + y * np.cos(a)
    J = np.zeros((sel.size, 2, 2))
    J[:, 0, 0] = 1.0
    J[:, 1, 0] = lever
    J[:, 1, 1] = 1.0
    cov = J @ lines.cov[sel] @ np.transpose(J, (0, 2, 1))
    # the pose's own uncertainty: ∂α/∂θ = 1, ∂r/∂(x, y) = (cos α, sin α), ∂r/∂θ = lever
    cov[:, 0, 0] += sth ** 2
    cov[:, 0, 1] += lever * sth ** 2
    cov[:, 1, 0] += lever * sth ** 2
    cov[:, 1, 1] += sxy ** 2 + lever ** 2 * sth ** 2
    flip = r < 0
    r = np.where(flip, -r, r)
    a = wrap_angle(np.where(flip, a + np.pi, a))
    cov[flip, 0, 1] *= -1
    cov[flip, 1, 0] *= -1
    return a, r, cov, p0, p1


def build_line_map(lines: Lines, sensor_poses: F64, scan_ranges: list[tuple[F64, F64]],
                   cfg: LineMapConfig, progress: Progress = no_progress
                   ) -> tuple[LineMap, F64]:
    """Fuse the lines of every scan (``lines.scan`` indexes ``sensor_poses``).

    ``scan_ranges[k]`` = (beam angles, ranges) of scan k, for the visibility prediction.
    Returns the map with every feature and the credibility of each. Bar: the scans.
    """
    gate = chi2.ppf(cfg.match_chi2, 2)
    fm = LineMap(np.zeros(0), np.zeros(0), np.zeros((0, 2, 2)), np.zeros((0, 2)),
                 np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64))
    order = np.argsort(lines.scan, kind="stable")
    bounds = np.searchsorted(lines.scan[order], np.arange(len(sensor_poses) + 1))
    with progress("line map", len(sensor_poses)) as tick:
        for k in range(len(sensor_poses)):
            n_before = len(fm)
            fm, matched = _add_scan_lines(fm, lines, order[bounds[k]:bounds[k + 1]],
                                          sensor_poses[k], cfg, gate)
            unseen = (np.arange(len(fm)) < n_before) & ~matched
            if unseen.any() and scan_ranges:
                fm.n_u[unseen] += _predicted(fm.p0[unseen], fm.p1[unseen], fm.alpha[unseen],
                                             fm.r[unseen], sensor_poses[k], scan_ranges[k],
                                             cfg)
            tick(1, features=len(fm))
    m = _consolidate(fm, gate, cfg.overlap_margin)
    return m, m.credibility(cfg.credibility_a, cfg.credibility_b)


def _add_scan_lines(fm: LineMap, lines: Lines, sel: NDArray[np.int64], pose: F64,
                    cfg: LineMapConfig, gate: float) -> tuple[LineMap, NDArray[np.bool_]]:
    """One scan's lines (``sel``, seen from sensor ``pose``) fused into the features they
    match or added as new ones, one line at a time so that pieces of a wall new in this
    scan join each other. Returns the map and which features the scan matched."""
    n_before = len(fm)
    matched = np.zeros(n_before, bool)
    if not sel.size:
        return fm, matched
    a, r, cov, p0, p1 = to_map(lines, sel, pose, cfg.pose_sigma_xy, cfg.pose_sigma_theta)
    for i in range(sel.size):
        j, sign = _best_match(a[i], r[i], cov[i], p0[i], p1[i], fm.alpha, fm.r, fm.cov, fm.p0,
                              fm.p1, gate, cfg.overlap_margin)
        if j < 0:
            fm = LineMap(np.append(fm.alpha, a[i]), np.append(fm.r, r[i]),
                         np.concatenate([fm.cov, cov[i][None]]),
                         np.concatenate([fm.p0, p0[i][None]]),
                         np.concatenate([fm.p1, p1[i][None]]), np.append(fm.n_s, 1),
                         np.append(fm.n_u, 0))
            matched = np.append(matched, True)
            continue
        _fuse(fm.alpha, fm.r, fm.cov, fm.p0, fm.p1, j, a[i], r[i], cov[i], p0[i], p1[i], sign)
        if not matched[j]:
            if j < n_before:
                fm.n_s[j] += 1
            matched[j] = True
    return fm, matched


def _fuse(A: F64, Rr: F64, P: F64, Q0: F64, Q1: F64, j: int, a: float, r: float, cov: F64,
          p0: F64, p1: F64, sign: float) -> None:
    """Fuse a line (α, r, cov, end points) into feature j in place: information form around
    the feature's angle, end points joined on the fused line. ``sign`` −1: the line is the
    same as (α + π, −r)."""
    ci = np.array(cov, float)
    if sign < 0:
        a, r = a + math.pi, -r
        ci[0, 1] = ci[1, 0] = -ci[0, 1]
    Pi_f, Pi_o = np.linalg.inv(P[j]), np.linalg.inv(ci)
    Pn = np.linalg.inv(Pi_f + Pi_o)
    xo = np.array([A[j] + wrap_angle(a - A[j]), r])
    xn = Pn @ (Pi_f @ np.array([A[j], Rr[j]]) + Pi_o @ xo)
    A[j], Rr[j], P[j] = wrap_angle(xn[0]), xn[1], Pn
    pts = np.stack([Q0[j], Q1[j], p0, p1])
    d = np.array([-math.sin(A[j]), math.cos(A[j])])
    nrm = np.array([math.cos(A[j]), math.sin(A[j])])
    t = pts @ d
    Q0[j] = nrm * Rr[j] + d * t.min()
    Q1[j] = nrm * Rr[j] + d * t.max()


def _consolidate(m: LineMap, gate: float, margin: float) -> LineMap:
    """Merge features that turned out to be one wall (born from pieces an occlusion kept
    apart, then grown to overlap): fused in information form, extents joined, the larger
    counts kept."""
    A, Rr, P, Q0, Q1 = m.alpha.copy(), m.r.copy(), m.cov.copy(), m.p0.copy(), m.p1.copy()
    ns, nu = m.n_s.copy(), m.n_u.copy()
    alive = np.ones(A.size, bool)
    changed = True
    while changed:
        changed = False
        for i in np.nonzero(alive)[0]:
            others = np.nonzero(alive)[0]
            others = others[others != i]
            if others.size == 0:
                break
            j_local, sign = _best_match(A[i], Rr[i], P[i], Q0[i], Q1[i], A[others], Rr[others],
                                        P[others], Q0[others], Q1[others], gate, margin)
            if j_local < 0:
                continue
            j = int(others[j_local])
            _fuse(A, Rr, P, Q0, Q1, j, A[i], Rr[i], P[i], Q0[i], Q1[i], sign)
            ns[j], nu[j] = max(ns[i], ns[j]), min(nu[i], nu[j])
            alive[i] = False
            changed = True
    k = np.nonzero(alive)[0]
    return LineMap(A[k], Rr[k], P[k], Q0[k], Q1[k], ns[k], nu[k])


def _best_match(a: float, r: float, cov: F64, p0: F64, p1: F64, A: F64, Rr: F64, P: F64,
                Q0: F64, Q1: F64, gate: float, margin: float) -> tuple[int, float]:
    """The feature a line belongs to (Mahalanobis gate and overlap along the line), or -1.

    Lines through the origin have r ≈ 0, where (α, r) and (α + π, −r) are the same line:
    both forms are tried."""
    if A.size == 0:
        return -1, 1.0
    best, best_m2, best_sign = -1, gate, 1.0
    for sign in (1.0, -1.0):
        aa = a if sign > 0 else a + math.pi
        da = wrap_angle(aa - A)
        dr = sign * r - Rr
        s00 = cov[0, 0] + P[:, 0, 0]
        s11 = cov[1, 1] + P[:, 1, 1]
        s01 = sign * cov[0, 1] + P[:, 0, 1]   # the flipped form flips the line's cross term
        det = s00 * s11 - s01 ** 2
        m2 = (s11 * da * da - 2 * s01 * da * dr + s00 * dr * dr) / det
        dirs = np.stack([-np.sin(A), np.cos(A)], axis=1)
        f0, f1 = (Q0 * dirs).sum(1), (Q1 * dirs).sum(1)
        o0, o1 = dirs @ p0, dirs @ p1
        gap = np.maximum(np.minimum(o0, o1) - np.maximum(f0, f1),
                         np.minimum(f0, f1) - np.maximum(o0, o1))
        m2 = np.where(gap < margin, m2, np.inf)
        j = int(np.argmin(m2))
        if m2[j] < best_m2:
            best, best_m2, best_sign = j, float(m2[j]), sign
    return best, best_sign


def _predicted(q0: F64, q1: F64, a: F64, r: F64, pose: F64, scan: tuple[F64, F64],
               cfg: LineMapConfig) -> NDArray[np.int64]:
    """1 where a feature should have been seen from ``pose``: its midpoint in range, the
    sensor on its visible side at a non-grazing angle, and the scan's measured range along
    that bearing not shorter (nothing in front of it)."""
    x, y, th = pose
    mid = 0.5 * (q0 + q1)
    v = mid - [x, y]
    dist = np.hypot(v[:, 0], v[:, 1])
    bearing = wrap_angle(np.arctan2(v[:, 1], v[:, 0]) - th)
    normal_dist = r - (x * np.cos(a) + y * np.sin(a))
    inc = np.abs(wrap_angle(np.arctan2(v[:, 1], v[:, 0]) - np.where(normal_dist > 0, a,
                                                                       a + np.pi)))
    angles, ranges = scan
    if angles.size == 0:
        return np.zeros(a.size, np.int64)
    amin, amax = angles.min(), angles.max()
    inc_step = (amax - amin) / max(angles.size - 1, 1)
    j = np.clip(np.round((bearing - amin) / max(inc_step, 1e-9)).astype(int), 0,
                angles.size - 1)
    in_fov = (bearing >= amin - inc_step) & (bearing <= amax + inc_step)
    measured = ranges[j]
    not_occluded = ~np.isfinite(measured) | (measured >= dist - 0.3)
    # beams that would fall on it: the angle it subtends over the beam spacing
    v0, v1 = q0 - [x, y], q1 - [x, y]
    span = np.abs(wrap_angle(np.arctan2(v1[:, 1], v1[:, 0]) - np.arctan2(v0[:, 1], v0[:, 0])))
    enough = span / max(inc_step, 1e-9) >= cfg.predict_min_beams
    ok = (dist < cfg.predict_max_range) & (inc < cfg.predict_max_incidence) & in_fov & \
        not_occluded & enough
    return ok.astype(np.int64)
