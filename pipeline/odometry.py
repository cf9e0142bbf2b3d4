"""Differential-drive dead reckoning with the chapter's error model.

Per step the motion is an increment u = (Δs, Δθ) with covariance Σ_u. From the wheels,
Δs = (Δs_r + Δs_l)/2 and Δθ = (Δs_r − Δs_l)/b, and Σ_u = M Σ_Δ Mᵀ with
Σ_Δ = diag(k_r|Δs_r|, k_l|Δs_l|) (the chapter's error model) and M = ∂u/∂(Δs_r, Δs_l).
The pose update is the chapter's midpoint formula
    x' = x + Δs cos(θ + Δθ/2),  y' = y + Δs sin(θ + Δθ/2),  θ' = θ + Δθ,
and Σ_p' = F_p Σ_p F_pᵀ + F_u Σ_u F_uᵀ, which equals the chapter's F_p Σ_p F_pᵀ +
F_Δrl Σ_Δ F_Δrlᵀ since F_Δrl = F_u M. A gyro is one more measurement of Δθ, fused per step
by a Kalman update of u (``fuse_gyro``). The pose chain is vectorised (cumulative sums);
only the 3×3 covariance recursion loops.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from .errors import DataError
from .geometry import quat_to_yaw, wrap_angle, yaw_to_quat
from .metrics import associate, chi2_interval, nees, rmse, umeyama
from .results import Figure, StageResult, Trajectory
from .robot import RobotProfile
from .schema import check_items, param
from .streams import Dataset, Stream, interpolate_poses

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class OdometryConfig:
    """`loctool odometry`."""

    source: Literal["auto", "wheels", "twist", "pose"] = param(
        "auto", "motion input: wheel encoders, Odometry twist, or Odometry poses (increments "
        "taken from them); auto takes the first the log has in that order")
    fuse: Literal["none", "imu"] = param("none", "fuse the IMU (--fuse imu)")
    imu_mode: Literal["auto", "yaw_rate", "orientation"] = param(
        "auto", "with --fuse imu: the gyro's yaw rate in a 2D Kalman filter, or the IMU's full "
        "orientation in 3D; auto uses the orientation when the IMU has one")
    gyro_noise: float = param(0.002, "gyro noise per sample when the Imu message gives no "
                              "angular velocity covariance", unit="rad/s", min=0.0,
                              min_exclusive=True)
    velocity_noise: float = param(0.01, "3D mode: body velocity noise density when the "
                                  "twist covariance is empty", unit="m/s/sqrt(Hz)", min=0.0)
    initial_sigma: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), "initial pose standard deviations (x, y, theta)", unit="m, m, rad")
    max_gap_s: float = param(1.0, "a gap between inputs longer than this is reported",
                             unit="s", min=0.0, min_exclusive=True)
    ellipse_every_m: float = param(2.0, "odometry.png: a 3-sigma ellipse every this distance",
                                   unit="m", min=0.0, min_exclusive=True)

    def __post_init__(self) -> None:
        check_items(self, "initial_sigma")


@dataclass(frozen=True)
class Increments:
    """Per-step motion: stamps (N+1,), u (N, 2) = (Δs, Δθ), its covariance (N, 2, 2)."""

    stamps: NDArray[np.int64]
    u: F64
    cov: F64
    source: str


def wheel_increments(stamps: NDArray[np.int64], angles: F64, robot: RobotProfile
                     ) -> Increments:
    """From cumulative wheel angles (N+1, 2) = (left, right) in rad and the profile."""
    a = np.asarray(angles, float)
    if a.shape[0] < 2:
        raise DataError("need at least two wheel encoder readings")
    d = np.diff(a, axis=0)
    ds_l = d[:, 0] * robot.wheel_diameter_left / 2
    ds_r = d[:, 1] * robot.wheel_diameter_right / 2
    return _from_wheels(np.asarray(stamps, np.int64), ds_r, ds_l, robot, "wheels")


def _from_wheels(stamps: NDArray[np.int64], ds_r: F64, ds_l: F64, robot: RobotProfile,
                 source: str) -> Increments:
    b = robot.wheelbase
    u = np.stack([(ds_r + ds_l) / 2, (ds_r - ds_l) / b], axis=1)
    var_r, var_l = robot.k_r * np.abs(ds_r), robot.k_l * np.abs(ds_l)
    # Σ_u = M diag(var_r, var_l) Mᵀ, M = [[1/2, 1/2], [1/b, -1/b]]
    cov = np.empty((u.shape[0], 2, 2))
    cov[:, 0, 0] = (var_r + var_l) / 4
    cov[:, 0, 1] = cov[:, 1, 0] = (var_r - var_l) / (2 * b)
    cov[:, 1, 1] = (var_r + var_l) / b ** 2
    return Increments(stamps, u, cov, source)


def twist_increments(stamps: NDArray[np.int64], v: F64, w: F64, robot: RobotProfile
                     ) -> Increments:
    """From body-frame twist (forward speed v, yaw rate w) by the trapezoid rule; the
    wheel increments they imply carry the same error model."""
    t = np.asarray(stamps, np.int64)
    dt = np.diff(t) * 1e-9
    ds = 0.5 * (v[1:] + v[:-1]) * dt
    dth = 0.5 * (w[1:] + w[:-1]) * dt
    return _from_reported(t, ds, dth, robot, "twist")


def reported_wheels(ds: F64, dth: F64, robot: RobotProfile) -> tuple[F64, F64]:
    """The wheel travels (right, left) behind odometry that reports (Δs, Δθ): split with the
    wheelbase the robot computed them with (``odometry_wheelbase``, else the profile's)
    and rescaled from its wheel diameter (``odometry_wheel_diameter``) to the profile's."""
    b0 = robot.odometry_wheelbase or robot.wheelbase
    ds_r, ds_l = ds + dth * b0 / 2, ds - dth * b0 / 2
    d0 = robot.odometry_wheel_diameter
    if d0:
        ds_r, ds_l = ds_r * (robot.wheel_diameter_right / d0), ds_l * (
            robot.wheel_diameter_left / d0)
    return ds_r, ds_l


def _from_reported(stamps: NDArray[np.int64], ds: F64, dth: F64, robot: RobotProfile,
                   source: str) -> Increments:
    """Increments from reported (Δs, Δθ), in the profile's geometry, with its error model
    (without odometry_* keys: the reported motion as it is)."""
    ds_r, ds_l = reported_wheels(ds, dth, robot)
    return _from_wheels(np.asarray(stamps, np.int64), ds_r, ds_l, robot, source)


def pose_increments(stamps: NDArray[np.int64], xy: F64, yaw: F64, robot: RobotProfile
                    ) -> Increments:
    """From odometry poses: Δθ from the yaw, Δs the displacement along the mid heading."""
    d = np.diff(np.asarray(xy, float), axis=0)
    dth = wrap_angle(np.diff(yaw))
    mid = yaw[:-1] + dth / 2
    ds = d[:, 0] * np.cos(mid) + d[:, 1] * np.sin(mid)
    return _from_reported(stamps, ds, dth, robot, "pose")


def fuse_gyro(inc: Increments, gyro_stamps: NDArray[np.int64], yaw_rate: F64,
              rate_var: F64 | float, gyro_rate_hz: float, bias_sigma0: float = 0.01,
              bias_walk: float = 1e-5) -> Increments:
    """Kalman update of each step's u with the gyro's heading increment z = ∫ω dt.

    z is the trapezoid integral of the yaw rate between the step's stamps; its white-noise
    variance is σ_ω² T / f (angle random walk for σ_ω per sample at f Hz). The gyro bias is
    a filter state (random walk, ``bias_walk`` rad/s/√s) observed through z − Δθ_wheels ≈ b T;
    each z is corrected by the bias estimated before it, whose uncertainty it inherits.
    """
    gs = np.asarray(gyro_stamps, np.int64)
    t = (gs - gs[0]) * 1e-9
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * np.diff(t))])
    q = (inc.stamps - gs[0]) * 1e-9
    covered = (q[:-1] >= t[0]) & (q[1:] <= t[-1])
    z = np.diff(np.interp(q, t, theta))
    T = np.diff(q)
    r = np.maximum(np.broadcast_to(np.asarray(rate_var, float), T.shape) * T / gyro_rate_hz,
                   1e-18)
    # the bias filter: scalar recursion over the steps (the small Kalman filter)
    b, Pb = 0.0, bias_sigma0 ** 2
    zc = np.empty_like(z)
    rc = np.empty_like(r)
    wheel_var = inc.cov[:, 1, 1]
    for k in range(z.size):
        Pb += bias_walk ** 2 * T[k]
        zc[k] = z[k] - b * T[k]
        rc[k] = r[k] + T[k] * T[k] * Pb
        if covered[k] and T[k] > 0:
            S = T[k] * T[k] * Pb + r[k] + wheel_var[k]
            K = Pb * T[k] / S
            b += K * (z[k] - inc.u[k, 1] - b * T[k])
            Pb *= 1.0 - K * T[k]
    S = inc.cov[:, 1, 1] + rc
    K = inc.cov[:, :, 1] / S[:, None]                  # (N, 2): Σ Hᵀ / S with H = [0, 1]
    innov = np.where(covered, zc - inc.u[:, 1], 0.0)
    u = inc.u + K * innov[:, None]
    cov = inc.cov - K[:, :, None] * inc.cov[:, None, 1, :]   # (I − K H) Σ
    cov = np.where(covered[:, None, None], cov, inc.cov)
    u = np.where(covered[:, None], u, inc.u)
    return Increments(inc.stamps, u, 0.5 * (cov + np.transpose(cov, (0, 2, 1))),
                      inc.source + "+gyro")


