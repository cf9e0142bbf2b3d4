"""A deterministic differential-drive robot in a 2D world of wall segments.

The robot is commanded in wheel rotations through its *nominal* profile; the true motion
uses the true wheel diameters and wheelbase (systematic errors E_d = D_R/D_L and
E_b = b_true/b_nominal, the chapter's and Borenstein's definitions) plus non-systematic
wheel slip with var(ds) = k*|ds| per wheel (the chapter's Sigma_Delta). Everything random
is drawn from the one generator passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import DataError
from .geometry import rpy_to_quat, wrap_angle, yaw_to_quat
from .progress import Progress, no_progress
from .records import GroundTruth, Imu, Odometry, PointCloud, Scan, Transform, WheelEncoders
from .results import StageResult
from .robot import RobotProfile
from .schema import check_order, param, section, to_plain
from .worlds import RunPlan, Scenario, World

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TrueErrors:
    """The robot's true deviations from its nominal profile."""

    E_d: float = param(1.0, "true wheel-diameter ratio D_R/D_L", min=0.5, max=2.0)
    E_b: float = param(1.0, "true wheelbase / nominal wheelbase", min=0.5, max=2.0)
    k_r: float = param(1e-5, "true slip constant of the right wheel, var = k_r*|ds_r|",
                       unit="m", min=0.0)
    k_l: float = param(1e-5, "true slip constant of the left wheel, var = k_l*|ds_l|",
                       unit="m", min=0.0)


@dataclass(frozen=True)
class LaserSim:
    """The simulated planar laser (range_max at most 1000 m: LaserScan holds it as float32;
    range_min below range_max)."""

    beams: int = param(360, "beams per scan", min=2, max=8192)
    fov: float = param(2 * math.pi, "field of view", unit="rad", min=0.0, min_exclusive=True,
                       max=2 * math.pi)
    rate_hz: float = param(10.0, "scan rate", unit="Hz", min=0.1, max=100.0)
    range_max: float = param(12.0, "maximum range; beyond it the beam returns +inf", unit="m",
                             min=0.0, min_exclusive=True, max=1000.0)
    range_min: float = param(0.05, "minimum range", unit="m", min=0.0)
    sigma: float = param(0.01, "Gaussian range noise sigma_rho", unit="m", min=0.0)
    dropout: float = param(0.0, "probability that a beam returns NaN", min=0.0, max=1.0)
    wall_intensity: float = param(100.0, "intensity of a wall return", min=0.0)
    beacon_intensity: float = param(1000.0, "intensity of a retro-reflective beacon", min=0.0)

    def __post_init__(self) -> None:
        check_order(self, "range_min", "range_max")


@dataclass(frozen=True)
class Lidar3dSim:
    """The simulated spinning LiDAR (lidar3d scenario): rings x azimuth steps per sweep
    (range_max at most 1000 m; elevation_min at most elevation_max)."""

    rings: int = param(16, "laser rings", min=1, max=128)
    elevation_min: float = param(-0.2618, "lowest ring's elevation", unit="rad", min=-1.5,
                                 max=1.5)
    elevation_max: float = param(0.2618, "highest ring's elevation", unit="rad", min=-1.5,
                                 max=1.5)
    azimuth_steps: int = param(360, "columns per sweep", min=8, max=4096)
    rate_hz: float = param(10.0, "sweep rate", unit="Hz", min=1.0, max=50.0)
    height: float = param(0.8, "sensor height above the floor", unit="m", min=0.05)
    range_max: float = param(40.0, "maximum range", unit="m", min=1.0, max=1000.0)
    sigma: float = param(0.02, "Gaussian range noise", unit="m", min=0.0)
    frame_id: str = param("lidar", "frame id of the LiDAR")

    def __post_init__(self) -> None:
        check_order(self, "elevation_min", "elevation_max", strict=False)


@dataclass(frozen=True)
class ImuSim:
    """The simulated IMU (gyro about z, orientation integrated from it, accelerometer)."""

    rate_hz: float = param(100.0, "IMU rate", unit="Hz", min=1.0, max=1000.0)
    gyro_noise: float = param(0.002, "gyro white noise per sample", unit="rad/s", min=0.0)
    gyro_bias: float = param(0.001, "constant gyro bias about z", unit="rad/s")
    accel_noise: float = param(0.02, "accelerometer noise per sample", unit="m/s^2", min=0.0)


@dataclass(frozen=True)
class MotionSim:
    """Velocity and acceleration limits of the controller."""

    v_max: float = param(0.4, "maximum forward speed", unit="m/s", min=0.0, min_exclusive=True)
    w_max: float = param(0.8, "maximum turn rate", unit="rad/s", min=0.0, min_exclusive=True)
    accel: float = param(0.5, "forward acceleration limit", unit="m/s^2", min=0.0,
                         min_exclusive=True)
    ang_accel: float = param(1.5, "angular acceleration limit", unit="rad/s^2", min=0.0,
                             min_exclusive=True)
    turn_tolerance: float = param(
        1e-7, "heading error at which a turn on the spot ends (wheel slip keeps a strict one "
        "dithering for long: generated worlds use 1e-3)", unit="rad", min=0.0,
        min_exclusive=True, max=0.1)


