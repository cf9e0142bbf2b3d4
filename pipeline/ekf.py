"""EKF localization against a line map: the chapter's five steps.

1. Prediction: x' = x ⊕ Δ with Δ the odometry's relative motion between two scans and Σ_Δ
   its covariance from the error model; P' = F_x P F_xᵀ + F_Δ Σ_Δ F_Δᵀ.
2. Observation: the scan's line features z_j = (α_j, r_j) with Σ_R,j.
3. Measurement prediction: each map line in the sensor frame, ẑ_i = h_i(x) with the laser
   mounting: α̂ = α_w − θ_s, r̂ = r_w − (x_s cos α_w + y_s sin α_w) (r̂ < 0 flips α̂ by π),
   and its Jacobian ∇h_i (the chapter's [0 0 −1; −cos α_w −sin α_w 0] plus the lever arm).
4. Matching: v_ij = z_j − ẑ_i, Σ_IN = ∇h P ∇hᵀ + Σ_R (+ the map line's covariance); pairs
   with vᵀ Σ_IN⁻¹ v ≤ g² whose segments overlap; each observation takes its nearest line.
5. Estimation: all matches stacked in one update, Joseph form.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from .errors import DataError
from .geometry import mount_pose, wrap_angle
from .linemap import LineMap
from .lines import Lines
from .mapfit import ConvergenceConfig
from .progress import Progress, no_progress
from .schema import check_items, param, section

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class EkfConfig:
    """`loctool localize --method ekf`."""

    gate_chi2: float = param(0.99, "matching gate g^2 as a chi2(2) quantile", min=0.0, max=1.0)
    association: Literal["nearest", "jcbb"] = param(
        "nearest", "one-to-many conflicts: nearest neighbour, or joint compatibility branch "
        "and bound (Neira & Tardos 2001)")
    initial_sigma: tuple[float, float, float] = param(
        (0.1, 0.1, 0.05), "initial pose standard deviations (x, y, theta)", unit="m, m, rad")
    initial_pose: tuple[float, float, float] | None = param(
        None, "initial pose (x, y, theta) in the map frame; null: --initial-pose or the first "
        "ground-truth pose", unit="m, m, rad")
    overlap_margin: float = param(0.5, "an observed segment must come this close to the map "
                                  "segment along the line", unit="m", min=0.0)
    max_range: float = param(12.0, "map lines further than this are not predicted", unit="m",
                             min=0.0, min_exclusive=True)
    lost_no_match_s: float = param(1.5, "lost when observations have kept arriving and none "
                                   "has matched for this long", unit="s", min=0.0,
                                   min_exclusive=True)
    lost_nis_window_s: float = param(2.0, "... or when most updates in this window had a NIS "
                                     "above its 99.9% bound", unit="s", min=0.0,
                                     min_exclusive=True)
    lost_reject_share: float = param(0.3, "... or when more than this share of the lines "
                                     "observed in that window matched no map line", min=0.0,
                                     max=1.0)
    min_credibility: float = param(0.0, "map lines below this credibility are ignored")
    convergence: ConvergenceConfig = section(ConvergenceConfig, "the map fit of the scans at "
                                             "the estimate (fit_tolerance, converged_fit); the "
                                             "same keys as mcl's and grid's")

    def __post_init__(self) -> None:
        check_items(self, "initial_sigma")


@dataclass(frozen=True)
class EkfResult:
    """A pose and covariance per scan, and what each update did."""

    poses: F64          # (N, 3) base_link in map
    covariances: F64    # (N, 3, 3)
    matched: NDArray[np.int64]
    observed: NDArray[np.int64]
    rejected: NDArray[np.int64]
    nis: F64            # NIS of each update (NaN without matches)
    nis_dof: NDArray[np.int64]
    lost: NDArray[np.bool_]


def _predict(x: F64, P: F64, d: F64, Q: F64) -> tuple[F64, F64]:
    """x ⊕ Δ and F_x P F_xᵀ + F_Δ Σ_Δ F_Δᵀ (step 1)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    Fx = np.array([[1, 0, -s * d[0] - c * d[1]], [0, 1, c * d[0] - s * d[1]], [0, 0, 1]])
    Fd = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return _compose(x, d), Fx @ P @ Fx.T + Fd @ Q @ Fd.T


def _joseph(x: F64, P: F64, v: F64, H: F64, R: F64) -> tuple[F64, F64, float]:
    """All matches stacked in one Joseph-form update (step 5); returns x, P and the NIS."""
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    x = x + K @ v
    x[2] = float(wrap_angle(x[2]))
    IKH = np.eye(3) - K @ H
    P = IKH @ P @ IKH.T + K @ R @ K.T
    return x, 0.5 * (P + P.T), float(v @ np.linalg.solve(S, v))