@dataclass(frozen=True)
class DeadReckoning:
    """Poses (N+1, 3) in the odom frame and their covariances (N+1, 3, 3)."""

    stamps: NDArray[np.int64]
    poses: F64
    covariances: F64


def integrate(inc: Increments, start: F64 | None = None, start_cov: F64 | None = None
              ) -> DeadReckoning:
    """The midpoint pose chain (vectorised) and the covariance recursion."""
    x0 = np.zeros(3) if start is None else np.asarray(start, float)
    ds, dth = inc.u[:, 0], inc.u[:, 1]
    theta = x0[2] + np.concatenate([[0.0], np.cumsum(dth)])
    mid = theta[:-1] + dth / 2
    c, s = np.cos(mid), np.sin(mid)
    x = x0[0] + np.concatenate([[0.0], np.cumsum(ds * c)])
    y = x0[1] + np.concatenate([[0.0], np.cumsum(ds * s)])
    poses = np.stack([x, y, wrap_angle(theta)], axis=1)
    covs = propagate(ds, c, s, inc.cov, np.zeros((3, 3)) if start_cov is None else start_cov)
    return DeadReckoning(inc.stamps, poses, covs)


def propagate(ds: F64, c: F64, s: F64, u_cov: F64, P0: F64) -> F64:
    """Σ_p' = F_p Σ_p F_pᵀ + F_u Σ_u F_uᵀ for every step (the one loop: 3×3 products).

    F_p = [[1, 0, −Δs sin m], [0, 1, Δs cos m], [0, 0, 1]],
    F_u = [[cos m, −Δs/2 sin m], [sin m, Δs/2 cos m], [0, 1]] with m = θ + Δθ/2.
    """
    n = ds.size
    Q = _motion_noise(ds, c, s, u_cov)                   # (n, 3, 3), vectorised
    a, bq = -ds * s, ds * c                              # the non-trivial column of F_p
    out = np.empty((n + 1, 3, 3))
    P = np.array(P0, float)
    out[0] = P
    for k in range(n):
        # F P Fᵀ for F = I + e_col: written out, no 3×3 matmul per step
        p02, p12, p22 = P[0, 2], P[1, 2], P[2, 2]
        ak, bk = a[k], bq[k]
        P00 = P[0, 0] + 2 * ak * p02 + ak * ak * p22
        P01 = P[0, 1] + ak * p12 + bk * p02 + ak * bk * p22
        P11 = P[1, 1] + 2 * bk * p12 + bk * bk * p22
        P02 = p02 + ak * p22
        P12 = p12 + bk * p22
        P = np.array([[P00, P01, P02], [P01, P11, P12], [P02, P12, p22]]) + Q[k]
        out[k + 1] = P
    return out