@dataclass(frozen=True)
class SimulateConfig:
    """`loctool simulate`: robot, sensors, rates and errors (start_time_s at most 4e9 s, the
    year 2096: int64 nanosecond stamps end in 2262)."""

    runs: int = param(0, "number of runs; 0 takes the scenario's own", min=0, max=1000)
    physics_rate_hz: float = param(200.0, "integration rate of the true motion", unit="Hz",
                                   min=10.0, max=5000.0)
    odometry_rate_hz: float = param(50.0, "rate of JointState, Odometry and /tf", unit="Hz",
                                    min=1.0, max=1000.0)
    ground_truth_rate_hz: float = param(50.0, "rate of /ground_truth", unit="Hz", min=1.0,
                                        max=1000.0)
    start_time_s: float = param(1_700_000_000.0, "stamp of the first message", unit="s",
                                min=0.0, max=4e9)
    compression: str = param("none", "chunk compression of MCAP logs (none, zstd, lz4)",
                             choices=("none", "zstd", "lz4"))
    return_position_noise: float = param(
        0.003, "sigma of the tape measurement of the return position (square path)", unit="m",
        min=0.0)
    errors: TrueErrors = section(TrueErrors, "true systematic and non-systematic errors")
    laser: LaserSim = section(LaserSim, "planar laser")
    lidar3d: Lidar3dSim = section(Lidar3dSim, "spinning 3D LiDAR (3D worlds)")
    imu: ImuSim = section(ImuSim, "IMU")
    motion: MotionSim = section(MotionSim, "controller limits")
    scan_topic: str = param("/scan", "LaserScan topic")
    odom_topic: str = param("/odom", "Odometry topic")
    joint_topic: str = param("/joint_states", "JointState topic")
    imu_topic: str = param("/imu", "Imu topic")
    ground_truth_topic: str = param("/ground_truth", "PoseStamped topic of the true pose")
    points_topic: str = param("/points", "PointCloud2 topic (3D worlds)")


@dataclass(frozen=True)
class TrueRobot:
    """True geometry derived from the nominal profile and the true errors."""

    d_left: float
    d_right: float
    wheelbase: float

    @staticmethod
    def from_errors(nominal: RobotProfile, err: TrueErrors) -> TrueRobot:
        """Mean diameter kept, ratio D_R/D_L = E_d; wheelbase scaled by E_b."""
        d = 0.5 * (nominal.wheel_diameter_left + nominal.wheel_diameter_right)
        d_left = 2 * d / (err.E_d + 1)
        return TrueRobot(d_left, err.E_d * d_left, err.E_b * nominal.wheelbase)


@dataclass(frozen=True)
class SimRun:
    """Everything one run produced, at the physics rate and at each sensor's rate."""

    t_ns: NDArray[np.int64]         # physics stamps
    true_pose: F64                  # (N, 3) in the world frame
    true_twist: F64                 # (N, 2) v, omega (true)
    wheel_angle: F64                # (N, 2) measured encoder angles left, right (rad)
    wheel_rate: F64                 # (N, 2) commanded wheel rates (rad/s)
    odom_pose: F64                  # (N, 3) the robot's own odometry in its odom frame
    odom_twist: F64                 # (N, 2) v, omega from the odometry
    scan_idx: NDArray[np.int64]     # physics indices of the scans
    ranges: NDArray[np.float32]     # (S, beams)
    intensities: NDArray[np.float32]
    imu_idx: NDArray[np.int64]
    gyro: F64                       # (I, 3)
    accel: F64                      # (I, 3)
    imu_yaw: F64                    # (I,) orientation integrated from the gyro
    kidnap_index: int | None     # physics index at which the robot was carried away
    angle_min: float
    angle_increment: float
    clouds: list[np.ndarray] | None = None  # 3D worlds: one structured cloud per sweep
    cloud_idx: NDArray[np.int64] | None = None


def raycast(world: World, origins: F64, angles: F64, range_max: float,
            return_ids: bool = False) -> tuple:
    """Ranges of rays from ``origins`` (S, 2) at world ``angles`` (S, B) to walls/beacons.

    Returns (ranges (S, B) with +inf for no hit within range_max, hit_beacon (S, B) bool),
    and with ``return_ids`` also the index of the wall segment hit (-1: none or a beacon).
    """
    dx, dy = np.cos(angles), np.sin(angles)
    ox, oy = origins[:, 0:1, None], origins[:, 1:2, None]
    seg = world.segments
    rng = np.full(angles.shape, np.inf)
    if len(seg):
        px, py = seg[:, 0], seg[:, 1]
        ex, ey = seg[:, 2] - px, seg[:, 3] - py
        ddx, ddy = dx[..., None], dy[..., None]
        denom = ddx * ey - ddy * ex
        wx, wy = px - ox, py - oy
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (wx * ey - wy * ex) / denom
            t = (wx * ddy - wy * ddx) / denom
        ok = (np.abs(denom) > 1e-12) & (s > 1e-9) & (t >= 0.0) & (t <= 1.0)
        all_s = np.where(ok, s, np.inf)
        rng = all_s.min(axis=-1)
        ids = np.where(np.isfinite(rng), all_s.argmin(axis=-1), -1)
    else:
        ids = np.full(angles.shape, -1)
    beacon = np.zeros(angles.shape, bool)
    if len(world.beacons):
        cx, cy, r = world.beacons[:, 0], world.beacons[:, 1], world.beacons[:, 2]
        ddx, ddy = dx[..., None], dy[..., None]
        wx, wy = ox - cx, oy - cy
        b = ddx * wx + ddy * wy
        c = wx * wx + wy * wy - r * r
        disc = b * b - c
        with np.errstate(invalid="ignore"):
            s = -b - np.sqrt(disc)
        s = np.where((disc >= 0) & (s > 1e-9), s, np.inf).min(axis=-1)
        beacon = s < rng
        rng = np.minimum(rng, s)
        ids = np.where(beacon, -1, ids)
    rng = np.where(rng <= range_max, rng, np.inf)
    if return_ids:
        return rng, beacon, np.where(np.isfinite(rng), ids, -1)
    return rng, beacon


