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
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares, minimize

from .errors import DataError
from .geometry import quat_to_yaw, sensor_poses, unmount, wrap_angle
from .gridmap import OccupancyGrid, select_beams
from .localization import MapInput
from .mcl import MclConfig, SensorModel
from .odometry import (
    Increments,
    _from_wheels,
    integrate,
    motion_increments,
    motion_source,
    propagate_segments,
    reported_wheels,
    wheel_increments,
)
from .progress import Progress, no_progress
from .results import Figure, StageResult
from .robot import RobotProfile
from .schema import param
from .sensors import planar_mount, truth_at
from .simulate import raycast
from .streams import Dataset, interpolate_poses
from .worlds import World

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
    source: str = param("auto", "calibrate odometry --reference: the motion fitted (wheels, "
                        "pose or twist; auto: the one every stage takes)",
                        choices=("auto", "wheels", "pose", "twist"))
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
        alpha, beta = _exact_square(alpha, beta, L, np.array([xc, yc, xa, ya]))
        Eb = _e_b(alpha)
        Ed = 1.0 if abs(beta) < 1e-15 else ((L / beta + b / 2) / (L / beta - b / 2))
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


def _exact_square(alpha: float, beta: float, L: float, target: F64) -> tuple[float, float]:
    """α, β whose exact square geometry returns the centroids ``target`` (x_cw, y_cw,
    x_ccw, y_ccw), solved from the first-order estimates."""

    def res(p: F64) -> F64:
        return np.concatenate([square_return(p[0], p[1], L, -1),
                               square_return(p[0], p[1], L, 1)]) - target

    sol = least_squares(res, [alpha, beta], xtol=1e-14, ftol=1e-14)
    return float(sol.x[0]), float(sol.x[1])


def unidirectional(errors: F64) -> dict[str, Any]:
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
    """One run: wheel angles and the ground-truth pose (x, y, yaw) at each encoder stamp.

    With ``laser`` (the reference's poses of the laser, (N, 3)) the laser's mounting is
    fitted too: the truth is then the base that the mounting (x, y; yaw ``laser_yaw``)
    puts under those laser poses, the reference the scans themselves fix."""

    stamps: NDArray[np.int64]
    wheel_angles: F64     # (N, 2) left, right (rad)
    truth: F64            # (N, 3)
    laser: F64 | None = None
    laser_yaw: float = 0.0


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
    laser_xy: tuple[float, float] | None = None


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


@dataclass(frozen=True)
class _Windows:
    """The runs cut into windows of travel: each run's window bounds and the ground truth's
    relative pose over each window."""

    runs: list[CalibrationRun]
    bounds: list[NDArray[np.int64]]
    truth: list[F64]

    @property
    def count(self) -> int:
        """How many windows the runs hold."""
        return sum(len(w) - 1 for w in self.bounds)


