"""Odometry calibration: Borenstein & Feng's UMBmark (1996) and a least-squares fit
against ground truth.

UMBmark conventions (checked against the simulator, see the README's figure): the robot
starts at (0, 0) heading +x; clockwise runs turn right at each corner; each run's error is
the absolute minus the odometric final position, in that start frame. α is the turn error
per corner (positive: the robot turns less than commanded, a too large wheelbase) and β the
heading change per leg of a curved "straight" leg (positive: curving left, D_R > D_L). To
first order the centroids are x_cw = −2L(α+β), y_cw = −2L(α+β), x_ccw = −2L(α−β),
y_ccw = 2L(α−β), which the four estimates below invert.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares, minimize

from .errors import DataError
from .geometry import wrap_angle
from .odometry import _from_wheels, integrate, propagate
from .robot import RobotProfile
from .schema import param

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class CalibrateConfig:
    """`loctool calibrate square-path` and `loctool calibrate odometry`."""

    square_side: float = param(4.0, "square-path side L when the input is logs", unit="m",
                               min=0.0, min_exclusive=True)
    window_m: float = param(1.0, "calibrate odometry: residual window length (travel, with "
                            "turns counted as wheel travel)", unit="m", min=0.1)
    max_diff_s: float = param(0.05, "largest stamp difference for associating ground truth",
                              unit="s", min=0.0, min_exclusive=True)
    umbmark_refine: bool = param(True, "square-path: solve the square's geometry exactly, "
                                 "starting from Borenstein's first-order formulas (false: the "
                                 "mean of the x- and y-based formula values)")


# -----------------------------------------------------------------------------------------
# UMBmark

@dataclass(frozen=True)
class Umbmark:
    """Results of the bidirectional square-path experiment."""

    centroid_cw: F64
    centroid_ccw: F64
    r_cg_cw: float
    r_cg_ccw: float
    e_max_syst: float
    alpha_x: float
    beta_x: float
    alpha_y: float
    beta_y: float
    E_d_x: float
    E_d_y: float
    E_b_x: float
    E_b_y: float
    E_d: float
    E_b: float
    wheel_diameter_left: float
    wheel_diameter_right: float
    wheelbase: float
    e_max_syst_predicted_after: float
    E_d_formula: float = 1.0
    E_b_formula: float = 1.0
    refined: bool = False
    warnings: tuple[str, ...] = field(default=())


def _e_d(beta: float, L: float, b: float) -> float:
    if abs(beta) < 1e-15:
        return 1.0
    R = (L / 2) / math.sin(beta / 2)                  # radius of the curved leg
    return (R + b / 2) / (R - b / 2)


def _e_b(alpha: float) -> float:
    return (math.pi / 2) / (math.pi / 2 - alpha)


def square_return(alpha: float, beta: float, L: float, direction: int) -> F64:
    """Exact return position of the square path: legs are arcs of length L turning by β,
    corners turn direction·(π/2 − α) (direction +1 ccw, −1 cw)."""
    x = y = th = 0.0
    chord = L * (np.sinc(beta / (2 * np.pi)) if beta else 1.0)  # 2R sin(β/2) with R = L/β
    for _ in range(4):
        x += chord * math.cos(th + beta / 2)
        y += chord * math.sin(th + beta / 2)
        th += beta + direction * (math.pi / 2 - alpha)
    return np.array([x, y])


def umbmark(L: float, wheelbase: float, wheel_diameter: float, cw: F64, ccw: F64,
            refine: bool = True) -> Umbmark:
    """Borenstein's UMBmark from the return errors of cw and ccw runs ((n, 2) each, m).

    With ``refine`` the first-order estimates seed an exact solve of the square's geometry
    (:func:`square_return`), whose E_d uses the arc radius R = L/β; the formula values are
    reported either way.
    """
    cw = np.asarray(cw, float).reshape(-1, 2)
    ccw = np.asarray(ccw, float).reshape(-1, 2)
    if len(cw) == 0 or len(ccw) == 0:
        raise DataError("UMBmark needs runs in both directions: the unidirectional experiment "
                        "cannot separate the wheel-diameter and wheelbase errors")
    xc, yc = cw.mean(axis=0)
    xa, ya = ccw.mean(axis=0)
    r_cw, r_ccw = float(np.hypot(xc, yc)), float(np.hypot(xa, ya))
    ax, bx = (xc + xa) / (-4 * L), (xc - xa) / (-4 * L)
    ay, by = (yc - ya) / (-4 * L), (yc + ya) / (-4 * L)
    b = wheelbase
    Edx, Edy = _e_d(bx, L, b), _e_d(by, L, b)
    Ebx, Eby = _e_b(ax), _e_b(ay)
    Ed_f, Eb_f = 0.5 * (Edx + Edy), 0.5 * (Ebx + Eby)
    Ed, Eb = Ed_f, Eb_f
    D = wheel_diameter
    alpha, beta = 0.5 * (ax + ay), 0.5 * (bx + by)
    if refine:
        target = np.array([xc, yc, xa, ya])

        def res(p: F64) -> F64:
            return np.concatenate([square_return(p[0], p[1], L, -1),
                                   square_return(p[0], p[1], L, 1)]) - target

        sol = least_squares(res, [alpha, beta], xtol=1e-14, ftol=1e-14)
        alpha, beta = float(sol.x[0]), float(sol.x[1])
        Eb = _e_b(alpha)
        Ed = 1.0 if abs(beta) < 1e-15 else ((L / beta + b / 2) / (L / beta - b / 2))
    if refine:
        model_cw, model_ccw = square_return(alpha, beta, L, -1), square_return(alpha, beta, L, 1)
    else:
        model_cw = np.array([-2 * L * (alpha + beta), -2 * L * (alpha + beta)])
        model_ccw = np.array([-2 * L * (alpha - beta), 2 * L * (alpha - beta)])
    after = max(float(np.hypot(*(np.array([xc, yc]) - model_cw))),
                float(np.hypot(*(np.array([xa, ya]) - model_ccw))))
    return Umbmark(
        np.array([xc, yc]), np.array([xa, ya]), r_cw, r_ccw, max(r_cw, r_ccw),
        float(ax), float(bx), float(ay), float(by), Edx, Edy, Ebx, Eby, Ed, Eb,
        2 * D / (Ed + 1), 2 * D / (1 / Ed + 1), b * Eb, after, Ed_f, Eb_f, refine)


def unidirectional(errors: F64) -> dict:
    """What one direction allows: the centroid and its distance, nothing separated."""
    e = np.asarray(errors, float).reshape(-1, 2)
    c = e.mean(axis=0)
    return {"centroid": c, "r_cg": float(np.hypot(*c))}


def square_path_error(gt_xy: F64, gt_yaw0: float, odom_final_xy: F64) -> F64:
    """Absolute minus odometric final position, in the start frame (Borenstein's ε)."""
    d = gt_xy[-1] - gt_xy[0]
    c, s = math.cos(gt_yaw0), math.sin(gt_yaw0)
    final = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    return final - np.asarray(odom_final_xy, float)


# -----------------------------------------------------------------------------------------
# least squares against ground truth

@dataclass(frozen=True)
class CalibrationRun:
    """One run: wheel angles and the ground-truth pose (x, y, yaw) at each encoder stamp."""

    stamps: NDArray[np.int64]
    wheel_angles: F64     # (N, 2) left, right (rad)
    truth: F64            # (N, 3)


@dataclass(frozen=True)
class OdometryCalibration:
    """Estimated parameters with their standard deviations."""

    wheel_diameter_left: float
    wheel_diameter_right: float
    wheelbase: float
    k_r: float
    k_l: float
    std: dict[str, float]
    windows: int
    residual_rms: F64


def _windows(run: CalibrationRun, b: float, window_m: float) -> NDArray[np.int64]:
    d = np.diff(run.truth[:, :2], axis=0)
    travel = np.hypot(d[:, 0], d[:, 1]) + np.abs(wrap_angle(np.diff(run.truth[:, 2]))) * b / 2
    cum = np.concatenate([[0.0], np.cumsum(travel)])
    marks = np.searchsorted(cum, np.arange(0.0, cum[-1], window_m))
    return np.unique(np.concatenate([marks, [len(cum) - 1]]))


def _relative(poses: F64, idx: NDArray[np.int64]) -> F64:
    a, b = poses[idx[:-1]], poses[idx[1:]]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[:, 2] - a[:, 2])], axis=1)