class _Controller:
    """Turn on the spot to face each waypoint, then drive to it (trapezoidal profiles)."""

    def __init__(self, plan: RunPlan, motion: MotionSim, dt: float) -> None:
        self.goals = list(plan.waypoints)
        self.final_heading = plan.final_heading
        self.m = motion
        self.dt = dt
        self.i = 0
        self.phase = "turn"
        self.seg_start: F64 | None = None
        self.v = 0.0
        self.w = 0.0

    @property
    def done(self) -> bool:
        """Whether the last waypoint (and the final heading) has been reached."""
        return self.phase == "done"

    def _turn_rate(self, err: float) -> float:
        m, dt = self.m, self.dt
        mag = min(m.w_max, math.sqrt(2 * m.ang_accel * abs(err)), abs(err) / dt,
                  abs(self.w) + m.ang_accel * dt)
        return math.copysign(mag, err)

    def command(self, pose: F64) -> tuple[float, float, bool]:
        """(v, omega, reached_waypoint) for the believed pose."""
        m, dt = self.m, self.dt
        if self.phase == "done":
            return 0.0, 0.0, False
        if self.phase == "final":
            err = float(wrap_angle(self.final_heading - pose[2]))
            if abs(err) < m.turn_tolerance:
                self.phase = "done"
                self.w = 0.0
                return 0.0, 0.0, False
            self.w = self._turn_rate(err)
            return 0.0, self.w, False
        gx, gy = self.goals[self.i]
        dxg, dyg = gx - pose[0], gy - pose[1]
        if self.phase == "turn":
            if math.hypot(dxg, dyg) < 1e-6:
                return self._next()
            err = float(wrap_angle(math.atan2(dyg, dxg) - pose[2]))
            if abs(err) < m.turn_tolerance:
                self.phase = "drive"
                self.seg_start = pose[:2].copy()
                self.w = 0.0
            else:
                self.w = self._turn_rate(err)
                return 0.0, self.w, False
        assert self.seg_start is not None
        ux, uy = gx - self.seg_start[0], gy - self.seg_start[1]
        norm = math.hypot(ux, uy)
        ux, uy = ux / norm, uy / norm
        along = dxg * ux + dyg * uy
        if along < 1e-7:
            self.v = 0.0
            return self._next()
        cross = -(pose[0] - self.seg_start[0]) * uy + (pose[1] - self.seg_start[1]) * ux
        head_err = float(wrap_angle(math.atan2(uy, ux) - pose[2]))
        self.v = min(m.v_max, math.sqrt(2 * m.accel * along), along / dt, self.v + m.accel * dt)
        w = 2.0 * head_err - 4.0 * cross * (1.0 if self.v > 0 else 0.0)
        self.w = max(-m.w_max, min(m.w_max, w))
        return self.v, self.w, False

    def _next(self) -> tuple[float, float, bool]:
        self.i += 1
        self.w = 0.0
        if self.i >= len(self.goals):
            self.phase = "final" if self.final_heading is not None else "done"
        else:
            self.phase = "turn"
        return 0.0, 0.0, True


def _midpoint(pose: F64, ds_r: float, ds_l: float, b: float) -> F64:
    ds = 0.5 * (ds_r + ds_l)
    dth = (ds_r - ds_l) / b
    a = pose[2] + 0.5 * dth
    return np.array([pose[0] + ds * math.cos(a), pose[1] + ds * math.sin(a),
                     float(wrap_angle(pose[2] + dth))])


@dataclass(frozen=True)
class _Drive:
    """The physics loop's record, one row per physics step (the final pose included)."""

    true_pose: F64
    true_twist: F64
    wheel_angle: F64
    wheel_rate: F64
    odom_pose: F64
    odom_twist: F64
    kidnap_index: int | None