def fit_odometry(runs: list[CalibrationRun], nominal: RobotProfile, window_m: float
                 ) -> OdometryCalibration:
    """Least squares (scipy) for D_L, D_R, b on windowed relative poses, then k_r, k_l by
    maximum likelihood of the window residuals under the chapter's error model. Runs with
    the reference's laser poses fit the laser's mounting (x, y) as well: the point the
    robot turns about is where the odometry's model puts base_link."""
    if not runs:
        raise DataError("calibrate odometry needs at least one run with wheel encoders and "
                        "ground truth")
    bounds = [_windows(r, nominal.wheelbase, window_m) for r in runs]
    win = _Windows(runs, bounds, [_relative(r.truth, w) for r, w in zip(runs, bounds)])
    if win.count < 6:
        raise DataError(f"only {win.count} windows of {window_m} m: drive further or shorten "
                        "calibrate.window_m")
    mount = all(r.laser is not None for r in runs)
    p0 = np.array([nominal.wheel_diameter_left, nominal.wheel_diameter_right, nominal.wheelbase])
    scale = p0
    if mount:
        p0 = np.concatenate([p0, [nominal.laser.x, nominal.laser.y]])
        scale = np.concatenate([scale, [0.1, 0.1]])
    # a reference trajectory (SLAM's) has its own failures: a robust loss for it
    robust: dict[str, Any] = {"method": "lm"}
    if mount:
        robust = {"method": "trf", "loss": "cauchy", "f_scale": REFERENCE_SCALE}
    p = least_squares(lambda q: _residuals(q, win), p0, x_scale=scale, **robust).x
    A, B, E = _window_covariances(p, win)
    keep = _inliers(E) if mount else np.ones(len(E), bool)
    k_r, k_l, cov_logk = _noise_fit(A[keep], B[keep], E[keep], nominal)
    # geometry: whitened Gauss-Newton covariance at the solution with the fitted k
    L = np.linalg.cholesky(np.linalg.inv(k_r * A + k_l * B + _JITTER))
    W = np.transpose(L, (0, 2, 1))
    wl = np.split(W, np.cumsum([len(w) - 1 for w in win.bounds])[:-1])
    if mount:
        robust["f_scale"] = 3.0                  # whitened residuals: 3 sigma
    fit_w = least_squares(lambda q: _residuals(q, win, wl), p, x_scale=scale, **robust)
    J = fit_w.jac
    cov_p = np.linalg.inv(J.T @ J)
    p = fit_w.x
    std = {"wheel_diameter_left": float(np.sqrt(cov_p[0, 0])),
           "wheel_diameter_right": float(np.sqrt(cov_p[1, 1])),
           "wheelbase": float(np.sqrt(cov_p[2, 2])),
           "k_r": float(k_r * np.sqrt(cov_logk[0, 0])), "k_l": float(k_l * np.sqrt(cov_logk[1, 1]))}
    laser_xy = None
    if mount:
        laser_xy = (float(p[3]), float(p[4]))
        std.update(laser_x=float(np.sqrt(cov_p[3, 3])), laser_y=float(np.sqrt(cov_p[4, 4])))
    rms = np.sqrt(np.mean(E ** 2, axis=0))
    return OdometryCalibration(float(p[0]), float(p[1]), float(p[2]), float(k_r), float(k_l),
                               std, win.count, rms, laser_xy)


#: a reference trajectory's window residuals beyond this (m, rad) count less and less
#: (Cauchy): SLAM's own failures are not the odometry's error
REFERENCE_SCALE = 0.05

#: added to each window covariance: the windows of a start known exactly are singular
_JITTER = np.eye(3) * 1e-12


def _chain(p: F64, r: CalibrationRun, k_r: float = 0.0, k_l: float = 0.0
           ) -> tuple[Increments, F64]:
    """The run's increments and dead-reckoned poses (from its true start) for the geometry
    ``p`` = (D_L, D_R, b) and the error constants k_r, k_l."""
    d = np.diff(r.wheel_angles, axis=0)
    prof = RobotProfile(wheel_diameter_left=p[0], wheel_diameter_right=p[1],
                        wheelbase=p[2], k_r=k_r, k_l=k_l)
    inc = _from_wheels(r.stamps, d[:, 1] * p[1] / 2, d[:, 0] * p[0] / 2, prof, "cal")
    return inc, integrate(inc, start=r.truth[0]).poses


def _window_errors(p: F64, r: CalibrationRun, w: NDArray[np.int64], g: F64) -> F64:
    """Odometry minus truth over each window of a run (x, y, θ wrapped)."""
    _, poses = _chain(p, r)
    e = _relative(poses, w) - g
    e[:, 2] = wrap_angle(e[:, 2])
    return e


def _truths(p: F64, win: _Windows) -> list[F64]:
    """Each run's truth over its windows: as given, or (``p`` with a mounting, runs with
    laser poses) the base that mounting puts under the reference's laser poses."""
    if len(p) == 3:
        return win.truth
    return [_relative(unmount(r.laser, (p[3], p[4], r.laser_yaw)), w)
            if r.laser is not None else g for r, w, g in zip(win.runs, win.bounds, win.truth)]


