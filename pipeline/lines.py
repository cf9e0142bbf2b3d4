"""Line features (α, r) with covariance from laser scans, many scans per numpy call.

Points are segmented at invalid beams and range discontinuities, then split by one of three
extractors: split-and-merge (iterative end-point fit, all segments of all scans split
together), incremental line tracking (a line grows while its total-least-squares residual
stays small; prefix sums evaluate every candidate end at once) and RANSAC. Every segment ends
in a total-least-squares fit in polar form, r = x cos α + y sin α, canonical r ≥ 0 and
α in (−π, π], with its covariance propagated from the range noise σ_ρ (and the bearing noise
σ_θ when configured) through the closed-form Jacobians of α and r with respect to each
point (Arras & Siegwart 1997). Collinear neighbours are merged when a χ² test on their
(α, r) difference passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from .geometry import wrap_angle
from .progress import Progress, no_progress
from .schema import param
from .streams import Stream

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class LinesConfig:
    """`loctool lines` and the line features of every later stage (min_points and
    ransac_iterations at most 100000: RANSAC draws its samples at once)."""

    extractor: Literal["split_and_merge", "incremental", "ransac"] = param(
        "split_and_merge", "line extractor")
    sigma_range: float = param(0.01, "range noise sigma_rho of the laser", unit="m", min=0.0,
                               min_exclusive=True)
    wall_sigma: float = param(0.0, "the walls' own deviation from a straight line (real walls "
                              "bow and carry skirting, pillars, clutter; it does not average "
                              "out over a line's points): added to each line's r variance, and "
                              "as a tilt over the line's length to its alpha variance; 0: walls "
                              "as straight as the simulator's", unit="m", min=0.0)
    sigma_bearing: float = param(0.0, "bearing noise sigma_theta (0: bearings exact)",
                                 unit="rad", min=0.0)
    split_distance: float = param(0.04, "split-and-merge: split where a point is further than "
                                  "this from the chord", unit="m", min=0.0, min_exclusive=True)
    discontinuity: float = param(0.15, "a range jump larger than this (plus 5% of the range) "
                                 "between neighbouring beams starts a new segment", unit="m",
                                 min=0.0, min_exclusive=True)
    min_points: int = param(8, "fewest points of a line", min=2, max=100_000)
    min_length: float = param(0.3, "shortest line", unit="m", min=0.0)
    max_range: float = param(0.0, "ignore beams further than this (0: the scan's range_max)",
                             unit="m", min=0.0)
    merge_chi2: float = param(0.99, "merge neighbours whose (alpha, r) difference is inside "
                              "this chi2(2) quantile", min=0.0, max=1.0)
    merge_gap: float = param(0.3, "... and whose facing end points are closer than this (a "
                             "door or an alcove between two collinear walls stays a gap)",
                             unit="m", min=0.0)
    incremental_rms: float = param(0.02, "incremental: largest RMS distance of the points to "
                                   "the growing line", unit="m", min=0.0, min_exclusive=True)
    ransac_iterations: int = param(60, "RANSAC: samples per line", min=1, max=100_000)
    ransac_inlier: float = param(0.03, "RANSAC: inlier distance", unit="m", min=0.0,
                                 min_exclusive=True)


@dataclass(frozen=True)
class Lines:
    """Extracted lines of many scans: row i belongs to scan ``scan[i]``."""

    scan: I64
    alpha: F64
    r: F64
    cov: F64          # (L, 2, 2) over (alpha, r)
    p0: F64           # (L, 2) end points in the laser frame
    p1: F64
    n_points: I64

    def __len__(self) -> int:
        return int(self.alpha.size)


def _segment_bounds(ranges: F64, angles: F64, valid: NDArray[np.bool_], cfg: LinesConfig
                    ) -> tuple[I64, I64, I64]:
    """Runs of consecutive valid beams without a range jump: (scan, start, stop) per run,
    start/stop as flat indices into the (B*n) beams."""
    B, n = ranges.shape
    r = np.where(valid, ranges, np.nan)
    with np.errstate(invalid="ignore"):
        jump = np.abs(np.diff(r, axis=1)) > cfg.discontinuity + 0.05 * np.fmin(r[:, 1:], r[:, :-1])
    brk = np.ones((B, n + 1), bool)  # brk[:, j]: a boundary before beam j
    brk[:, 1:n] = jump | ~valid[:, 1:] | ~valid[:, :-1]
    # a run starts at a valid beam with a boundary before it, ends at the next boundary
    b_idx, j_idx = np.nonzero(brk[:, :n] & valid)
    run_start = b_idx * n + j_idx
    # end of each run: the next boundary position after its start
    bounds_b, bounds_j = np.nonzero(brk[:, 1:])
    ends_flat = bounds_b * n + bounds_j + 1       # exclusive stop of a run ending at a boundary
    pos = np.searchsorted(ends_flat, run_start, side="right")
    run_stop = ends_flat[np.minimum(pos, ends_flat.size - 1)]
    keep = (run_stop - run_start) >= cfg.min_points
    return b_idx[keep], run_start[keep], run_stop[keep]


def _fit(x: F64, y: F64, theta: F64, rho: F64, seg_start: I64, seg_stop: I64,
         cfg: LinesConfig) -> tuple[F64, F64, F64, F64, F64]:
    """TLS polar fit of each contiguous segment [start, stop) of the flat point arrays."""
    lens = seg_stop - seg_start
    sid = np.repeat(np.arange(seg_start.size), lens)
    idx = np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens) + np.repeat(
        seg_start, lens)
    return _fit_points(x, y, theta, idx, sid, seg_start.size, cfg)


def _fit_points(x: F64, y: F64, theta: F64, idx: I64, sid: I64, nseg: int, cfg: LinesConfig
                ) -> tuple[F64, F64, F64, F64, F64]:
    """TLS polar fit of point sets: point ``idx[j]`` belongs to line ``sid[j]`` (sorted).

    Returns alpha, r, cov (S, 2, 2), and the first and last points' projections (S, 2).
    """
    n = np.bincount(sid, minlength=nseg).astype(float)
    n = np.where(n > 0, n, 1.0)
    mx = np.bincount(sid, x[idx], nseg) / n
    my = np.bincount(sid, y[idx], nseg) / n
    dx, dy = x[idx] - mx[sid], y[idx] - my[sid]
    sxx = np.bincount(sid, dx * dx, nseg)
    syy = np.bincount(sid, dy * dy, nseg)
    sxy = np.bincount(sid, dx * dy, nseg)
    u, v = -2.0 * sxy, syy - sxx
    alpha = 0.5 * np.arctan2(u, v)
    r = mx * np.cos(alpha) + my * np.sin(alpha)
    # Jacobians of alpha and r with respect to each point's range (and bearing)
    ct, st = np.cos(theta[idx]), np.sin(theta[idx])
    denom = (u * u + v * v)[sid]
    denom = np.where(denom > 0, denom, np.inf)
    a_s = alpha[sid]
    ca, sa = np.cos(a_s), np.sin(a_s)
    lever = (-mx * np.sin(alpha) + my * np.cos(alpha))[sid]

    def jac(dxi: F64, dyi: F64) -> tuple[F64, F64]:
        d_sxx, d_syy = 2 * dx * dxi, 2 * dy * dyi
        d_sxy = dx * dyi + dy * dxi
        du, dv = -2 * d_sxy, d_syy - d_sxx
        ja = 0.5 * (v[sid] * du - u[sid] * dv) / denom
        jr = (dxi * ca + dyi * sa) / n[sid] + lever * ja
        return ja, jr

    ja, jr = jac(ct, st)
    s2 = cfg.sigma_range ** 2
    caa = np.bincount(sid, ja * ja, nseg) * s2
    car = np.bincount(sid, ja * jr, nseg) * s2
    crr = np.bincount(sid, jr * jr, nseg) * s2
    if cfg.sigma_bearing > 0:
        jb_a, jb_r = jac(-y[idx], x[idx])
        t2 = cfg.sigma_bearing ** 2
        caa += np.bincount(sid, jb_a * jb_a, nseg) * t2
        car += np.bincount(sid, jb_a * jb_r, nseg) * t2
        crr += np.bincount(sid, jb_r * jb_r, nseg) * t2
    flip = r < 0
    r = np.where(flip, -r, r)
    alpha = wrap_angle(np.where(flip, alpha + np.pi, alpha))
    car = np.where(flip, -car, car)
    cov = np.stack([np.stack([caa, car], -1), np.stack([car, crr], -1)], -2)
    ca2, sa2 = np.cos(alpha), np.sin(alpha)

    def project(i: I64) -> F64:
        px, py = x[i], y[i]
        d = px * ca2 + py * sa2 - r
        return np.stack([px - d * ca2, py - d * sa2], axis=1)

    first = np.full(nseg, -1, np.int64)
    last = np.full(nseg, -1, np.int64)
    first[sid[::-1]] = idx[::-1]
    last[sid] = idx
    p0, p1 = project(first), project(last)
    if cfg.wall_sigma > 0:
        # a deviation w of the wall from its line, independent of the beams: var(r) += w²,
        # and the tilt it allows over the length L (uniform along it): var(α) += 12 w² / L²
        w2 = cfg.wall_sigma ** 2
        L2 = np.maximum(np.sum((p1 - p0) ** 2, axis=1), 1e-4)
        cov = cov + np.stack([np.stack([12 * w2 / L2, np.zeros(nseg)], -1),
                              np.stack([np.zeros(nseg), np.full(nseg, w2)], -1)], -2)
    return alpha, r, cov, p0, p1


def _split_and_merge(x: F64, y: F64, starts: I64, stops: I64, cfg: LinesConfig
                     ) -> tuple[I64, I64]:
    """Iterative end-point fit over all segments at once (no recursion per scan)."""
    final_s, final_e = [], []
    s, e = starts.copy(), stops.copy()
    while s.size:
        lens = e - s
        sid = np.repeat(np.arange(s.size), lens)
        idx = np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens) + np.repeat(s, lens)
        ax, ay = x[s][sid], y[s][sid]
        bx, by = x[e - 1][sid], y[e - 1][sid]
        ux, uy = bx - ax, by - ay
        norm = np.hypot(ux, uy)
        norm = np.where(norm > 0, norm, 1.0)
        dist = np.abs((x[idx] - ax) * uy - (y[idx] - ay) * ux) / norm
        # per segment: the farthest point (reduceat over the contiguous runs)
        offs = np.cumsum(lens) - lens
        dmax = np.maximum.reduceat(dist, offs)
        is_max = dist == np.repeat(dmax, lens)
        first = np.full(s.size, -1)
        pos = np.nonzero(is_max)[0]
        first[sid[pos[::-1]]] = idx[pos[::-1]]   # first occurrence wins (reversed write)
        split = (dmax > cfg.split_distance) & (lens >= 2 * cfg.min_points // 2 + 2)
        done = ~split
        final_s.append(s[done])
        final_e.append(e[done])
        k = first[split]
        k = np.clip(k, s[split] + 1, e[split] - 1)
        s, e = np.concatenate([s[split], k]), np.concatenate([k, e[split]])
    if not final_s:                   # no segment at all (every beam invalid)
        return starts.copy(), stops.copy()
    return np.concatenate(final_s), np.concatenate(final_e)


def _incremental(x: F64, y: F64, starts: I64, stops: I64, cfg: LinesConfig) -> tuple[I64, I64]:
    """Line tracking: from each start, the longest run whose TLS residual RMS stays small.

    Prefix sums give the scatter of every candidate run [s, e) at once; the loop is per
    line, not per point."""
    cx = np.concatenate([[0.0], np.cumsum(x)])
    cy = np.concatenate([[0.0], np.cumsum(y)])
    cxx = np.concatenate([[0.0], np.cumsum(x * x)])
    cyy = np.concatenate([[0.0], np.cumsum(y * y)])
    cxy = np.concatenate([[0.0], np.cumsum(x * y)])
    out_s, out_e = [], []
    m = cfg.min_points
    for s0, e0 in zip(starts.tolist(), stops.tolist()):
        s = s0
        while e0 - s >= m:
            e = np.arange(s + m, e0 + 1)
            n = (e - s).astype(float)
            sx, sy = cx[e] - cx[s], cy[e] - cy[s]
            sxx = cxx[e] - cxx[s] - sx * sx / n
            syy = cyy[e] - cyy[s] - sy * sy / n
            sxy = cxy[e] - cxy[s] - sx * sy / n
            lam = 0.5 * (sxx + syy - np.sqrt((sxx - syy) ** 2 + 4 * sxy * sxy))
            bad = np.nonzero(np.sqrt(np.maximum(lam, 0) / n) > cfg.incremental_rms)[0]
            end = int(e[bad[0] - 1]) if bad.size and bad[0] > 0 else (
                int(e[-1]) if not bad.size else s + m)
            out_s.append(s)
            out_e.append(end)
            s = end
    return np.array(out_s, np.int64), np.array(out_e, np.int64)


def _ransac(x: F64, y: F64, starts: I64, stops: I64, cfg: LinesConfig,
            rng: np.random.Generator) -> tuple[I64, I64]:
    """RANSAC per segment: the sampled line with most inliers claims their contiguous run,
    then the rest of the segment is searched again (loops per line and sample batch)."""
    out_s, out_e = [], []
    m = cfg.min_points
    pending = list(zip(starts.tolist(), stops.tolist()))
    while pending:
        s, e = pending.pop()
        if e - s < m:
            continue
        k = cfg.ransac_iterations
        i = rng.integers(s, e, k)
        j = rng.integers(s, e, k)
        ok = i != j
        i, j = i[ok], j[ok]
        if i.size == 0:
            continue
        ux, uy = x[j] - x[i], y[j] - y[i]
        nrm = np.hypot(ux, uy)
        nrm = np.where(nrm > 0, nrm, 1.0)
        px, py = x[s:e], y[s:e]
        d = np.abs((px[None, :] - x[i][:, None]) * uy[:, None]
                   - (py[None, :] - y[i][:, None]) * ux[:, None]) / nrm[:, None]
        inl = d < cfg.ransac_inlier
        best = int(np.argmax(inl.sum(axis=1)))
        mask = inl[best]
        # the longest contiguous run of inliers
        edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
        rs, re_ = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
        if rs.size == 0:
            continue
        longest = int(np.argmax(re_ - rs))
        a, b = s + int(rs[longest]), s + int(re_[longest])
        if b - a < m:
            continue
        out_s.append(a)
        out_e.append(b)
        pending += [(s, a), (b, e)]
    return np.array(out_s, np.int64), np.array(out_e, np.int64)


def _trim(x: F64, y: F64, theta: F64, rho: F64, s: I64, e: I64, cfg: LinesConfig,
          passes: int = 3) -> tuple[I64, I64]:
    """Drop end points further than 3σ_ρ from their segment's fit (a corner's point of the
    neighbouring wall within the split distance would otherwise bias the line)."""
    tol = 3.0 * cfg.sigma_range
    for _ in range(passes):
        if s.size == 0:
            break
        alpha, r, *_ = _fit(x, y, theta, rho, s, e, cfg)
        ca, sa = np.cos(alpha), np.sin(alpha)
        d0 = np.abs(x[s] * ca + y[s] * sa - r)
        d1 = np.abs(x[e - 1] * ca + y[e - 1] * sa - r)
        cut0, cut1 = d0 > tol, d1 > tol
        if not (cut0.any() or cut1.any()):
            break
        s, e = s + cut0, e - cut1
        ok = (e - s) >= cfg.min_points
        s, e = s[ok], e[ok]
    return s, e


def _merge(alpha: F64, r: F64, cov: F64, seg_scan: I64, s: I64, e: I64, cfg: LinesConfig,
           x: F64, y: F64) -> tuple[I64, I64, I64]:
    """Merge neighbouring segments of one scan that are collinear by a χ² test on their
    (α, r) difference. Returns the segments sorted (s, e) and the line each belongs to; a
    merged line is fitted on its members' points only, never on the beams between them."""
    order = np.lexsort((s, seg_scan))
    s, e, sc = s[order], e[order], seg_scan[order]
    if s.size < 2:
        return s, e, np.arange(s.size)
    a, rr, P = alpha[order], r[order], cov[order]
    d = np.stack([wrap_angle(a[1:] - a[:-1]), rr[1:] - rr[:-1]], axis=1)
    S = P[1:] + P[:-1]
    m2 = np.einsum("ni,ni->n", d, np.linalg.solve(S, d[..., None])[..., 0])
    gap = np.hypot(x[s[1:]] - x[e[:-1] - 1], y[s[1:]] - y[e[:-1] - 1])
    join = (sc[1:] == sc[:-1]) & (m2 < chi2.ppf(cfg.merge_chi2, 2)) & (gap < cfg.merge_gap)
    group = np.concatenate([[0], np.cumsum(~join)])
    return s, e, group