def simulate_run(world: World, plan: RunPlan, cfg: SimulateConfig, nominal: RobotProfile,
                 rng: np.random.Generator, max_duration_s: float = 3600.0,
                 progress: Progress = no_progress) -> SimRun:
    """Drive ``plan`` through ``world`` and record every sensor (see the module doc). The
    draws from ``rng`` come in one order: the slip of each physics step, the LiDAR (3D
    worlds), the laser, the IMU."""
    drive = _drive(plan, cfg, nominal, rng, max_duration_s, progress)
    n = len(drive.true_pose)
    t0 = int(round(cfg.start_time_s * 1e9))
    step_ns = int(round(1.0 / cfg.physics_rate_hz * 1e9))
    t_ns = t0 + step_ns * np.arange(n, dtype=np.int64)
    clouds, cloud_idx = None, None
    if world.wall_height > 0:
        clouds, cloud_idx = _lidar_sweeps(world, drive.true_pose, cfg, rng, progress)
    scan_idx, ranges, inten, amin, inc = _laser_scans(world, drive.true_pose, cfg, nominal, rng)
    imu_idx, gyro, accel, imu_yaw = _imu(drive.true_twist, plan, cfg, rng)
    return SimRun(
        t_ns=t_ns, true_pose=drive.true_pose, true_twist=drive.true_twist,
        wheel_angle=drive.wheel_angle, wheel_rate=drive.wheel_rate,
        odom_pose=drive.odom_pose, odom_twist=drive.odom_twist,
        scan_idx=scan_idx, ranges=ranges, intensities=inten,
        imu_idx=imu_idx, gyro=gyro, accel=accel, imu_yaw=imu_yaw,
        kidnap_index=drive.kidnap_index, angle_min=amin, angle_increment=inc,
        clouds=clouds, cloud_idx=cloud_idx,
    )