def _residuals(p: F64, win: _Windows, whiten: list[F64] | None = None) -> F64:
    """Every window's error, stacked; whitened by ``whiten`` (each window's Pᵀᐟ²) when
    given (metres and radians are of the same order over ~2 m windows otherwise)."""
    out = []
    for i, (r, w, g) in enumerate(zip(win.runs, win.bounds, _truths(p, win))):
        e = _window_errors(p[:3], r, w, g)
        if whiten is not None:
            e = np.einsum("nij,nj->ni", whiten[i], e)
        out.append(e.reshape(-1))
    return np.concatenate(out)


def _window_covariances(p: F64, win: _Windows) -> tuple[F64, F64, F64]:
    """Each window's covariance per unit k_r (A) and per unit k_l (B) — the covariance is
    linear in k: P = k_r A + k_l B — and each window's error E, at the geometry ``p``."""
    A: list[F64] = []
    B: list[F64] = []
    E: list[F64] = []
    for r, w, g in zip(win.runs, win.bounds, _truths(p, win)):
        for k_r, k_l, sink in ((1.0, 0.0, A), (0.0, 1.0, B)):
            inc, poses = _chain(p[:3], r, k_r, k_l)
            th = poses[:-1, 2] + inc.u[:, 1] / 2
            # each window's relative pose covariance, in the window's start frame
            m = th[w[0]:w[-1]] - np.repeat(poses[w[:-1], 2], np.diff(w))
            steps = slice(w[0], w[-1])
            sink.append(propagate_segments(inc.u[steps, 0], np.cos(m), np.sin(m),
                                           inc.cov[steps], w[:-1] - w[0], w[1:] - w[0]))
        E.append(_window_errors(p[:3], r, w, g))
    return np.concatenate(A), np.concatenate(B), np.concatenate(E)


def _inliers(E: F64) -> NDArray[np.bool_]:
    """Windows whose error lies within 3 robust standard deviations (1.4826 MAD) in every
    component: a reference's failures left out of the noise fit."""
    dev = np.abs(E - np.median(E, axis=0))
    sig = np.maximum(1.4826 * np.median(dev, axis=0), 1e-9)
    return np.all(dev <= 3 * sig, axis=1)


def _nll(logk: F64, A: F64, B: F64, E: F64) -> float:
    """The negative log-likelihood of the window errors E for k = exp(logk)."""
    kr, kl = np.exp(logk)
    P = kr * A + kl * B + _JITTER
    sign, logdet = np.linalg.slogdet(P)
    quad = np.einsum("ni,ni->n", E, np.linalg.solve(P, E[..., None])[..., 0])
    return float(0.5 * np.sum(logdet + quad))


def _noise_fit(A: F64, B: F64, E: F64, nominal: RobotProfile) -> tuple[float, float, F64]:
    """k_r, k_l by maximum likelihood (Nelder–Mead in log k from the nominal ones) and the
    covariance of log k from the NLL's numerical Hessian."""
    start = np.log([max(nominal.k_r, 1e-9), max(nominal.k_l, 1e-9)])
    ml = minimize(_nll, start, args=(A, B, E), method="Nelder-Mead",
                  options={"xatol": 1e-4, "fatol": 1e-6})
    k_r, k_l = np.exp(ml.x)
    h = 1e-3
    H = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            ei, ej = np.eye(2)[i] * h, np.eye(2)[j] * h
            H[i, j] = (_nll(ml.x + ei + ej, A, B, E) - _nll(ml.x + ei - ej, A, B, E)
                       - _nll(ml.x - ei + ej, A, B, E) + _nll(ml.x - ei - ej, A, B, E)
                       ) / (4 * h * h)
    cov_logk = np.linalg.inv(H) if np.linalg.det(H) > 0 else np.full((2, 2), np.nan)
    return float(k_r), float(k_l), np.asarray(cov_logk, np.float64)


# -----------------------------------------------------------------------------------------
# the `loctool calibrate square-path` and `loctool calibrate odometry` stages

@dataclass(frozen=True)
class SquareRuns:
    """A square-path experiment: the side L, wheelbase b and wheel diameter D (m) it is
    judged with, the return errors (n, 2), absolute − odometric in m, of its clockwise and
    counter-clockwise runs, and notes on where they came from."""

    square_side: float
    wheelbase: float
    wheel_diameter: float
    cw: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    ccw: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class CalibrationLog:
    """A log to calibrate from: its ``name`` (in messages), its streams, and the direction
    (cw, ccw) of a square-path run when the run's truth records one."""

    name: str
    ds: Dataset
    direction: str | None = None