def _motion_noise(ds: F64, c: F64, s: F64, u_cov: F64) -> F64:
    """F_u Σ_u F_uᵀ of every step (vectorised), F_u as in :func:`propagate`."""
    n = ds.size
    Fu = np.zeros((n, 3, 2))
    Fu[:, 0, 0], Fu[:, 0, 1] = c, -0.5 * ds * s
    Fu[:, 1, 0], Fu[:, 1, 1] = s, 0.5 * ds * c
    Fu[:, 2, 1] = 1.0
    return Fu @ u_cov @ np.transpose(Fu, (0, 2, 1))


def _covariance_step(P: F64, a: F64, b: F64, Q: F64) -> F64:
    """One step of :func:`propagate` for many covariances at once: F P Fᵀ + Q with
    F = I + (a, b, 0) in the θ column, written out (the same arithmetic, to the bit)."""
    p02, p12, p22 = P[:, 0, 2], P[:, 1, 2], P[:, 2, 2]
    P00 = P[:, 0, 0] + 2 * a * p02 + a * a * p22
    P01 = P[:, 0, 1] + a * p12 + b * p02 + a * b * p22
    P11 = P[:, 1, 1] + 2 * b * p12 + b * b * p22
    P02 = p02 + a * p22
    P12 = p12 + b * p22
    return np.stack([np.stack([P00, P01, P02], -1), np.stack([P01, P11, P12], -1),
                     np.stack([P02, P12, p22], -1)], -2) + Q