class _Wheels:
    """The robot's wheels stepped at the physics rate: the true robot (true geometry, slip
    with variance k·|ds| per wheel, the chapter's Σ_Δ), the encoders (quantised true wheel
    angles), the robot's odometry from them and its belief from the commanded angles (the
    motor controller's); every step's state is recorded."""

    def __init__(self, plan: RunPlan, cfg: SimulateConfig, nominal: RobotProfile) -> None:
        self.true = TrueRobot.from_errors(nominal, cfg.errors)
        self.errors = cfg.errors
        self.dt = 1.0 / cfg.physics_rate_hz
        self.ticks = nominal.encoder_ticks_per_rev
        self.rn, self.ln = nominal.wheel_diameter_right / 2, nominal.wheel_diameter_left / 2
        self.rt, self.lt = self.true.d_right / 2, self.true.d_left / 2
        self.bn = nominal.wheelbase
        self.pose = np.array(plan.start, dtype=float)
        self.odom = np.zeros(3)
        self.belief_odom = np.zeros(3)
        self.phi = np.zeros(2)          # true cumulative wheel angles (l, r)
        self.meas_prev = np.zeros(2)
        self.rows: tuple[list, ...] = ([], [], [], [], [], [])

    def step(self, v: float, w: float, rng: np.random.Generator) -> None:
        """Command (v, ω) for one physics step and record the state before it."""
        dt, rn, ln, bn = self.dt, self.rn, self.ln, self.bn
        wr = (v + w * bn / 2) / rn
        wl = (v - w * bn / 2) / ln
        dphi = np.array([wl, wr]) * dt
        self.phi = self.phi + dphi
        meas = np.round(self.phi / (2 * np.pi) * self.ticks) * (2 * np.pi) / self.ticks
        ds_l, ds_r = dphi[0] * self.lt, dphi[1] * self.rt
        ds_l += rng.normal() * math.sqrt(self.errors.k_l * abs(ds_l))
        ds_r += rng.normal() * math.sqrt(self.errors.k_r * abs(ds_r))
        new_pose = _midpoint(self.pose, ds_r, ds_l, self.true.wheelbase)
        dm = meas - self.meas_prev
        new_odom = _midpoint(self.odom, dm[1] * rn, dm[0] * ln, bn)
        self.belief_odom = _midpoint(self.belief_odom, dphi[1] * rn, dphi[0] * ln, bn)
        b = self.true.wheelbase
        self._record(((ds_r + ds_l) / 2 / dt, (ds_r - ds_l) / b / dt),
                     ((dm[1] * rn + dm[0] * ln) / 2 / dt, (dm[1] * rn - dm[0] * ln) / bn / dt),
                     (wl, wr))
        self.pose, self.odom, self.meas_prev = new_pose, new_odom, meas

    def _record(self, twist: tuple[float, float], odom_twist: tuple[float, float],
                rate: tuple[float, float]) -> None:
        poses, twists, angles, rates, odoms, otw = self.rows
        poses.append(self.pose)
        odoms.append(self.odom)
        twists.append(twist)
        otw.append(odom_twist)
        angles.append(self.meas_prev.copy())
        rates.append(rate)

    def finish(self, kidnap_index: int | None) -> _Drive:
        """One more sample after the last step (so the final pose is recorded), as arrays."""
        self._record((0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
        poses, twists, angles, rates, odoms, otw = (np.array(r) for r in self.rows)
        return _Drive(poses, twists, angles, rates, odoms, otw, kidnap_index)


def _drive(plan: RunPlan, cfg: SimulateConfig, nominal: RobotProfile,
           rng: np.random.Generator, max_duration_s: float, progress: Progress) -> _Drive:
    """The physics loop: the controller steers on the true pose or on the robot's belief,
    the wheels step (see :class:`_Wheels`), a kidnapping carries the robot away (the one
    sequential loop: each step needs the last)."""
    wheels = _Wheels(plan, cfg, nominal)
    ctrl = _Controller(plan, cfg.motion, wheels.dt)
    kidnap_index = None
    waypoint = 0
    n_max = int(max_duration_s / wheels.dt)
    per_second = max(1, int(round(cfg.physics_rate_hz)))
    k = 0
    with progress("driving", None) as tick:
        while True:
            belief = wheels.belief_odom if plan.controller == "odometry" else wheels.pose
            v, w, reached = ctrl.command(belief)
            if reached:
                waypoint += 1
                if plan.kidnap is not None and kidnap_index is None and \
                        waypoint == plan.kidnap.after_waypoint + 1:
                    wheels.pose = np.array(plan.kidnap.to, dtype=float)
                    kidnap_index = k
            wheels.step(v, w, rng)
            k += 1
            if k % per_second == 0:
                tick(1, waypoints=waypoint)         # one simulated second
            if ctrl.done:
                break
            if k >= n_max:
                raise DataError(f"simulated run did not reach its last waypoint within "
                                f"{max_duration_s:.0f} s; check the route against the world")
    return wheels.finish(kidnap_index)


def _laser_scans(world: World, true_pose: F64, cfg: SimulateConfig, nominal: RobotProfile,
                 rng: np.random.Generator
                 ) -> tuple[NDArray[np.int64], NDArray[np.float32], NDArray[np.float32],
                            float, float]:
    """The planar laser at its rate from the true poses: (physics indices of the scans,
    ranges, intensities, angle_min, angle_increment); noise, range limits and dropouts."""
    lz = cfg.laser
    n = len(true_pose)
    scan_every = max(1, int(round(cfg.physics_rate_hz / lz.rate_hz)))
    scan_idx = np.arange(0, n, scan_every, dtype=np.int64)
    if lz.fov >= 2 * math.pi - 1e-9:
        inc = 2 * math.pi / lz.beams
        amin = -math.pi
    else:
        inc = lz.fov / (lz.beams - 1)
        amin = -lz.fov / 2
    beam = amin + inc * np.arange(lz.beams)
    mount = nominal.laser
    p = true_pose[scan_idx]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    origin = np.stack([p[:, 0] + c * mount.x - s * mount.y, p[:, 1] + s * mount.x + c * mount.y],
                      axis=1)
    world_angles = (p[:, 2] + mount.yaw)[:, None] + beam[None, :]
    ranges = np.empty((len(scan_idx), lz.beams), np.float32)
    inten = np.empty((len(scan_idx), lz.beams), np.float32)
    i = 0
    while i < len(scan_idx):
        # up to 64 scans per raycast, against the walls within range of them, fewer when
        # the (scans, beams, walls) arrays would pass _RAYCAST_CELLS (a large world)
        j = min(i + 64, len(scan_idx))
        near = _walls_within(world, origin[i:j], lz.range_max)
        per_scan = lz.beams * max(1, len(near.segments) + len(near.beacons))
        j = i + max(1, min(j - i, _RAYCAST_CELLS // per_scan))
        chunk = j - i
        r, hit_beacon = raycast(near, origin[i:j], world_angles[i:j], lz.range_max)
        noisy = r + lz.sigma * rng.standard_normal(r.shape)
        noisy = np.where(np.isfinite(r), np.maximum(noisy, lz.range_min), np.inf)
        noisy = np.where(noisy > lz.range_max, np.inf, noisy)
        if lz.dropout > 0:
            noisy = np.where(rng.random(r.shape) < lz.dropout, np.nan, noisy)
        ranges[i:i + chunk] = noisy
        inten[i:i + chunk] = np.where(hit_beacon, lz.beacon_intensity,
                                      np.where(np.isfinite(r), lz.wall_intensity, 0.0))
        i = j
    return scan_idx, ranges, inten, amin, inc


#: the most (scans × beams × walls) elements one raycast of the laser allocates per array
_RAYCAST_CELLS = 1 << 23


def _walls_within(world: World, origins: F64, reach: float) -> World:
    """The world's walls whose bounding boxes come within ``reach`` (m) of the bounding box
    of ``origins`` (S, 2), and all its beacons: a wall farther away cannot return a range
    of at most ``reach``, so raycasting against these gives the same ranges."""
    seg = world.segments
    lo, hi = origins.min(axis=0) - reach, origins.max(axis=0) + reach
    keep = np.all((np.maximum(seg[:, :2], seg[:, 2:]) >= lo)
                  & (np.minimum(seg[:, :2], seg[:, 2:]) <= hi), axis=1)
    if keep.all():
        return world
    return World(seg[keep], world.beacons, world.frame_id, world.wall_height)


def _imu(true_twist: F64, plan: RunPlan, cfg: SimulateConfig, rng: np.random.Generator
         ) -> tuple[NDArray[np.int64], F64, F64, F64]:
    """The IMU at its rate: (physics indices, gyro (I, 3) with bias and noise, accelerometer
    (I, 3) with gravity and noise, the yaw integrated from the gyro)."""
    im = cfg.imu
    dt = 1.0 / cfg.physics_rate_hz
    n = len(true_twist)
    imu_every = max(1, int(round(cfg.physics_rate_hz / im.rate_hz)))
    imu_idx = np.arange(0, n, imu_every, dtype=np.int64)
    w_true = true_twist[imu_idx, 1]
    gyro = np.zeros((len(imu_idx), 3))
    gyro[:, 2] = w_true + im.gyro_bias + im.gyro_noise * rng.standard_normal(len(imu_idx))
    v_true = true_twist[:, 0]
    a_fwd = np.gradient(v_true, dt)[imu_idx]
    accel = np.zeros((len(imu_idx), 3))
    accel[:, 0] = a_fwd
    accel[:, 1] = v_true[imu_idx] * w_true
    accel[:, 2] = 9.80665
    accel += im.accel_noise * rng.standard_normal(accel.shape)
    dt_imu = imu_every * dt
    imu_yaw = wrap_angle(plan.start[2] + np.concatenate([[0.0], np.cumsum(gyro[:-1, 2])
                                                         * dt_imu]))
    return imu_idx, gyro, accel, imu_yaw


CLOUD_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "t", "ring"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "<f4", "<u2"],
                        "offsets": [0, 4, 8, 12, 16, 20], "itemsize": 24})


def _lidar_sweeps(world: World, true_pose: F64, cfg: SimulateConfig,
                  rng: np.random.Generator, progress: Progress = no_progress
                  ) -> tuple[list[np.ndarray], NDArray[np.int64]]:
    """Sweeps of a spinning LiDAR; each column is measured at its own time and pose.

    A 3D ray over vertical walls factors into the 2D ray of its azimuth: horizontal range
    r_h to the wall, range r_h / cos(e), hit height z0 + r_h tan(e); rays that leave the
    wall band hit the floor or the ceiling. Points are in the sensor frame of their own
    instant, with ``t`` the offset from the sweep stamp (what deskewing needs).
    """
    lz = cfg.lidar3d
    dt = 1.0 / cfg.physics_rate_hz
    every = max(1, int(round(cfg.physics_rate_hz / lz.rate_hz)))
    idx = np.arange(0, len(true_pose) - every, every, dtype=np.int64)
    col_t = np.arange(lz.azimuth_steps) / lz.azimuth_steps * (every * dt)  # column times
    clouds = []
    with progress("LiDAR sweeps", len(idx)) as tick:
        for i in idx:
            clouds.append(_sweep(world, true_pose, int(i), col_t, cfg, rng))
            tick(1)
    return clouds, idx


def _sweep(world: World, true_pose: F64, i: int, col_t: F64, cfg: SimulateConfig,
           rng: np.random.Generator) -> np.ndarray:
    """One sweep starting at physics step ``i``: the points (CLOUD_DTYPE) of every ring and
    column, each column from the true pose at its own instant ``col_t``."""
    lz = cfg.lidar3d
    dt = 1.0 / cfg.physics_rate_hz
    n = len(true_pose)
    A, Rn = lz.azimuth_steps, lz.rings
    az = -np.pi + 2 * np.pi * np.arange(A) / A
    el = np.linspace(lz.elevation_min, lz.elevation_max, Rn)
    H, z0 = world.wall_height, lz.height
    # true pose at each column's instant (linear between physics steps; yaw unwrapped)
    f = i + col_t / dt
    lo = np.minimum(f.astype(int), n - 2)
    w = (f - lo)[:, None]
    a, b = true_pose[lo], true_pose[lo + 1]
    d = b - a
    d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
    p = a + w * d
    rh, _ = raycast(world, p[:, :2], (p[:, 2] + az)[:, None], 1e9)  # one ray per column
    rh = rh[:, 0][None, :]                          # (1, A) horizontal range to walls
    ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        z_hit = z0 + rh * (se / ce)
        r = np.where((z_hit >= 0) & (z_hit <= H), rh / ce,
                     np.where(se < 0, -z0 / se, (H - z0) / se))
    r = r + lz.sigma * rng.standard_normal(r.shape)
    ok = np.isfinite(r) & (r > 0.1) & (r < lz.range_max)
    pts = np.zeros(int(ok.sum()), CLOUD_DTYPE)
    azg = np.broadcast_to(az[None, :], r.shape)[ok]
    rr = r[ok]
    pts["x"] = rr * np.broadcast_to(ce, r.shape)[ok] * np.cos(azg)
    pts["y"] = rr * np.broadcast_to(ce, r.shape)[ok] * np.sin(azg)
    pts["z"] = rr * np.broadcast_to(se, r.shape)[ok]
    pts["intensity"] = 100.0
    pts["t"] = np.broadcast_to(col_t[None, :], r.shape)[ok]
    pts["ring"] = np.broadcast_to(np.arange(Rn)[:, None], r.shape)[ok]
    return pts


def sim_records(run: SimRun, cfg: SimulateConfig, nominal: RobotProfile) -> list[tuple]:
    """The run as ``(stamp_ns, topic, record or [Transform...], static)`` in time order.

    Odometry starts at the identity of the ``odom`` frame (the robot's start); ground truth
    is the pose of ``base_link`` in the world frame.
    """
    t = run.t_ns
    base = nominal.base_frame
    # static mountings first, latched, at the first stamp
    mounts = [Transform(int(t[0]), base, m.frame_id, np.array([m.x, m.y, m.z]),
                        rpy_to_quat(m.roll, m.pitch, m.yaw), static=True)
              for m in (nominal.laser, nominal.imu)]
    out: list[tuple] = [(int(t[0]), "/tf_static", mounts, True)]
    out += _odometry_records(run, cfg, base)
    out += _truth_records(run, cfg)
    if run.clouds is not None and run.cloud_idx is not None:
        out += _cloud_records(run.t_ns, run.clouds, run.cloud_idx, cfg, base)
    if run.clouds is None:
        out += _scan_records(run, cfg, nominal)
    out += _imu_records(run, cfg, nominal)
    out.sort(key=lambda e: e[0])  # stable: same-stamp messages keep their order
    return out


def _odometry_records(run: SimRun, cfg: SimulateConfig, base: str) -> list[tuple]:
    """Odometry, JointState and odom → base_link at the odometry rate."""
    t = run.t_ns
    out: list[tuple] = []
    odo_every = max(1, int(round(cfg.physics_rate_hz / cfg.odometry_rate_hz)))
    q_odom = yaw_to_quat(run.odom_pose[:, 2])
    cov_twist = np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-3])
    for i in range(0, len(t), odo_every):
        s = int(t[i])
        pos = np.array([run.odom_pose[i, 0], run.odom_pose[i, 1], 0.0])
        out.append((s, cfg.odom_topic, Odometry(
            s, "odom", base, pos, q_odom[i], np.array([run.odom_twist[i, 0], 0.0, 0.0]),
            np.array([0.0, 0.0, run.odom_twist[i, 1]]), twist_covariance=cov_twist), False))
        out.append((s, cfg.joint_topic, WheelEncoders(
            s, float(run.wheel_angle[i, 0]), float(run.wheel_angle[i, 1]),
            float(run.wheel_rate[i, 0]), float(run.wheel_rate[i, 1])), False))
        out.append((s, "/tf", [Transform(s, "odom", base, pos, q_odom[i])], False))
    return out