def nominal_square(cfg: CalibrateConfig, robot: RobotProfile) -> SquareRuns:
    """The experiment's geometry as configured (the profile's wheelbase and mean wheel
    diameter), no runs yet: what a measurement file's missing keys default to."""
    return SquareRuns(cfg.square_side, robot.wheelbase,
                      0.5 * (robot.wheel_diameter_left + robot.wheel_diameter_right))


def return_error(log: CalibrationLog, robot: RobotProfile) -> tuple[str, F64]:
    """A square-path log's direction and return error (absolute − odometric, in the start
    frame): the odometry's final position (else the wheels dead-reckoned) against the
    ground truth's."""
    ds = log.ds
    gt = ds.require("ground_truth", " (UMBmark from logs needs the absolute position)")
    odo = ds.get("odometry")
    if odo is not None:
        final = np.array(odo["position"][-1, :2])
    else:
        w = ds.require("wheels")
        final = integrate(wheel_increments(np.array(w.stamps), np.array(w["position"]),
                                           robot)).poses[-1, :2]
    yaw0 = float(quat_to_yaw(np.array(gt["orientation"][0])))
    e = square_path_error(np.array(gt["position"])[:, :2], yaw0, final)
    direction = log.direction
    if direction not in ("cw", "ccw"):       # no truth says: the way the odometry turned
        yaw = quat_to_yaw(np.array(ds.require("odometry")["orientation"]))
        direction = "ccw" if np.sum(wrap_angle(np.diff(yaw))) > 0 else "cw"
    return direction, e


def square_runs_from_logs(logs: Iterable[CalibrationLog], nominal: SquareRuns,
                          robot: RobotProfile, total: int | None = None,
                          progress: Progress = no_progress) -> SquareRuns:
    """The experiment's return errors computed from its logs' ground truth, with a note per
    log (its direction and error); ``progress`` ticks per log."""
    cw: list[F64] = []
    ccw: list[F64] = []
    notes = []
    with progress("logs", total) as tick:
        for log in logs:
            d, e = return_error(log, robot)
            (cw if d == "cw" else ccw).append(e)
            notes.append(f"{log.name}: {d} run, return error ({e[0]:.4f}, {e[1]:.4f}) m")
            tick(1, cw=len(cw), ccw=len(ccw))
    return replace(nominal, cw=np.array(cw).reshape(-1, 2), ccw=np.array(ccw).reshape(-1, 2),
                   notes=tuple(notes))