def lines_of_ranges(ranges: F64, angles: F64, range_max: F64, cfg: LinesConfig,
                    rng: np.random.Generator | None = None) -> Lines:
    """Lines of B scans of n beams: ranges (B, n), beam angles (B, n) in the laser frame."""
    ranges = np.asarray(ranges, float)
    angles = np.asarray(angles, float)
    B, n = ranges.shape
    rmax = np.asarray(range_max, float).reshape(-1, 1)
    if cfg.max_range > 0:
        rmax = np.minimum(rmax, cfg.max_range)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(ranges) & (ranges > 0) & (ranges < rmax)
    scan_of, starts, stops = _segment_bounds(ranges, angles, valid, cfg)
    rho, theta = ranges.reshape(-1), angles.reshape(-1)
    with np.errstate(invalid="ignore"):
        x, y = rho * np.cos(theta), rho * np.sin(theta)
    x = np.where(np.isfinite(x), x, 0.0)
    y = np.where(np.isfinite(y), y, 0.0)
    if cfg.extractor == "split_and_merge":
        s, e = _split_and_merge(x, y, starts, stops, cfg)
    elif cfg.extractor == "incremental":
        s, e = _incremental(x, y, starts, stops, cfg)
    else:
        s, e = _ransac(x, y, starts, stops, cfg, rng or np.random.default_rng(0))
    s, e = s[(e - s) >= cfg.min_points], e[(e - s) >= cfg.min_points]
    s, e = _trim(x, y, theta, rho, s, e, cfg)
    alpha, r, cov, _, _ = _fit(x, y, theta, rho, s, e, cfg)
    s, e, group = _merge(alpha, r, cov, s // n, s, e, cfg, x, y)
    lens = e - s
    idx = np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens) + np.repeat(s, lens)
    sid = np.repeat(group, lens)
    ng = int(group[-1]) + 1 if group.size else 0
    alpha, r, cov, p0, p1 = _fit_points(x, y, theta, idx, sid, ng, cfg)
    npts = np.bincount(sid, minlength=ng).astype(np.int64)
    gscan = np.zeros(ng, np.int64)
    gscan[group] = s // n
    keep = np.hypot(*(p1 - p0).T) >= cfg.min_length
    sel = np.nonzero(keep)[0]
    return Lines(gscan[sel], alpha[sel], r[sel], cov[sel], p0[sel], p1[sel], npts[sel])