class _LostMonitor:
    """Lost when nothing matched for a while, when most NIS in a window were too high, or
    when too many observations in that window matched nothing."""

    def __init__(self, cfg: EkfConfig, t0: int):
        self.cfg = cfg
        self.last_match = t0
        self.nis: list[tuple[int, bool]] = []
        self.obs: list[tuple[int, int, int]] = []
        self.bounds: dict[int, float] = {}

    def step(self, t: int, observed: int, rejected: int, nis: float, dof: int) -> bool:
        cfg = self.cfg
        if observed == 0:
            self.last_match = t  # seeing nothing is no evidence of being lost
        if dof:
            self.last_match = t
            b = self.bounds.setdefault(dof, chi2.ppf(0.999, dof))
            self.nis.append((t, bool(nis > b)))
        self.obs.append((t, observed, rejected))
        w = int(cfg.lost_nis_window_s * 1e9)
        while self.nis and self.nis[0][0] < t - w:
            self.nis.pop(0)
        while self.obs and self.obs[0][0] < t - w:
            self.obs.pop(0)
        high = sum(h for _, h in self.nis)
        n_obs = sum(o for _, o, _ in self.obs)
        n_rej = sum(r for _, _, r in self.obs)
        return (t - self.last_match > cfg.lost_no_match_s * 1e9) or (
            len(self.nis) >= 5 and high > 0.5 * len(self.nis)) or (
            n_obs >= 10 and n_rej > cfg.lost_reject_share * n_obs)


def _mahalanobis2(v: F64, S: F64) -> F64:
    """vᵀ S⁻¹ v for (..., 2) innovations and (..., 2, 2) covariances, written out."""
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] ** 2
    return (S[..., 1, 1] * v[..., 0] ** 2 - 2 * S[..., 0, 1] * v[..., 0] * v[..., 1]
            + S[..., 0, 0] * v[..., 1] ** 2) / det


def _nearest(d2: F64) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Each observation's nearest feature (row minimum) and whether it passed (finite)."""
    best = np.argmin(d2, axis=1)
    return best, np.isfinite(d2[np.arange(d2.shape[0]), best])


def _stack(v: F64, H: F64, best: NDArray[np.int64], good: NDArray[np.bool_]
           ) -> tuple[NDArray[np.int64], NDArray[np.int64], F64, F64]:
    """The matched (observation j, feature i) pairs with their innovations and Jacobians
    stacked for one update."""
    j = np.nonzero(good)[0]
    i = best[j]
    return j, i, v[j, i].reshape(-1), H[i].reshape(-1, 3)


def _pair_noise(Rz: F64, Mc: F64, j: NDArray[np.int64], i: NDArray[np.int64]) -> F64:
    """The noise of observations j matched to map lines i: each observation's own plus the
    map line's, as one block-diagonal matrix."""
    return _block_diag(Rz[j] + Mc[i])


def _block_diag(blocks: F64) -> F64:
    """(n, 2, 2) blocks as one (2n, 2n) block-diagonal matrix."""
    n = len(blocks)
    out = np.zeros((2 * n, 2 * n))
    for q in range(n):
        out[2 * q:2 * q + 2, 2 * q:2 * q + 2] = blocks[q]
    return out


def _update(x: F64, P: F64, v: F64, H: F64, best: NDArray[np.int64], good: NDArray[np.bool_],
            noise: Callable[[NDArray[np.int64], NDArray[np.int64]], F64]
            ) -> tuple[F64, F64, float, int, int]:
    """Step 5 for the matched pairs: x, P, the NIS, its degrees of freedom and the number
    of matches; ``noise(j, i)`` is the stacked measurement noise of observations j paired
    with map features i."""
    j, i, vv, HH = _stack(v, H, best, good)
    x, P, nis = _joseph(x, P, vv, HH, noise(j, i))
    return x, P, nis, int(vv.size), int(j.size)


def _compose(x: F64, d: F64) -> F64:
    c, s = math.cos(x[2]), math.sin(x[2])
    return np.array([x[0] + c * d[0] - s * d[1], x[1] + s * d[0] + c * d[1],
                     float(wrap_angle(x[2] + d[2]))])