def calibrate_square_path(runs: SquareRuns, cfg: CalibrateConfig) -> StageResult:
    """`loctool calibrate square-path`: Borenstein's UMBmark from both directions' return
    errors (calibration.yaml, E_d, E_b, the predicted error after); one direction only is
    reported without calibrating (a warning says why)."""
    cw, ccw = runs.cw.reshape(-1, 2), runs.ccw.reshape(-1, 2)
    if len(cw) == 0 or len(ccw) == 0:
        res = _unidirectional(cw, ccw)
        res.notes[:0] = runs.notes
        return res
    u = umbmark(runs.square_side, runs.wheelbase, runs.wheel_diameter, cw, ccw,
                refine=cfg.umbmark_refine)
    frag = {"robot": {"wheel_diameter_left": u.wheel_diameter_left,
                      "wheel_diameter_right": u.wheel_diameter_right,
                      "wheelbase": u.wheelbase}}
    metrics = {
        "E_d": u.E_d, "E_b": u.E_b, "E_d_x": u.E_d_x, "E_d_y": u.E_d_y, "E_b_x": u.E_b_x,
        "E_b_y": u.E_b_y, "E_d_formula": u.E_d_formula, "E_b_formula": u.E_b_formula,
        "refined": u.refined, "alpha_x_rad": u.alpha_x, "beta_x_rad": u.beta_x,
        "alpha_y_rad": u.alpha_y, "beta_y_rad": u.beta_y, "centroid_cw_m": u.centroid_cw,
        "centroid_ccw_m": u.centroid_ccw, "r_cg_cw_m": u.r_cg_cw, "r_cg_ccw_m": u.r_cg_ccw,
        "e_max_syst_m": u.e_max_syst,
        "e_max_syst_predicted_after_m": u.e_max_syst_predicted_after,
        "runs_cw": len(cw), "runs_ccw": len(ccw), "square_side_m": runs.square_side,
        "calibrated": True, "wheel_diameter_left_m": u.wheel_diameter_left,
        "wheel_diameter_right_m": u.wheel_diameter_right, "wheelbase_m": u.wheelbase}
    figure = Figure("square_path", {
        "cw": cw, "ccw": ccw, "c_cw": u.centroid_cw, "c_ccw": u.centroid_ccw,
        "title": f"UMBmark: E_d = {u.E_d:.5f}, E_b = {u.E_b:.5f}\n"
                 f"E_max,syst = {1000 * u.e_max_syst:.1f} mm"})
    summary = (f"E_d = {u.E_d:.5f}, E_b = {u.E_b:.5f}; E_max,syst {1000 * u.e_max_syst:.1f} mm"
               f" → {1000 * u.e_max_syst_predicted_after:.1f} mm predicted")
    return StageResult(metrics, summary, documents={"calibration.yaml": (
        "loctool calibrate square-path: apply with --config calibration.yaml", frag)},
        figures={"square_path.png": figure}, notes=list(runs.notes))


def _unidirectional(cw: F64, ccw: F64) -> StageResult:
    """One direction's runs: the return error's centroid, no calibration."""
    one = cw if len(cw) else ccw
    if len(one) == 0:
        raise DataError("no square-path runs in the input")
    u = unidirectional(one)
    figure = Figure("square_path", {
        "cw": cw, "ccw": ccw, "c_cw": u["centroid"] if len(cw) else None,
        "c_ccw": u["centroid"] if len(ccw) else None, "title": "UMBmark (unidirectional)"})
    metrics = {"direction": "cw" if len(cw) else "ccw", "runs": len(one),
               "centroid_m": u["centroid"], "r_cg_m": u["r_cg"], "calibrated": False}
    return StageResult(
        metrics, f"unidirectional: return error centroid {np.round(u['centroid'], 4)} m, "
        "no calibration (see the warning)", figures={"square_path.png": figure},
        warnings=["unidirectional experiment: a wheel-diameter error and a wheelbase error "
                  "can cancel in one direction (both shift the return position along the "
                  "same line), so the two cannot be told apart; drive both directions to "
                  "calibrate. Reporting the return error only."])


def calibration_run(log: CalibrationLog, max_diff_s: float) -> CalibrationRun:
    """A log's wheel angles and the ground truth (x, y, yaw) at each encoder stamp (the
    encoder stamps the truth covers)."""
    ds = log.ds
    w = ds.require("wheels", " (calibrate odometry needs wheel encoders)")
    gt = ds.require("ground_truth", " (calibrate odometry needs ground truth)")
    a = interpolate_poses(np.array(gt.stamps), np.array(gt["position"]),
                          np.array(gt["orientation"]), np.array(w.stamps),
                          int(max_diff_s * 1e9 * 20))
    ok = a.valid
    if ok.sum() < 10:
        raise DataError(f"{log.name}: wheel encoders and ground truth do not overlap in time")
    truth = np.column_stack([a.position[ok, :2], quat_to_yaw(a.orientation[ok])])
    return CalibrationRun(np.array(w.stamps)[ok], np.array(w["position"])[ok], truth)


@dataclass(frozen=True)
class Reference:
    """A reference trajectory for a log without ground truth (e.g. build-map's
    trajectory.tum): stamps (N,), positions (N, 3), quaternions x, y, z, w (N, 4) of
    base_link, as the log's laser mounting (or the profile's) defined it."""

    stamps: NDArray[np.int64]
    position: F64
    orientation: F64