# ---------------------------------------------------------------------------------------
# scoring against a known world (simulated scans)

def wall_lines(segments: F64, sensor_pose: F64) -> tuple[F64, F64, F64, F64]:
    """World wall segments (K, 4) as (alpha, r) and end points in a sensor's frame."""
    x, y, th = sensor_pose
    c, s = math.cos(th), math.sin(th)

    def to_sensor(px: F64, py: F64) -> F64:
        dx, dy = px - x, py - y
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)

    a = to_sensor(segments[:, 0], segments[:, 1])
    b = to_sensor(segments[:, 2], segments[:, 3])
    d = b - a
    alpha = np.arctan2(d[:, 0], -d[:, 1])           # normal of the segment
    r = a[:, 0] * np.cos(alpha) + a[:, 1] * np.sin(alpha)
    flip = r < 0
    alpha = wrap_angle(np.where(flip, alpha + np.pi, alpha))
    return alpha, np.abs(r), a, b


@dataclass(frozen=True)
class LineScore:
    """Precision/recall of extracted lines against the true walls, and their errors."""

    precision: float
    recall: float
    mean_abs_alpha_error_rad: float
    mean_abs_r_error_m: float
    nees: F64              # NEES of each matched line over (alpha, r)
    matched: int
    extracted: int
    visible_walls: int


