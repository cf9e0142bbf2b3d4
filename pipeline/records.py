"""Frozen records every log reader yields, and the batched streams built from them.

Stamps are int64 nanoseconds; positions in metres, angles in radians, quaternions in
(x, y, z, w) order (ROS). Arrays are numpy; a record never holds a Python list of numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I64 = NDArray[np.int64]

_ZERO6 = np.zeros((6, 6))


@dataclass(frozen=True)
class Scan:
    """A planar laser scan (sensor_msgs/LaserScan); NaN/inf ranges are invalid beams."""

    stamp_ns: int
    frame_id: str
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: F32
    intensities: F32 | None = None

    @property
    def angles(self) -> F64:
        """Beam angles in the sensor frame (rad)."""
        return self.angle_min + self.angle_increment * np.arange(self.ranges.size,
                                                                 dtype=np.float64)

    @property
    def valid(self) -> NDArray[np.bool_]:
        """Beams with a finite range inside [range_min, range_max]."""
        r = self.ranges
        with np.errstate(invalid="ignore"):
            return np.isfinite(r) & (r >= self.range_min) & (r <= self.range_max)


@dataclass(frozen=True)
class PointCloud:
    """A 3D point cloud (sensor_msgs/PointCloud2) as a structured array with x, y, z."""

    stamp_ns: int
    frame_id: str
    points: np.ndarray  # structured, fields at least x, y, z

    @property
    def xyz(self) -> F64:
        """The points as an (N, 3) float64 array."""
        p = self.points
        return np.stack([p["x"], p["y"], p["z"]], axis=-1).astype(np.float64)


@dataclass(frozen=True)
class Odometry:
    """nav_msgs/Odometry: pose of child in frame, twist in child (body) frame."""

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    position: F64
    orientation: F64
    linear: F64
    angular: F64
    pose_covariance: F64 = field(default_factory=lambda: _ZERO6.copy())
    twist_covariance: F64 = field(default_factory=lambda: _ZERO6.copy())


@dataclass(frozen=True)
class WheelEncoders:
    """Left/right wheel joint positions (rad) and velocities (rad/s) from a JointState."""

    stamp_ns: int
    left_position: float
    right_position: float
    left_velocity: float = float("nan")
    right_velocity: float = float("nan")


@dataclass(frozen=True)
class Imu:
    """sensor_msgs/Imu; orientation is NaN when the message says it has none (cov[0] = -1)."""

    stamp_ns: int
    frame_id: str
    orientation: F64
    angular_velocity: F64
    linear_acceleration: F64
    orientation_covariance: F64 = field(default_factory=lambda: np.zeros((3, 3)))
    angular_velocity_covariance: F64 = field(default_factory=lambda: np.zeros((3, 3)))
    linear_acceleration_covariance: F64 = field(default_factory=lambda: np.zeros((3, 3)))


@dataclass(frozen=True)
class Transform:
    """One tf edge: the pose of ``child`` in ``parent``."""

    stamp_ns: int
    parent: str
    child: str
    translation: F64
    rotation: F64
    static: bool = False


@dataclass(frozen=True)
class GroundTruth:
    """A reference pose of the robot (PoseStamped, PoseWithCovarianceStamped, Odometry)."""

    stamp_ns: int
    frame_id: str
    position: F64
    orientation: F64
    covariance: F64 | None = None


Record = Scan | PointCloud | Odometry | WheelEncoders | Imu | Transform | GroundTruth

#: Record kind names, as used in stream names, topic overrides and manifests.
KINDS: dict[type, str] = {
    Scan: "scan",
    PointCloud: "pointcloud",
    Odometry: "odometry",
    WheelEncoders: "wheels",
    Imu: "imu",
    Transform: "tf",
    GroundTruth: "ground_truth",
}