def _truth_records(run: SimRun, cfg: SimulateConfig) -> list[tuple]:
    """The true pose of base_link in the world frame at the ground-truth rate."""
    t = run.t_ns
    gt_every = max(1, int(round(cfg.physics_rate_hz / cfg.ground_truth_rate_hz)))
    q_true = yaw_to_quat(run.true_pose[:, 2])
    return [(int(t[i]), cfg.ground_truth_topic, GroundTruth(
        int(t[i]), "world", np.array([run.true_pose[i, 0], run.true_pose[i, 1], 0.0]),
        q_true[i]), False) for i in range(0, len(t), gt_every)]


def _cloud_records(t: NDArray[np.int64], clouds: list[np.ndarray], idx: NDArray[np.int64],
                   cfg: SimulateConfig, base: str) -> list[tuple]:
    """The LiDAR's mounting (latched) and its sweeps as PointCloud2."""
    lz3 = cfg.lidar3d
    out: list[tuple] = [(int(t[0]), "/tf_static", [Transform(
        int(t[0]), base, lz3.frame_id, np.array([0.0, 0.0, lz3.height]),
        rpy_to_quat(0.0, 0.0, 0.0), static=True)], True)]
    for k, i in enumerate(idx):
        s = int(t[i])
        out.append((s, cfg.points_topic, PointCloud(s, lz3.frame_id, clouds[k]), False))
    return out