def propagate_segments(ds: F64, c: F64, s: F64, u_cov: F64, start: NDArray[np.int64],
                       stop: NDArray[np.int64]) -> F64:
    """For each segment [start, stop) of the steps, the covariance reached by propagating
    its steps from zero: ``propagate(ds[a:b], c[a:b], s[a:b], u_cov[a:b], 0)[-1]`` for all
    segments at once (the recursion runs over the position within the segments, every
    segment in step). An empty segment has zero covariance."""
    Q = _motion_noise(ds, c, s, u_cov)
    a_all, b_all = -ds * s, ds * c
    lens = np.maximum(np.asarray(stop, np.int64) - start, 0)
    out = np.zeros((lens.size, 3, 3))
    for j in range(int(lens.max()) if lens.size else 0):
        seg = np.nonzero(lens > j)[0]
        k = start[seg] + j
        out[seg] = _covariance_step(out[seg], a_all[k], b_all[k], Q[k])
    return out


def _interval_covariances(inc: Increments, start: NDArray[np.int64], stop: NDArray[np.int64]
                          ) -> F64:
    """The covariance of the motion over each interval of steps [start, stop), propagated
    from zero in the interval's own frame (its heading summed from the interval's first
    step, in order, as np.cumsum would); intervals may overlap. All intervals at once,
    the loop running over the position within them."""
    ds, dth = inc.u[:, 0], inc.u[:, 1]
    lens = np.maximum(np.asarray(stop, np.int64) - start, 0)
    out = np.zeros((lens.size, 3, 3))
    rel = np.zeros(lens.size)           # the heading reached before step j of each interval
    for j in range(int(lens.max()) if lens.size else 0):
        seg = np.nonzero(lens > j)[0]
        k = start[seg] + j
        if j == 1:
            rel[seg] = dth[k - 1]           # cumsum's first partial sum is Δθ itself
        elif j > 1:
            rel[seg] = rel[seg] + dth[k - 1]
        m = (rel[seg] if j else 0.0) + dth[k] / 2
        c, s = np.cos(m), np.sin(m)
        Q = _motion_noise(ds[k], c, s, inc.cov[k])
        out[seg] = _covariance_step(out[seg], -ds[k] * s, ds[k] * c, Q)
    return out


# ----------------------------------------------------------------------------------------
# 3D dead reckoning with a full IMU orientation (robot_localization's "3D mode")

@dataclass(frozen=True)
class DeadReckoning3D:
    """Positions (N, 3), orientations (N, 4) x y z w, covariances (N, 6, 6) of
    (x, y, z, roll, pitch, yaw)."""

    stamps: NDArray[np.int64]
    positions: F64
    orientations: F64
    covariances: F64