def reference_run(log: CalibrationLog, ref: Reference, robot: RobotProfile, source: str,
                  max_diff_s: float) -> tuple[CalibrationRun, RobotProfile, bool]:
    """A log's motion against a reference trajectory: the wheel angles (wheel encoders, or
    for odometry poses or twists the wheel travels behind them, in the geometry the robot
    computed them with) and the reference's base and laser poses at their stamps. Returns
    the run, the nominal profile the fit starts from (for reported odometry: its own
    wheel diameter and wheelbase, so that the start reproduces the log's odometry) and
    whether the odometry was reported (poses or twists) rather than wheel encoders."""
    ds = log.ds
    scans = ds.get("scan")
    lm = robot.laser
    mount = planar_mount(ds, robot, scans) if scans is not None else (lm.x, lm.y, lm.yaw)
    chosen = motion_source(ds, source)
    raw = replace(robot, odometry_wheel_diameter=None, odometry_wheelbase=None)
    inc = motion_increments(ds, raw, chosen)
    nominal = robot
    if chosen == "wheels":
        angles = np.asarray(ds.require("wheels")["position"], float)
    else:
        d0 = robot.odometry_wheel_diameter or 0.5 * (robot.wheel_diameter_left
                                                     + robot.wheel_diameter_right)
        nominal = replace(robot, wheel_diameter_left=d0, wheel_diameter_right=d0,
                          wheelbase=robot.odometry_wheelbase or robot.wheelbase)
        ds_r, ds_l = reported_wheels(inc.u[:, 0], inc.u[:, 1], raw)
        angles = np.column_stack([np.concatenate([[0.0], np.cumsum(ds_l)]),
                                  np.concatenate([[0.0], np.cumsum(ds_r)])]) / (d0 / 2)
    a = interpolate_poses(ref.stamps, ref.position, ref.orientation, inc.stamps,
                          int(max_diff_s * 1e9 * 20))
    ok = a.valid
    if ok.sum() < 10:
        raise DataError(f"{log.name}: its odometry and the reference trajectory do not "
                        "overlap in time (is the reference of this log?)")
    truth = np.column_stack([a.position[ok, :2], quat_to_yaw(a.orientation[ok])])
    nominal = replace(nominal, laser=replace(nominal.laser, x=mount[0], y=mount[1]))
    return CalibrationRun(inc.stamps[ok], angles[ok], truth, sensor_poses(truth, *mount),
                          mount[2]), nominal, chosen != "wheels"


def calibrate_odometry(logs: Iterable[CalibrationLog], cfg: CalibrateConfig,
                       robot: RobotProfile, total: int | None = None,
                       progress: Progress = no_progress,
                       references: list[Reference] | None = None) -> StageResult:
    """`loctool calibrate odometry`: least-squares wheel diameters and wheelbase, and k_r,
    k_l by maximum likelihood, from logs with wheel encoders and ground truth, or (with
    ``references``, one per log, of base_link as the log's laser mounting defines it) from
    any odometry against a reference trajectory, the laser's mounting fitted too
    (calibration.yaml); ``progress`` ticks per log read."""
    runs = []
    nominal, reported = robot, False
    with progress("logs", total) as tick:
        for i, log in enumerate(logs):
            if references is None:
                runs.append(calibration_run(log, cfg.max_diff_s))
            else:
                run, nominal, reported = reference_run(log, references[i], robot, cfg.source,
                                                       cfg.max_diff_s)
                runs.append(run)
            tick(1)
    c = fit_odometry(runs, nominal, cfg.window_m)
    prof: dict[str, Any] = {"wheel_diameter_left": c.wheel_diameter_left,
                            "wheel_diameter_right": c.wheel_diameter_right,
                            "wheelbase": c.wheelbase, "k_r": c.k_r, "k_l": c.k_l}
    metrics = {"wheel_diameter_left_m": c.wheel_diameter_left,
               "wheel_diameter_right_m": c.wheel_diameter_right, "wheelbase_m": c.wheelbase,
               "k_r_m": c.k_r, "k_l_m": c.k_l, "std": {f"{k}_m": v for k, v in c.std.items()},
               "windows": c.windows, "residual_rms": c.residual_rms, "logs": len(runs)}
    summary = (f"D_L {c.wheel_diameter_left:.6f} m, D_R {c.wheel_diameter_right:.6f} m, "
               f"b {c.wheelbase:.6f} m, k_r {c.k_r:.3g} m, k_l {c.k_l:.3g} m")
    if reported:        # odometry poses or twists: the geometry they were computed with
        prof.update(odometry_wheel_diameter=nominal.wheel_diameter_left,
                    odometry_wheelbase=nominal.wheelbase)
        metrics.update(odometry_wheel_diameter_m=nominal.wheel_diameter_left,
                       odometry_wheelbase_m=nominal.wheelbase)
    if c.laser_xy is not None:
        prof["laser"] = {"x": c.laser_xy[0], "y": c.laser_xy[1]}
        metrics.update(laser_x_m=c.laser_xy[0], laser_y_m=c.laser_xy[1])
        summary += f", laser at ({c.laser_xy[0]:.3f}, {c.laser_xy[1]:.3f}) m"
    return StageResult(metrics, summary, documents={"calibration.yaml": (
        "loctool calibrate odometry: apply with --config calibration.yaml", {"robot": prof})})