def calibrate_odometry(runs: list[CalibrationRun], nominal: RobotProfile, window_m: float
                       ) -> OdometryCalibration:
    """Least squares (scipy) for D_L, D_R, b on windowed relative poses, then k_r, k_l by
    maximum likelihood of the window residuals under the chapter's error model."""
    if not runs:
        raise DataError("calibrate odometry needs at least one run with wheel encoders and "
                        "ground truth")
    wins = [_windows(r, nominal.wheelbase, window_m) for r in runs]
    gt_rel = [_relative(r.truth, w) for r, w in zip(runs, wins)]
    n_win = sum(len(w) - 1 for w in wins)
    if n_win < 6:
        raise DataError(f"only {n_win} windows of {window_m} m: drive further or shorten "
                        "calibrate.window_m")

    def chain(p: F64, r: CalibrationRun, k_r: float = 0.0, k_l: float = 0.0):
        d = np.diff(r.wheel_angles, axis=0)
        prof = RobotProfile(wheel_diameter_left=p[0], wheel_diameter_right=p[1],
                            wheelbase=p[2], k_r=k_r, k_l=k_l)
        inc = _from_wheels(r.stamps, d[:, 1] * p[1] / 2, d[:, 0] * p[0] / 2, prof, "cal")
        return inc, integrate(inc, start=r.truth[0]).poses

    def residuals(p: F64, whiten: list[F64] | None = None) -> F64:
        out = []
        for i, (r, w, g) in enumerate(zip(runs, wins, gt_rel)):
            _, poses = chain(p, r)
            e = _relative(poses, w) - g
            e[:, 2] = wrap_angle(e[:, 2])
            if whiten is not None:
                e = np.einsum("nij,nj->ni", whiten[i], e)
            else:
                e[:, 2] *= 1.0  # metres and radians: same order over ~2 m windows
            out.append(e.reshape(-1))
        return np.concatenate(out)

    p0 = np.array([nominal.wheel_diameter_left, nominal.wheel_diameter_right, nominal.wheelbase])
    fit = least_squares(residuals, p0, x_scale=p0, method="lm")
    p = fit.x

    # window covariances per unit k_r and per unit k_l (linear in k: P = k_r A + k_l B)
    A, B, E = [], [], []
    for r, w, g in zip(runs, wins, gt_rel):
        for k_r, k_l, sink in ((1.0, 0.0, A), (0.0, 1.0, B)):
            inc, poses = chain(p, r, k_r, k_l)
            th = poses[:-1, 2] + inc.u[:, 1] / 2
            for i0, i1 in zip(w[:-1], w[1:]):
                # covariance of the window's relative pose, in the window's start frame
                ds = inc.u[i0:i1, 0]
                m = th[i0:i1] - poses[i0, 2]
                P = propagate(ds, np.cos(m), np.sin(m), inc.cov[i0:i1], np.zeros((3, 3)))[-1]
                sink.append(P)
        _, poses = chain(p, r)
        e = _relative(poses, w) - g
        e[:, 2] = wrap_angle(e[:, 2])
        E.append(e)
    A_, B_, E_ = np.array(A), np.array(B), np.concatenate(E)
    jitter = np.eye(3) * 1e-12

    def nll(logk: F64) -> float:
        kr, kl = np.exp(logk)
        P = kr * A_ + kl * B_ + jitter
        sign, logdet = np.linalg.slogdet(P)
        quad = np.einsum("ni,ni->n", E_, np.linalg.solve(P, E_[..., None])[..., 0])
        return float(0.5 * np.sum(logdet + quad))

    start = np.log([max(nominal.k_r, 1e-9), max(nominal.k_l, 1e-9)])
    ml = minimize(nll, start, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6})
    k_r, k_l = np.exp(ml.x)
    # standard deviations: k from the numerical Hessian of the NLL in log k
    h = 1e-3
    H = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            ei, ej = np.eye(2)[i] * h, np.eye(2)[j] * h
            H[i, j] = (nll(ml.x + ei + ej) - nll(ml.x + ei - ej) - nll(ml.x - ei + ej)
                       + nll(ml.x - ei - ej)) / (4 * h * h)
    cov_logk = np.linalg.inv(H) if np.linalg.det(H) > 0 else np.full((2, 2), np.nan)
    # geometry: whitened Gauss-Newton covariance at the solution with the fitted k
    Pw = k_r * A_ + k_l * B_ + jitter
    L = np.linalg.cholesky(np.linalg.inv(Pw))
    W = np.transpose(L, (0, 2, 1))
    splits = np.cumsum([len(w) - 1 for w in wins])[:-1]
    wl = np.split(W, splits)
    fit_w = least_squares(lambda q: residuals(q, wl), p, x_scale=p0, method="lm")
    J = fit_w.jac
    cov_p = np.linalg.inv(J.T @ J)
    p = fit_w.x
    std = {"wheel_diameter_left": float(np.sqrt(cov_p[0, 0])),
           "wheel_diameter_right": float(np.sqrt(cov_p[1, 1])),
           "wheelbase": float(np.sqrt(cov_p[2, 2])),
           "k_r": float(k_r * np.sqrt(cov_logk[0, 0])), "k_l": float(k_l * np.sqrt(cov_logk[1, 1]))}
    rms = np.sqrt(np.mean(E_ ** 2, axis=0))
    return OdometryCalibration(float(p[0]), float(p[1]), float(p[2]), float(k_r), float(k_l),
                               std, n_win, rms)