def integrate_3d(stamps: NDArray[np.int64], v_body: F64, base_rot: Rotation, v_var: F64,
                 rot_cov: F64) -> DeadReckoning3D:
    """p' = p + R_base v_body dt (trapezoid in time); R_base from the IMU orientation.

    The position covariance grows with the velocity noise (R Σ_v Rᵀ dt²) and with the
    orientation uncertainty (J Σ_rpy Jᵀ dt², J = ∂(R v)/∂(roll, pitch, yaw), the orientation
    errors of successive steps taken as independent: the IMU measures them afresh).
    """
    t = np.asarray(stamps, np.int64)
    dt = np.diff(t) * 1e-9
    vw = base_rot.apply(v_body)                          # world-frame velocity
    step = 0.5 * (vw[1:] + vw[:-1]) * dt[:, None]
    pos = np.concatenate([np.zeros((1, 3)), np.cumsum(step, axis=0)])
    R = base_rot.as_matrix()[:-1]
    Qv = R @ (v_var[:-1, :, None] * np.eye(3)) @ np.transpose(R, (0, 2, 1)) * (dt ** 2)[:, None,
                                                                                        None]
    # J columns: derivative of R v by small rotations about the world axes = -[Rv]x
    w = vw[:-1]
    J = np.zeros((w.shape[0], 3, 3))
    J[:, 0, 1], J[:, 0, 2] = w[:, 2], -w[:, 1]
    J[:, 1, 0], J[:, 1, 2] = -w[:, 2], w[:, 0]
    J[:, 2, 0], J[:, 2, 1] = w[:, 1], -w[:, 0]
    Qr = J @ rot_cov[:-1] @ np.transpose(J, (0, 2, 1)) * (dt ** 2)[:, None, None]
    Ppos = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(Qv + Qr, axis=0)])
    cov = np.zeros((t.size, 6, 6))
    cov[:, :3, :3] = Ppos
    cov[:, 3:, 3:] = rot_cov
    return DeadReckoning3D(t, pos, base_rot.as_quat(), cov)


# ----------------------------------------------------------------------------------------
# the stage: choose the inputs, dead-reckon, compare with ground truth

@dataclass(frozen=True)
class OdometryResult:
    """A dead-reckoned trajectory of base_link in odom."""

    stamps: NDArray[np.int64]
    positions: F64        # (N, 3)
    orientations: F64     # (N, 4) x y z w
    covariances: F64      # (N, 3, 3) for 2D (x, y, theta), (N, 6, 6) for 3D
    mode: str             # "2d" | "3d"
    source: str
    notes: tuple[str, ...] = ()

    @property
    def yaw(self) -> F64:
        """Heading of each pose (rad)."""
        return quat_to_yaw(self.orientations)


#: the order ``odometry.source: auto`` tries (see :func:`motion_source`)
MOTION_SOURCES = ("wheels", "pose", "twist")


def poses_move(odo: Stream) -> bool:
    """Whether an Odometry stream's integrated positions change at all."""
    pos = np.asarray(odo["position"])[:, :2]
    return len(pos) > 1 and bool(np.ptp(pos, axis=0).max() > 1e-6)


def motion_source(ds: Dataset, requested: str = "auto") -> str:
    """The one rule every stage uses for its motion input: ``requested`` unless ``auto``;
    else wheel encoders when the log has them, else the Odometry messages' integrated poses
    when they move, else their twist. The poses win over the twist because the integrated
    pose is what odometry messages get right: some logs' twists are not (fr079's rotational
    velocities are near zero while its heading turns, which bent its map into a spiral)."""
    if requested != "auto":
        ds.require("wheels" if requested == "wheels" else "odometry",
                   f" (odometry.source is {requested})")
        return requested
    wheels, odo = ds.get("wheels"), ds.get("odometry")
    if wheels is not None and len(wheels) > 1:
        return "wheels"
    if odo is not None and len(odo) > 1:
        return "pose" if poses_move(odo) else "twist"
    odo = ds.require("odometry", " (nor wheel encoders) for the motion")
    raise DataError(f"{ds.source}: {odo.topic} has {len(odo)} message(s) and there are no "
                    "wheel encoders; the motion needs at least two")