def _scan_records(run: SimRun, cfg: SimulateConfig, nominal: RobotProfile) -> list[tuple]:
    """The planar laser's scans."""
    lz = cfg.laser
    return [(int(run.t_ns[i]), cfg.scan_topic, Scan(
        int(run.t_ns[i]), nominal.laser.frame_id, run.angle_min, run.angle_increment,
        lz.range_min, lz.range_max, run.ranges[k], run.intensities[k]), False)
        for k, i in enumerate(run.scan_idx)]


def _imu_records(run: SimRun, cfg: SimulateConfig, nominal: RobotProfile) -> list[tuple]:
    """The IMU's messages: orientation from the integrated gyro, rates, accelerations."""
    q_imu = yaw_to_quat(run.imu_yaw)
    im = cfg.imu
    ocov = np.diag([1e-6, 1e-6, 1e-3])
    gcov = np.eye(3) * im.gyro_noise ** 2
    acov = np.eye(3) * im.accel_noise ** 2
    return [(int(run.t_ns[i]), cfg.imu_topic, Imu(
        int(run.t_ns[i]), nominal.imu.frame_id, q_imu[k], run.gyro[k], run.accel[k], ocov,
        gcov, acov), False) for k, i in enumerate(run.imu_idx)]


def truth_summary(run: SimRun, plan: RunPlan, cfg: SimulateConfig, nominal: RobotProfile,
                  rng: np.random.Generator) -> dict[str, Any]:
    """truth.yaml's content: true parameters, start, events, final poses, return error."""
    true = TrueRobot.from_errors(nominal, cfg.errors)
    start = np.array(plan.start, float)
    err = _return_error(run, start)
    measured = err + cfg.return_position_noise * rng.standard_normal(2)
    steps = np.diff(run.true_pose[:, :2], axis=0)
    jumps = np.zeros(len(steps), bool)
    if run.kidnap_index is not None:
        jumps[run.kidnap_index - 1] = True
    return {
        "format_version": 1,
        "label": plan.label,
        "controller": plan.controller,
        "direction": plan.label if plan.label in ("cw", "ccw") else None,
        "start_pose": [float(v) for v in start],
        "start_stamp_ns": int(run.t_ns[0]),
        "duration_s": float((run.t_ns[-1] - run.t_ns[0]) * 1e-9),
        "distance_m": float(np.linalg.norm(steps[~jumps], axis=1).sum()),
        "errors": {"E_d": cfg.errors.E_d, "E_b": cfg.errors.E_b, "k_r": cfg.errors.k_r,
                   "k_l": cfg.errors.k_l},
        "true_robot": {"wheel_diameter_left": true.d_left, "wheel_diameter_right": true.d_right,
                       "wheelbase": true.wheelbase},
        "laser": {"sigma": cfg.laser.sigma, "beams": cfg.laser.beams,
                  "range_max": cfg.laser.range_max, "dropout": cfg.laser.dropout},
        "imu": {"gyro_bias": cfg.imu.gyro_bias, "gyro_noise": cfg.imu.gyro_noise},
        "events": _events(run),
        "final_true_pose": [float(v) for v in run.true_pose[-1]],
        "final_odometry_pose": [float(v) for v in run.odom_pose[-1]],
        "return_error": [float(v) for v in err],
        "return_error_measured": [float(v) for v in measured],
    }