def line_measurement(x: F64, alpha: F64, r: F64, mount: tuple[float, float, float]
                     ) -> tuple[F64, F64, F64, F64]:
    """Step 3 for map lines (α_w, r_w) (I,) seen from robot pose ``x`` through the laser
    ``mount`` (x, y, yaw in base_link): the predicted (α̂, r̂) (I,) each, the Jacobian ∇h
    (I, 2, 3) with respect to x, y, θ, and G (I, 2, 2), the Jacobian with respect to the map
    line's own (α_w, r_w).

    α̂ = α_w − θ_s, r̂ = r_w − (x_s cos α_w + y_s sin α_w) for the sensor pose s; a negative r̂
    flips the line to (α̂ + π, −r̂), and its rows of ∇h and G change sign with it. The
    chapter's ∇h = [0 0 −1; −cos α_w −sin α_w 0] gains the lever arm of the mounting in its
    θ column: ∂r̂/∂θ = −(∂x_s/∂θ cos α_w + ∂y_s/∂θ sin α_w)."""
    xs, ys, ths, dxs_dth, dys_dth = mount_pose(x, mount)
    ca, sa = np.cos(alpha), np.sin(alpha)
    a_hat = wrap_angle(alpha - ths)
    r_hat = r - (xs * ca + ys * sa)
    flip = r_hat < 0
    sign = np.where(flip, -1.0, 1.0)
    a_hat = wrap_angle(np.where(flip, a_hat + np.pi, a_hat))
    r_hat = np.abs(r_hat)
    H = np.zeros((alpha.size, 2, 3))
    H[:, 0, 2] = -1.0
    H[:, 1, 0] = -ca * sign
    H[:, 1, 1] = -sa * sign
    H[:, 1, 2] = -(dxs_dth * ca + dys_dth * sa) * sign
    G = np.zeros((alpha.size, 2, 2))
    G[:, 0, 0] = 1.0
    G[:, 1, 0] = (xs * sa - ys * ca) * sign
    G[:, 1, 1] = sign
    return a_hat, r_hat, H, G


def beacon_measurement(x: F64, beacons: F64, mount: tuple[float, float, float]
                       ) -> tuple[F64, F64, F64]:
    """Step 3 for point landmarks (M, 2): the predicted range ρ and bearing φ (M,) each from
    robot pose ``x`` through the ``mount``, and ∇h (M, 2, 3).

    ρ = |b − s|, φ = atan2(b_y − y_s, b_x − x_s) − θ_s; ∇h by the chain rule through the
    mounting's lever arm (∂x_s/∂θ, ∂y_s/∂θ)."""
    xs, ys, ths, dxs, dys = mount_pose(x, mount)
    dx, dy = beacons[:, 0] - xs, beacons[:, 1] - ys
    rho = np.hypot(dx, dy)
    rho = np.maximum(rho, 1e-6)
    phi = wrap_angle(np.arctan2(dy, dx) - ths)
    H = np.zeros((len(beacons), 2, 3))
    H[:, 0, 0], H[:, 0, 1] = -dx / rho, -dy / rho
    H[:, 0, 2] = (-dx * dxs - dy * dys) / rho
    H[:, 1, 0], H[:, 1, 1] = dy / rho ** 2, -dx / rho ** 2
    H[:, 1, 2] = (dy * dxs - dx * dys) / rho ** 2 - 1.0
    return rho, phi, H