# -----------------------------------------------------------------------------------------
# the laser's range noise from scan-to-map residuals: `loctool calibrate laser`

#: residuals beyond this (m) are no range noise (a person, a door, a wrong association)
LASER_GATE_M = 0.3
#: scans and beams per scan the residuals are taken from
LASER_SCANS, LASER_BEAMS = 2000, 180


def range_residuals(ang: F64, rng_: F64, poses: F64, mount: tuple[float, float, float],
                    segments: F64 | None, grid: OccupancyGrid | None, range_max: float
                    ) -> tuple[F64, NDArray[np.int64] | None]:
    """Measured minus expected range of every beam (S, B) with a return, at the poses:
    expected by exact ray casting against a world's wall segments, or against the
    occupied cells' faces of a grid (open3d's ray casting, as the beam model does). NaN
    where the beam has no return or the map none along it. With a grid, also the cell
    each beam's expected end point lies in (S, B; -1: none)."""
    origin = sensor_poses(poses, *mount)[:, :2]
    world_ang = poses[:, 2:3] + ang            # ang: in base_link
    out = np.full(ang.shape, np.nan)
    ok = np.isfinite(rng_) & np.isfinite(ang)
    if segments is not None:
        world = World(np.asarray(segments, float))
        for i in range(0, len(poses), 64):        # S × B × walls at a time
            sl = slice(i, i + 64)
            exp, _ = raycast(world, origin[sl], np.where(ok[sl], world_ang[sl], 0.0),
                             range_max)
            out[sl] = rng_[sl] - exp
        out[~ok | ~np.isfinite(out)] = np.nan
        return out, None
    assert grid is not None
    sm = SensorModel(grid, MclConfig(model="beam"), range_max)
    a = np.where(ok, world_ang, 0.0)
    ox = np.broadcast_to(origin[:, :1], a.shape)
    oy = np.broadcast_to(origin[:, 1:], a.shape)
    exp = sm.cast(ox.ravel(), oy.ravel(), a.ravel()).reshape(a.shape).astype(float)
    hit = exp < range_max
    # the cell just behind the face the ray hit: the wall cell the beam measures
    d = exp + 0.5 * grid.resolution
    col, row = grid.to_cell(ox + d * np.cos(a), oy + d * np.sin(a))
    h, w = grid.shape
    inside = hit & (row >= 0) & (row < h) & (col >= 0) & (col < w)
    cells = np.where(inside, row * w + col, -1)
    out = np.where(hit & ok, rng_ - exp, np.nan)
    out[~np.isfinite(out)] = np.nan
    return out, cells