def _return_error(run: SimRun, start: F64) -> F64:
    """Borenstein's return error: the true final position in the start frame minus the
    odometry's final position (absolute − odometric)."""
    c, s = math.cos(start[2]), math.sin(start[2])
    d = run.true_pose[-1, :2] - start[:2]
    final_in_start = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    return final_in_start - run.odom_pose[-1, :2]


def _events(run: SimRun) -> list[dict[str, Any]]:
    """The run's events (a kidnapping: when, from where, to where)."""
    if run.kidnap_index is None:
        return []
    k = run.kidnap_index
    return [{"type": "kidnap", "stamp_ns": int(run.t_ns[k]),
             "from": [float(v) for v in run.true_pose[k - 1]],
             "to": [float(v) for v in run.true_pose[k]]}]


# ----------------------------------------------------------------------------------------
# the `loctool simulate` stage: each run one call, the summary of all one StageResult

@dataclass(frozen=True)
class SimulatedRun:
    """One run as its folder holds it: the log's messages in time order (see
    :func:`sim_records`) and truth.yaml's content."""

    records: list[tuple]
    truth: dict[str, Any]


def scenario_plans(sc: Scenario, runs: int = 0) -> list[RunPlan]:
    """The runs to simulate: the scenario's own, or ``runs`` of them taken in turn."""
    plans = list(sc.runs)
    return [plans[i % len(plans)] for i in range(runs)] if runs else plans


def run_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of run ``index`` of a simulation seeded ``seed`` (each run its own
    stream, so one run can be re-made alone)."""
    return np.random.default_rng([seed, index])


def simulated_run(sc: Scenario, index: int, plan: RunPlan, run: SimRun, cfg: SimulateConfig,
                  robot: RobotProfile, rng: np.random.Generator, *, seed: int, fmt: str,
                  log_name: str) -> SimulatedRun:
    """Run ``index`` of the scenario as its folder holds it: the log's messages and the
    truth, which names the scenario, the seed, the log's ``fmt`` and ``log_name`` and the
    nominal profile. ``rng`` is the one :func:`simulate_run` drew from: the tape
    measurement's noise comes next in it."""
    truth = truth_summary(run, plan, cfg, robot, rng)
    truth.update(scenario=sc.name, run=index, seed=[seed, index], format=fmt, log=log_name,
                 nominal_robot=to_plain(robot))
    return SimulatedRun(sim_records(run, cfg, robot), truth)


def simulate_plan(sc: Scenario, index: int, plan: RunPlan, cfg: SimulateConfig,
                  robot: RobotProfile, seed: int, fmt: str, log_name: str,
                  progress: Progress = no_progress) -> SimulatedRun:
    """Run ``index`` of the scenario in one call (what `loctool simulate` does per run)."""
    rng = run_rng(seed, index)
    run = simulate_run(sc.world, plan, cfg, robot, rng, progress=progress)
    return simulated_run(sc, index, plan, run, cfg, robot, rng, seed=seed, fmt=fmt,
                         log_name=log_name)


def simulation_result(sc: Scenario, truths: list[dict[str, Any]], fmt: str) -> StageResult:
    """What `loctool simulate` reports over its runs (their truths): the count, the
    simulated time, the format; the scenario's topological map as topological.yaml."""
    total_s = sum(t["duration_s"] for t in truths)
    notes = [f"run_{t['run']:03d}: {t['duration_s']:.1f} s, {t['distance_m']:.1f} m"
             for t in truths]
    docs = {"topological.yaml": ("", sc.topology)} if sc.topology is not None else {}
    return StageResult({"runs": len(truths), "simulated_time_s": round(total_s, 3),
                        "format": fmt}, f"simulated {len(truths)} run(s) of {sc.name}",
                       documents=docs, notes=notes)