def run_ekf(stamps: NDArray[np.int64], deltas: F64, delta_covs: F64, lines: Lines,
            m: LineMap, credibility: F64, mount: tuple[float, float, float], x0: F64,
            P0: F64, cfg: EkfConfig, progress: Progress = no_progress) -> EkfResult:
    """Filter over N scans: ``deltas[k]``/``delta_covs[k]`` is the odometry motion from scan
    k−1 to k in the robot frame of scan k−1 (row 0 unused); ``lines.scan`` indexes scans."""
    keep = credibility >= cfg.min_credibility
    A, R_, MC = m.alpha[keep], m.r[keep], m.cov[keep]
    Q0, Q1 = m.p0[keep], m.p1[keep]
    has_ends = np.all(np.isfinite(Q0), axis=1) & np.all(np.isfinite(Q1), axis=1)
    if A.size == 0:
        raise DataError("the line map has no lines (above ekf.min_credibility)")
    n = stamps.size
    gate = chi2.ppf(cfg.gate_chi2, 2)
    poses = np.zeros((n, 3))
    covs = np.zeros((n, 3, 3))
    matched = np.zeros(n, np.int64)
    observed = np.zeros(n, np.int64)
    rejected = np.zeros(n, np.int64)
    nis = np.full(n, np.nan)
    dof = np.zeros(n, np.int64)
    lost = np.zeros(n, bool)
    order = np.argsort(lines.scan, kind="stable")
    bounds = np.searchsorted(lines.scan[order], np.arange(n + 1))
    x, P = np.array(x0, float), np.array(P0, float)
    monitor = _LostMonitor(cfg, int(stamps[0]))
    with progress("ekf", n) as tick:
        for k in range(n):
            if k > 0:  # 1. prediction
                x, P = _predict(x, P, deltas[k], delta_covs[k])
            sel = order[bounds[k]:bounds[k + 1]]          # 2. observation
            observed[k] = sel.size
            if sel.size:
                # 3. measurement prediction (sensor pose from the robot pose and the mounting)
                a_hat, r_hat, H, G = line_measurement(x, A, R_, mount)
                xs, ys, ths, _, _ = mount_pose(x, mount)
                ca, sa = np.cos(A), np.sin(A)
                Mc = G @ MC @ np.transpose(G, (0, 2, 1))  # the map line's covariance, sensed
                dist_ok = np.ones(A.size, bool)
                if has_ends.any():
                    mid = 0.5 * (Q0 + Q1)
                    dmin = np.minimum.reduce([np.hypot(Q0[:, 0] - xs, Q0[:, 1] - ys),
                                              np.hypot(Q1[:, 0] - xs, Q1[:, 1] - ys),
                                              np.hypot(mid[:, 0] - xs, mid[:, 1] - ys)])
                    dist_ok = ~has_ends | (dmin < cfg.max_range)
                # 4. matching, vectorised over (observation, map line) pairs
                z = np.stack([lines.alpha[sel], lines.r[sel]], axis=1)
                Rz = lines.cov[sel]
                v = np.stack([wrap_angle(z[:, None, 0] - a_hat[None, :]),
                              z[:, None, 1] - r_hat[None, :]], axis=-1)       # (J, I, 2)
                S = (H @ P @ np.transpose(H, (0, 2, 1)))[None] + Rz[:, None] + Mc[None]
                d2 = _mahalanobis2(v, S)
                ok = (d2 <= gate) & dist_ok[None, :]
                if has_ends.any():
                    # overlap along the line, in the map frame
                    cth, sth = math.cos(ths), math.sin(ths)
                    p0 = lines.p0[sel] @ np.array([[cth, sth], [-sth, cth]]) + [xs, ys]
                    p1 = lines.p1[sel] @ np.array([[cth, sth], [-sth, cth]]) + [xs, ys]
                    dirs = np.stack([-sa, ca], axis=1)
                    f0, f1 = (Q0 * dirs).sum(1), (Q1 * dirs).sum(1)
                    o0, o1 = p0 @ dirs.T, p1 @ dirs.T
                    gap = np.maximum(np.minimum(o0, o1) - np.maximum(f0, f1)[None],
                                     np.minimum(f0, f1)[None] - np.maximum(o0, o1))
                    ok &= (gap < cfg.overlap_margin) | ~has_ends[None, :]
                best, good = _nearest(np.where(ok, d2, np.inf))
                if cfg.association == "jcbb" and good.any():
                    best, good = _jcbb(np.where(ok, d2, np.inf), v, H, P, Rz, Mc, cfg.gate_chi2)
                rejected[k] = int((~good).sum())
                if good.any():                                              # 5. estimation
                    x, P, nis[k], dof[k], matched[k] = _update(
                        x, P, v, H, best, good, partial(_pair_noise, Rz, Mc))
            lost[k] = monitor.step(int(stamps[k]), int(observed[k]), int(rejected[k]), nis[k],
                                   int(dof[k]))
            poses[k], covs[k] = x, P
            tick(1, matched=int(matched[k]))
    return EkfResult(poses, covs, matched, observed, rejected, nis, dof, lost)