def motion_increments(ds: Dataset, robot: RobotProfile, source: str) -> Increments:
    """The log's per-step motion (Δs, Δθ) with the chapter's error model from ``source``
    (wheels, pose or twist, as :func:`motion_source` decides)."""
    if source == "wheels":
        w = ds.require("wheels")
        return wheel_increments(np.asarray(w.stamps), np.asarray(w["position"]), robot)
    o = ds.require("odometry")
    stamps = np.asarray(o.stamps)
    if source == "pose":
        yaw = quat_to_yaw(np.asarray(o["orientation"]))
        return pose_increments(stamps, np.asarray(o["position"])[:, :2], yaw, robot)
    return twist_increments(stamps, np.asarray(o["linear"])[:, 0],
                            np.asarray(o["angular"])[:, 2], robot)


def dead_reckon(ds: Dataset, cfg: OdometryConfig, robot: RobotProfile,
                imu_mount_rotation: F64 | None = None) -> OdometryResult:
    """Dead reckoning from a Dataset's streams as configured (see OdometryConfig)."""
    notes: list[str] = []
    source = motion_source(ds, cfg.source)
    notes.append(f"motion from {source}")
    imu = ds.get("imu") if cfg.fuse == "imu" else None
    if cfg.fuse == "imu" and imu is None:
        ds.require("imu", " (needed by --fuse imu)")
    if imu is not None:
        ori = np.array(imu["orientation"])
        has_ori = bool(np.all(np.isfinite(ori)) and np.all(np.abs(np.linalg.norm(ori, axis=1)
                                                                  - 1) < 1e-3)
                       and not np.any(np.asarray(imu["orientation_covariance"])[:, 0, 0] < 0))
        mode = cfg.imu_mode
        if mode == "auto":
            mode = "orientation" if has_ori else "yaw_rate"
        if mode == "orientation" and not has_ori:
            raise DataError(f"{imu.topic} has no orientation; use odometry.imu_mode: yaw_rate")
        if mode == "orientation":
            return _dead_reckon_3d(ds, source, imu, cfg, robot, imu_mount_rotation, notes)
    inc = motion_increments(ds, robot, source)
    gaps = np.diff(inc.stamps) > cfg.max_gap_s * 1e9
    if gaps.any():
        notes.append(f"{int(gaps.sum())} gap(s) longer than {cfg.max_gap_s} s in the {source} "
                     "input")
    if imu is not None:
        Rm = Rotation.from_quat(imu_mount_rotation if imu_mount_rotation is not None
                                else [0, 0, 0, 1])
        rate = Rm.apply(np.array(imu["angular_velocity"]))[:, 2]  # yaw rate in base_link
        cov_zz = np.asarray(imu["angular_velocity_covariance"])[:, 2, 2]
        var = np.where(cov_zz > 0, cov_zz, cfg.gyro_noise ** 2)
        hz = (len(imu) - 1) / max((imu.stamps[-1] - imu.stamps[0]) * 1e-9, 1e-9)
        inc = fuse_gyro(inc, np.array(imu.stamps), rate, var[:-1].mean() if var.size > 1 else
                        var, hz)
        notes.append("fused the gyro's yaw rate (2D Kalman filter)")
    P0 = np.diag(np.square(cfg.initial_sigma))
    dr = integrate(inc, start_cov=P0)
    pos = np.column_stack([dr.poses[:, :2], np.zeros(len(dr.poses))])
    quat = yaw_to_quat(dr.poses[:, 2])
    return OdometryResult(dr.stamps, pos, quat, dr.covariances, "2d", inc.source, tuple(notes))


