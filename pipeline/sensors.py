"""What every stage asks of a dataset's sensors: mountings, the motion between the scans, and
the ground truth at given stamps (one rule each, shared by odometry, localize and build-map).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .errors import DataError
from .geometry import pose_matrices, quat_to_yaw, rpy_to_quat, se3_inv
from .lines import LinesConfig
from .odometry import Increments, motion_increments, motion_source, relative_motion
from .robot import Mount, RobotProfile
from .streams import Dataset, MountChoice, Stream, TfBuffer, interpolate_poses, sensor_mount

F64 = NDArray[np.float64]
log = logging.getLogger("loctool")


def mount_of(ds: Dataset, robot: RobotProfile, mount: Mount, frame: str) -> MountChoice:
    """A sensor's mounting in base_link: /tf_static first, then the robot profile (logged)."""
    tf = TfBuffer(ds.streams.get("tf"), ds.frames)
    m = sensor_mount(tf, robot.base_frame, frame or mount.frame_id, (mount.x, mount.y, mount.z),
                     rpy_to_quat(mount.roll, mount.pitch, mount.yaw))
    log.info("mounting of %s: from %s (t=%s, q=%s)", frame or mount.frame_id, m.source,
             np.round(m.translation, 4).tolist(), np.round(m.rotation, 4).tolist())
    return m


def planar_mount(ds: Dataset, robot: RobotProfile, scans: Stream) -> tuple[float, float, float]:
    """The laser's planar mounting (x, y, yaw) in base_link."""
    m = mount_of(ds, robot, robot.laser, scans.frame_id)
    return (float(m.translation[0]), float(m.translation[1]),
            float(quat_to_yaw(m.rotation)))


def lidar_mount(ds: Dataset, robot: RobotProfile, frame: str) -> F64:
    """T_base_lidar (4 × 4) from /tf_static, else the identity (with a warning)."""
    tf = TfBuffer(ds.streams.get("tf"), ds.frames)
    m = tf.lookup_static(robot.base_frame, frame) if frame else None
    if m is None:
        log.warning("no static transform %s -> %s in the log: the LiDAR is taken to be at "
                    "base_link", robot.base_frame, frame or "(no frame id)")
        return np.eye(4)
    log.info("mounting of %s: t=%s", frame, np.round(m[0], 4).tolist())
    return pose_matrices(m[0], m[1])[0]


@dataclass(frozen=True)
class ScanMotion:
    """The scans a filter or SLAM can use — those inside the motion's time range — and the
    odometry between them: ``index`` into the scan stream, their ``stamps``, ``deltas``
    (S, 3) the motion from the previous scan in its frame (row 0 zero) with covariances
    ``delta_covs`` (S, 3, 3), and the motion ``increments`` themselves."""

    scans: Stream
    index: NDArray[np.int64]
    stamps: NDArray[np.int64]
    deltas: F64
    delta_covs: F64
    increments: Increments


def motion_increments_of(ds: Dataset, robot: RobotProfile, source: str = "auto"
                         ) -> Increments:
    """The log's motion by the one rule (:func:`loctool.pipeline.odometry.motion_source`)."""
    chosen = motion_source(ds, source)
    log.info("motion from %s", chosen)
    return motion_increments(ds, robot, chosen)


#: the logs already warned about running on the built-in profile (one line per log)
_WARNED: set[str] = set()


def check_profile(ds: Dataset, robot: RobotProfile, lines: LinesConfig | None = None) -> None:
    """One warning line when a log loctool did not simulate runs on the built-in robot
    profile (made for the simulator), naming the defaults it applies: the odometry's error
    constants and geometry, the laser's mounting where the log has none, and σ_ρ when the
    stage uses ``lines`` with its default."""
    if ds.info.get("simulated", True) or ds.source in _WARNED:
        return
    used = []
    if robot == RobotProfile():
        lm = robot.laser
        used += [f"k_r = k_l = {robot.k_r:g} m", f"wheelbase {robot.wheelbase:g} m",
                 f"the laser at ({lm.x:g}, {lm.y:g}, {lm.z:g}) m unless the log's /tf_static "
                 "places it"]
        if ds.get("imu") is not None:
            used.append("the IMU mounted as base_link unless /tf_static says otherwise")
    if lines is not None and lines.sigma_range == LinesConfig().sigma_range:
        used.append(f"σ_ρ = {lines.sigma_range * 100:g} cm (lines.sigma_range)")
    if used:
        _WARNED.add(ds.source)
        log.warning("%s runs on the built-in defaults, made for loctool's simulator: %s; fit "
                    "a profile with `loctool calibrate odometry LOG --reference TRAJ.tum` or "
                    "pass one (configs/examples/) with --config", ds.source, ", ".join(used))


def scan_motion(ds: Dataset, robot: RobotProfile, source: str = "auto") -> ScanMotion:
    """The scans inside the motion's time range and the odometry between them; scans
    outside it cannot be predicted to and are left out (with a warning)."""
    check_profile(ds, robot)
    scans = ds.require("scan")
    stamps = np.asarray(scans.stamps)
    inc = motion_increments_of(ds, robot, source)
    inside = (stamps >= inc.stamps[0]) & (stamps <= inc.stamps[-1])
    if (~inside).any():
        log.warning("%d scan(s) outside the odometry's time range are not localized",
                    int((~inside).sum()))
    if inside.sum() < 2:
        raise DataError(f"{ds.source}: fewer than two scans inside the odometry's time range")
    deltas, covs = relative_motion(inc, stamps[inside])
    return ScanMotion(scans, np.nonzero(inside)[0], stamps[inside], deltas, covs, inc)


def truth_at(ds: Dataset, stamps: NDArray[np.int64]) -> F64 | None:
    """The ground truth's planar poses (S, 3) x, y, θ at the stamps, or None without one."""
    gt = ds.get("ground_truth")
    if gt is None or len(gt) < 2:
        return None
    a = interpolate_poses(np.asarray(gt.stamps), np.asarray(gt["position"]),
                          np.asarray(gt["orientation"]), stamps, 10**9)
    yaw = quat_to_yaw(a.orientation)
    return np.column_stack([a.position[:, :2], yaw])


def truth_base_poses(ds: Dataset, stamps: NDArray[np.int64]) -> F64 | None:
    """The ground truth at the stamps as 4 × 4 base_link poses relative to its first (the
    map frame of a 3D map), or None without ground truth."""
    gt = ds.get("ground_truth")
    if gt is None or len(gt) < 2:
        return None
    a = interpolate_poses(np.asarray(gt.stamps), np.asarray(gt["position"]),
                          np.asarray(gt["orientation"]), stamps, 10**9)
    T = pose_matrices(a.position, a.orientation)
    return se3_inv(T[0]) @ T