def score_lines(lines: Lines, segments: F64, sensor_poses: F64, visible: list[set[int]],
                alpha_tol: float = math.radians(2), r_tol: float = 0.05) -> LineScore:
    """Match lines to walls: α within ``alpha_tol``, r within ``r_tol`` and at least half of
    the line lying on the wall. ``visible[k]`` holds the walls scan k sees well enough to
    expect a line (recall's denominator)."""
    matched, found, ea, er, ne = 0, 0, [], [], []
    seen_walls = sum(len(v) for v in visible)
    for k in range(len(sensor_poses)):
        sel = np.nonzero(lines.scan == k)[0]
        if sel.size == 0:
            continue
        wa, wr, wa0, wb0 = wall_lines(segments, sensor_poses[k])
        hit: set[int] = set()
        for i in sel:
            da = np.abs(wrap_angle(lines.alpha[i] - wa))
            dr = np.abs(lines.r[i] - wr)
            # near r = 0, (alpha, r) and (alpha + pi, -r) are the same line
            da2 = np.abs(wrap_angle(lines.alpha[i] + np.pi - wa))
            dr2 = np.abs(lines.r[i] + wr)
            flip = (da2 < da) & (dr2 < r_tol)
            da, dr = np.where(flip, da2, da), np.where(flip, dr2, dr)
            cand = np.nonzero((da < alpha_tol) & (dr < r_tol))[0]
            best = None
            for w in cand:
                u = wb0[w] - wa0[w]
                L2 = float(u @ u)
                t0 = float((lines.p0[i] - wa0[w]) @ u) / L2
                t1 = float((lines.p1[i] - wa0[w]) @ u) / L2
                lo, hi = sorted((t0, t1))
                inside = max(0.0, min(hi, 1.0) - max(lo, 0.0))
                if hi - lo > 0 and inside / (hi - lo) >= 0.5:
                    if best is None or dr[w] < dr[best]:
                        best = w
            if best is not None:
                matched += 1
                hit.add(int(best))
                sgn = -1.0 if flip[best] else 1.0
                e = np.array([wrap_angle(lines.alpha[i] + (np.pi if sgn < 0 else 0.0) - wa[best]),
                              sgn * lines.r[i] - wr[best]])
                ea.append(abs(e[0]))
                er.append(abs(e[1]))
                ne.append(float(e @ np.linalg.solve(lines.cov[i], e)))
        found += len(hit & visible[k])
    n = len(lines)
    return LineScore(matched / n if n else float("nan"),
                     found / seen_walls if seen_walls else float("nan"),
                     float(np.mean(ea)) if ea else float("nan"),
                     float(np.mean(er)) if er else float("nan"),
                     np.array(ne), matched, n, seen_walls)