def _dead_reckon_3d(ds: Dataset, source: str, imu: Stream, cfg: OdometryConfig,
                    robot: RobotProfile, mount_q: F64 | None, notes: list[str]
                    ) -> OdometryResult:
    if source != "twist":   # body velocity from the wheels' or the poses' increments
        inc = motion_increments(ds, robot, source)
        dt = np.diff(inc.stamps) * 1e-9
        vx = np.concatenate([[0.0], inc.u[:, 0] / np.maximum(dt, 1e-9)])
        v = np.column_stack([vx, np.zeros_like(vx), np.zeros_like(vx)])
        stamps = inc.stamps
        v_var = np.full((stamps.size, 3), cfg.velocity_noise ** 2 / max(np.median(dt), 1e-3))
    else:
        o = ds.require("odometry")
        stamps = np.array(o.stamps)
        v = np.array(o["linear"])
        tc = np.asarray(o["twist_covariance"])
        v_var = np.stack([tc[:, 0, 0], tc[:, 1, 1], tc[:, 2, 2]], axis=1)
        if not np.any(v_var > 0):
            dt = np.median(np.diff(stamps)) * 1e-9
            v_var = np.full_like(v, cfg.velocity_noise ** 2 / max(dt, 1e-3))
    a = interpolate_poses(np.array(imu.stamps), np.zeros((len(imu), 3)),
                          np.array(imu["orientation"]), stamps, int(cfg.max_gap_s * 1e9))
    if not a.valid.all():
        notes.append(f"{int((~a.valid).sum())} step(s) outside the IMU's time range or across "
                     "its gaps used the nearest orientation")
    Rm = Rotation.from_quat(mount_q if mount_q is not None else [0, 0, 0, 1])
    base_rot = Rotation.from_quat(a.orientation) * Rm.inv()   # R_base = R_imu R_mount⁻¹
    oc = np.array(imu["orientation_covariance"])
    idx = np.clip(np.searchsorted(np.array(imu.stamps), stamps), 0, len(imu) - 1)
    # an axis whose variance is negative is flagged unknown: its row and column read as
    # zero; the correlations between known axes are kept, negative ones too
    rot_cov = oc[idx].copy()
    unknown = np.einsum("nii->ni", rot_cov) < 0
    rot_cov[unknown[:, :, None] | unknown[:, None, :]] = 0.0
    notes.append("3D: body velocity projected through the IMU's full orientation")
    dr = integrate_3d(stamps, v, base_rot, v_var, rot_cov)
    return OdometryResult(dr.stamps, dr.positions, dr.orientations, dr.covariances, "3d",
                          f"{source}+imu orientation", tuple(notes))


def compare_with_truth(res: OdometryResult, gt_stamps: NDArray[np.int64], gt_pos: F64,
                       gt_quat: F64, max_diff_ns: int = 50_000_000) -> dict[str, Any]:
    """Metrics against ground truth expressed in the odometry's frame (its start pose).

    final position error, drift in % of the travelled distance, ATE after SE(2) alignment,
    and (2D) the NEES of (x, y, theta) with the share inside the 95% chi2(3) interval.
    """
    i_e, i_g = associate(res.stamps, np.asarray(gt_stamps, np.int64), max_diff_ns)
    if i_e.size < 2:
        raise DataError("odometry and ground truth share fewer than two stamps; check the "
                        "clocks (ingest.time_source) and ingest.topics.ground_truth")
    g0_rot = Rotation.from_quat(gt_quat[i_g[0]])
    rel_pos = g0_rot.inv().apply(gt_pos[i_g] - gt_pos[i_g[0]])
    rel_rot = g0_rot.inv() * Rotation.from_quat(gt_quat[i_g])
    # odometry relative to its own pose at the first associated stamp
    e0 = Rotation.from_quat(res.orientations[i_e[0]])
    est_pos = e0.inv().apply(res.positions[i_e] - res.positions[i_e[0]])
    dims = 2 if res.mode == "2d" else 3
    err = est_pos[:, :dims] - rel_pos[:, :dims]
    length = float(np.linalg.norm(np.diff(rel_pos, axis=0), axis=1).sum())
    final = float(np.linalg.norm(err[-1]))
    al = umeyama(est_pos[:, :dims], rel_pos[:, :dims])
    out: dict[str, Any] = {
        "matched_poses": int(i_e.size), "ground_truth_length_m": length,
        "final_position_error_m": final,
        "drift_percent": 100.0 * final / length if length > 0 else float("nan"),
        "ate_aligned_rmse_m": rmse(al.apply(est_pos[:, :dims]) - rel_pos[:, :dims]),
        "ate_start_aligned_rmse_m": rmse(err)}
    if res.mode == "2d" and i_e[0] == 0:
        yaw_e = wrap_angle(res.yaw[i_e] - res.yaw[i_e[0]])
        yaw_g = rel_rot.as_euler("ZYX")[:, 0]
        e3 = np.column_stack([err, wrap_angle(yaw_e - yaw_g)])
        P = res.covariances[i_e]
        ok = np.linalg.det(P) > 1e-30
        if ok.any():
            v = nees(e3[ok], P[ok])
            lo, hi = chi2_interval(3, 1)
            out.update(nees_mean=float(v.mean()),
                       nees_share_inside_95=float(((v >= lo) & (v <= hi)).mean()),
                       nees_bounds_95=[lo, hi])
    return out