def sigma_from_residuals(res: F64, cells: NDArray[np.int64] | None = None
                         ) -> tuple[float, float]:
    """σ_ρ from range residuals: 1.4826 × their median absolute deviation within
    LASER_GATE_M. Against a grid (``cells``: the wall cell each beam hit) each cell's own
    median residual is taken out first: where the wall lies inside its cell is the map's
    error, not the laser's (cells hit fewer than 5 times are left out; the spread about
    a median of n is scaled by n/(n-1)). Returns σ_ρ and the share inside the gate."""
    ok = np.isfinite(res)
    if cells is not None:
        ok &= cells >= 0
    r = res[ok]
    if r.size < 100:
        raise DataError(f"only {r.size} beams end on the map's walls: not enough to estimate "
                        "the range noise (check the poses and the map)")
    gate = np.abs(r) < LASER_GATE_M
    inside = float(gate.mean())
    r = r[gate]
    if cells is None:
        dev = r - np.median(r)
    else:
        c = cells[ok][gate]
        order = np.lexsort((r, c))              # by cell, then by residual within it
        c, r = c[order], r[order]
        first = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
        n = np.diff(np.r_[first, c.size])
        med = 0.5 * (r[first + (n - 1) // 2] + r[first + n // 2])
        keep = np.repeat(n >= 5, n)
        nn = np.repeat(n, n).astype(float)
        dev = ((r - np.repeat(med, n)) * np.sqrt(nn / np.maximum(nn - 1, 1)))[keep]
        if dev.size < 100:
            raise DataError("too few map cells were hit 5 times or more to estimate the "
                            "range noise against this grid")
    return 1.4826 * float(np.median(np.abs(dev))), inside


def calibrate_laser(ds: Dataset, m: MapInput, robot: RobotProfile,
                    ref: Reference | None, max_diff_s: float) -> StageResult:
    """`loctool calibrate laser`: the laser's range noise σ_ρ from the residuals of its
    beams against the map at the reference's poses (or the log's ground truth);
    calibration.yaml sets lines.sigma_range."""
    scans = ds.require("scan")
    stamps = np.asarray(scans.stamps)
    idx = np.unique(np.linspace(0, len(stamps) - 1, min(LASER_SCANS, len(stamps))).astype(int))
    if ref is not None:
        a = interpolate_poses(ref.stamps, ref.position, ref.orientation, stamps[idx],
                              int(max_diff_s * 1e9 * 20))
        ok = a.valid
        poses = np.column_stack([a.position[:, :2], quat_to_yaw(a.orientation)])
        source = "the reference trajectory"
    else:
        truth = truth_at(ds, stamps[idx])
        if truth is None:
            raise DataError(f"{ds.source} has no ground truth: give --reference TRAJ.tum "
                            "(e.g. build-map's trajectory.tum of the log)")
        poses = truth
        ok = np.all(np.isfinite(poses), axis=1)
        source = "the ground truth"
    if ok.sum() < 10:
        raise DataError(f"{ds.source}: the poses cover fewer than 10 of its scans")
    idx, poses = idx[ok], poses[ok]
    mount = planar_mount(ds, robot, scans)
    ang, rng_, rmax = select_beams(scans, idx, LASER_BEAMS, mount[2])
    grid = None if m.segments is not None else _laser_grid(m)
    res, cells = range_residuals(ang, rng_, poses, mount, m.segments, grid,
                                 float(np.nanmax(rmax)))
    sigma, inside = sigma_from_residuals(res, cells)
    metrics = {"sigma_range_m": sigma, "beams": int(np.isfinite(res).sum()),
               "scans": int(len(idx)), "inside_gate_share": inside,
               "gate_m": LASER_GATE_M, "poses": source,
               "map_cell_m": grid.resolution if grid is not None else None}
    summary = (f"σ_ρ {sigma * 1000:.1f} mm from {metrics['beams']} beams of {len(idx)} scans "
               f"against the map at {source} ({inside:.0%} within {LASER_GATE_M} m)")
    return StageResult(metrics, summary, documents={"calibration.yaml": (
        "loctool calibrate laser: apply with --config calibration.yaml",
        {"lines": {"sigma_range": sigma}})})


def _laser_grid(m: MapInput) -> OccupancyGrid:
    if m.grid is None:
        raise DataError(f"{m.source}: calibrate laser needs a map_server map or a world file")
    return m.grid