def _jcbb(d2: F64, v: F64, H: F64, P: F64, Rz: F64, Mc: F64, level: float
          ) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Joint compatibility branch and bound (Neira & Tardós 2001): the largest set of
    pairings (observation j, map line i) whose stacked innovation passes the joint χ² test,
    the smallest joint NIS among those. Returns (line of each observation, matched)."""
    J = d2.shape[0]
    cands = [list(np.nonzero(np.isfinite(d2[j]))[0][np.argsort(d2[j][np.isfinite(d2[j])])])
             for j in range(J)]
    best: dict[str, Any] = {"n": 0, "nis": np.inf, "pairs": []}

    def joint_nis(pairs: list[tuple[int, int]]) -> float:
        vv = np.concatenate([v[j, i] for j, i in pairs])
        HH = np.concatenate([H[i] for _, i in pairs])
        RR = np.zeros((vv.size, vv.size))
        for q, (j, i) in enumerate(pairs):
            RR[2 * q:2 * q + 2, 2 * q:2 * q + 2] = Rz[j] + Mc[i]
        S = HH @ P @ HH.T + RR
        return float(vv @ np.linalg.solve(S, vv))

    # several observations may pair with one map line (a wall seen in pieces): the joint
    # test, not exclusivity, keeps the pairings honest
    def visit(j: int, pairs: list[tuple[int, int]], nis: float) -> None:
        if j == J:
            n = len(pairs)
            if n > best["n"] or (n == best["n"] and nis < best["nis"]):
                best.update(n=n, nis=nis, pairs=list(pairs))
            return
        if len(pairs) + (J - j) < best["n"]:
            return  # even pairing every remaining observation cannot win
        for i in cands[j]:
            trial = pairs + [(j, int(i))]
            t = joint_nis(trial)
            if t <= chi2.ppf(level, 2 * len(trial)):
                visit(j + 1, trial, t)
        visit(j + 1, pairs, nis)  # observation j left unpaired

    visit(0, [], 0.0)
    line = np.zeros(J, np.int64)
    ok = np.zeros(J, bool)
    for j, i in best["pairs"]:
        line[j], ok[j] = i, True
    return line, ok


def lost_intervals(stamps: NDArray[np.int64], lost: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(first, last) stamps of each run of lost scans."""
    out = []
    edges = np.diff(np.concatenate([[0], lost.astype(np.int8), [0]]))
    for a, b in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]):
        out.append((int(stamps[a]), int(stamps[b - 1])))
    return out


def run_beacon_ekf(stamps: NDArray[np.int64], deltas: F64, delta_covs: F64, scan: NDArray,
                   rng_obs: F64, brg_obs: F64, beacons: F64, mount: tuple[float, float, float],
                   x0: F64, P0: F64, cfg: EkfConfig, sigma_range: float,
                   sigma_bearing: float, progress: Progress = no_progress) -> EkfResult:
    """The same filter with point landmarks: range–bearing observations of beacons.

    ẑ = (ρ, φ), ρ = |b − s|, φ = atan2(b_y − y_s, b_x − x_s) − θ_s for the sensor pose s;
    ∇h by the chain rule through the mounting's lever arm.
    """
    n = stamps.size
    gate = chi2.ppf(cfg.gate_chi2, 2)
    out = (np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros(n, np.int64), np.zeros(n, np.int64),
           np.zeros(n, np.int64), np.full(n, np.nan), np.zeros(n, np.int64), np.zeros(n, bool))
    poses, covs, matched, observed, rejected, nis, dof, lost = out
    order = np.argsort(scan, kind="stable")
    bounds = np.searchsorted(scan[order], np.arange(n + 1))
    R1 = np.diag([sigma_range ** 2, sigma_bearing ** 2])
    x, P = np.array(x0, float), np.array(P0, float)
    monitor = _LostMonitor(cfg, int(stamps[0]))
    landmarks = np.asarray(beacons, float)[:, :2]
    with progress("ekf", n) as tick:
        for k in range(n):
            if k > 0:
                x, P = _predict(x, P, deltas[k], delta_covs[k])
            sel = order[bounds[k]:bounds[k + 1]]
            observed[k] = sel.size
            if sel.size:
                rho, phi, H = beacon_measurement(x, landmarks, mount)
                v = np.stack([rng_obs[sel][:, None] - rho[None, :],
                              wrap_angle(brg_obs[sel][:, None] - phi[None, :])], axis=-1)
                S = (H @ P @ np.transpose(H, (0, 2, 1)))[None] + R1
                d2 = _mahalanobis2(v, S)
                best, good = _nearest(np.where(d2 <= gate, d2, np.inf))
                rejected[k] = int((~good).sum())
                if good.any():
                    x, P, nis[k], dof[k], matched[k] = _update(
                        x, P, v, H, best, good,
                        lambda j, i: np.kron(np.eye(j.size), R1).astype(np.float64))
            lost[k] = monitor.step(int(stamps[k]), int(observed[k]), int(rejected[k]), nis[k],
                                   int(dof[k]))
            poses[k], covs[k] = x, P
            tick(1, matched=int(matched[k]))
    return EkfResult(poses, covs, matched, observed, rejected, nis, dof, lost)