def relative_motion(inc: Increments, query_ns: NDArray[np.int64]) -> tuple[F64, F64]:
    """Odometry motion between consecutive query stamps, in the frame of the earlier one.

    Row k is the motion from query k−1 to k (row 0 zero), with its covariance from the
    error model (the steps inside each interval propagated from zero)."""
    dr = integrate(inc)
    t = inc.stamps
    q = np.clip(np.asarray(query_ns, np.int64), t[0], t[-1])
    yaw = np.unwrap(dr.poses[:, 2])
    x = np.interp(q, t, dr.poses[:, 0])
    y = np.interp(q, t, dr.poses[:, 1])
    th = np.interp(q, t, yaw)
    deltas = np.zeros((q.size, 3))
    c, s = np.cos(th[:-1]), np.sin(th[:-1])
    dx, dy = x[1:] - x[:-1], y[1:] - y[:-1]
    deltas[1:, 0] = c * dx + s * dy
    deltas[1:, 1] = -s * dx + c * dy
    deltas[1:, 2] = wrap_angle(th[1:] - th[:-1])
    covs = np.zeros((q.size, 3, 3))
    step = np.searchsorted(t, q, side="left")   # increments k cover (t[k], t[k+1]]
    if q.size > 1:
        covs[1:] = _interval_covariances(inc, step[:-1], step[1:])
    return deltas, covs


def truth_in_odometry_frame(res: OdometryResult, gt_pos: F64, gt_quat: F64) -> F64:
    """Ground-truth positions (N, 3) expressed in the odometry's frame: both trajectories
    start at the same pose (the odometry's first), for drawing them together."""
    g0 = Rotation.from_quat(gt_quat[0])
    e0 = Rotation.from_quat(res.orientations[0])
    return e0.apply(g0.inv().apply(gt_pos - gt_pos[0])) + res.positions[0]


# ----------------------------------------------------------------------------------------
# the `loctool odometry` stage as one call

def odometry(ds: Dataset, cfg: OdometryConfig, robot: RobotProfile,
             imu_mount: F64 | None = None) -> StageResult:
    """`loctool odometry`: dead reckoning (``imu_mount``: the IMU's rotation in base_link,
    x y z w, for --fuse imu), compared with the log's ground truth when it has one, and the
    trajectory figure with 3σ ellipses."""
    from .sensors import check_profile  # sensors builds on this module
    check_profile(ds, robot)
    res = dead_reckon(ds, cfg, robot, imu_mount)
    steps = np.linalg.norm(np.diff(res.positions, axis=0), axis=1)
    metrics: dict[str, Any] = {
        "mode": res.mode, "source": res.source, "poses": int(res.stamps.size),
        "path_length_m": float(steps.sum()), "final_position_m": res.positions[-1].tolist()}
    gt = ds.get("ground_truth")
    truth_xy = None
    if gt is not None and len(gt) > 1:
        gt_pos, gt_quat = np.asarray(gt["position"]), np.asarray(gt["orientation"])
        metrics.update(compare_with_truth(res, np.asarray(gt.stamps), gt_pos, gt_quat))
        truth_xy = truth_in_odometry_frame(res, gt_pos, gt_quat)[:, :2]
    figure = Figure("trajectory", {
        "est_xy": res.positions[:, :2], "covs": res.covariances[:, :2, :2],
        "truth_xy": truth_xy, "every_m": cfg.ellipse_every_m,
        "title": f"odometry ({res.source}, {res.mode})"})
    return StageResult(
        metrics, _odometry_summary(metrics),
        trajectory=Trajectory(res.stamps, res.positions, res.orientations),
        covariances=res.covariances, figures={"odometry.png": figure}, notes=list(res.notes))


def _odometry_summary(m: dict[str, Any]) -> str:
    """The line `loctool odometry` prints: poses, path length and the drift when known."""
    line = f"odometry: {m['poses']} poses, {m['path_length_m']:.2f} m"
    if "final_position_error_m" in m:
        line += (f", final error {m['final_position_error_m']:.3f} m "
                 f"({m['drift_percent']:.2f}% of distance)")
    return line