def lines_of_scans(stream: Stream, cfg: LinesConfig, rng: np.random.Generator | None = None,
                   batch: int = 2048, progress: Progress = no_progress) -> Lines:
    """Lines of every scan of a scan Stream (scans grouped by beam count, batched; the
    ``progress`` bar "lines" ticks per batch of scans, with the lines found so far)."""
    off = np.asarray(stream["offsets"])
    nbeams = np.diff(off)
    amin = np.asarray(stream["angle_min"], float)
    inc = np.asarray(stream["angle_increment"], float)
    rmax = np.asarray(stream["range_max"], float)
    ranges_all = stream["ranges"]
    parts: list[Lines] = []
    with progress("lines", len(nbeams)) as tick:
        for nb in np.unique(nbeams):
            scans = np.nonzero(nbeams == nb)[0]
            if nb < cfg.min_points:
                tick(scans.size, lines=sum(map(len, parts)))
                continue
            for i in range(0, scans.size, batch):
                k = scans[i:i + batch]
                pos = off[k][:, None] + np.arange(nb)[None, :]
                R = np.asarray(ranges_all[pos.reshape(-1)], float).reshape(k.size, nb)
                A = amin[k, None] + inc[k, None] * np.arange(nb)[None, :]
                L = lines_of_ranges(R, A, rmax[k], cfg, rng)
                parts.append(Lines(k[L.scan], L.alpha, L.r, L.cov, L.p0, L.p1, L.n_points))
                tick(k.size, lines=sum(map(len, parts)))
    if not parts:
        z = np.zeros(0)
        return Lines(np.zeros(0, np.int64), z, z, np.zeros((0, 2, 2)), np.zeros((0, 2)),
                     np.zeros((0, 2)), np.zeros(0, np.int64))
    cat = [np.concatenate([getattr(p, f) for p in parts]) for f in
           ("scan", "alpha", "r", "cov", "p0", "p1", "n_points")]
    order = np.argsort(cat[0], kind="stable")
    return Lines(*(c[order] for c in cat))
