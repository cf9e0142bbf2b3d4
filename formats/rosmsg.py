"""Records ⇄ ROS messages (rosbags' typestore classes), for ROS 1 and ROS 2 alike."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from loctool.pipeline.records import (
    GroundTruth,
    Imu,
    Odometry,
    PointCloud,
    Scan,
    Transform,
    WheelEncoders,
)

#: a 3- or 4-vector as given: a sequence of floats or a float array
Vec = Sequence[float] | NDArray[np.float64]


def _time(ts: Any, stamp_ns: int) -> Any:
    T = ts.types["builtin_interfaces/msg/Time"]
    return T(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def _header(ts: Any, stamp_ns: int, frame_id: str, seq: int = 0) -> Any:
    H = ts.types["std_msgs/msg/Header"]
    if "seq" in H.__dataclass_fields__:
        return H(seq=seq, stamp=_time(ts, stamp_ns), frame_id=frame_id)
    return H(stamp=_time(ts, stamp_ns), frame_id=frame_id)


def _vec3(ts: Any, v: Vec) -> Any:
    return ts.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _point(ts: Any, v: Vec) -> Any:
    return ts.types["geometry_msgs/msg/Point"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(ts: Any, q: Vec) -> Any:
    return ts.types["geometry_msgs/msg/Quaternion"](
        x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _pose(ts: Any, p: Vec, q: Vec) -> Any:
    return ts.types["geometry_msgs/msg/Pose"](position=_point(ts, p), orientation=_quat(ts, q))


def scan_msg(ts: Any, r: Scan) -> Any:
    """sensor_msgs/LaserScan."""
    n = r.ranges.size
    return ts.types["sensor_msgs/msg/LaserScan"](
        header=_header(ts, r.stamp_ns, r.frame_id),
        angle_min=float(r.angle_min), angle_max=float(r.angle_min + r.angle_increment * (n - 1)),
        angle_increment=float(r.angle_increment), time_increment=0.0, scan_time=0.0,
        range_min=float(r.range_min), range_max=float(r.range_max),
        ranges=np.asarray(r.ranges, np.float32),
        intensities=np.asarray(r.intensities if r.intensities is not None else [], np.float32))


def odometry_msg(ts: Any, r: Odometry) -> Any:
    """nav_msgs/Odometry."""
    PwC = ts.types["geometry_msgs/msg/PoseWithCovariance"]
    TwC = ts.types["geometry_msgs/msg/TwistWithCovariance"]
    Tw = ts.types["geometry_msgs/msg/Twist"]
    return ts.types["nav_msgs/msg/Odometry"](
        header=_header(ts, r.stamp_ns, r.frame_id), child_frame_id=r.child_frame_id,
        pose=PwC(pose=_pose(ts, r.position, r.orientation),
                 covariance=np.asarray(r.pose_covariance, np.float64).reshape(36)),
        twist=TwC(twist=Tw(linear=_vec3(ts, r.linear), angular=_vec3(ts, r.angular)),
                  covariance=np.asarray(r.twist_covariance, np.float64).reshape(36)))


def joint_state_msg(ts: Any, r: WheelEncoders, left: str, right: str) -> Any:
    """sensor_msgs/JointState with the two wheel joints."""
    return ts.types["sensor_msgs/msg/JointState"](
        header=_header(ts, r.stamp_ns, ""), name=[left, right],
        position=np.array([r.left_position, r.right_position], np.float64),
        velocity=np.array([r.left_velocity, r.right_velocity], np.float64),
        effort=np.zeros(0, np.float64))


def imu_msg(ts: Any, r: Imu) -> Any:
    """sensor_msgs/Imu."""
    return ts.types["sensor_msgs/msg/Imu"](
        header=_header(ts, r.stamp_ns, r.frame_id), orientation=_quat(ts, r.orientation),
        orientation_covariance=np.asarray(r.orientation_covariance, np.float64).reshape(9),
        angular_velocity=_vec3(ts, r.angular_velocity),
        angular_velocity_covariance=np.asarray(r.angular_velocity_covariance,
                                               np.float64).reshape(9),
        linear_acceleration=_vec3(ts, r.linear_acceleration),
        linear_acceleration_covariance=np.asarray(r.linear_acceleration_covariance,
                                                  np.float64).reshape(9))


def tf_msg(ts: Any, transforms: Sequence[Transform]) -> Any:
    """tf2_msgs/TFMessage holding several transforms."""
    TS = ts.types["geometry_msgs/msg/TransformStamped"]
    Tr = ts.types["geometry_msgs/msg/Transform"]
    items = [TS(header=_header(ts, t.stamp_ns, t.parent), child_frame_id=t.child,
                transform=Tr(translation=_vec3(ts, t.translation), rotation=_quat(ts, t.rotation)))
             for t in transforms]
    return ts.types["tf2_msgs/msg/TFMessage"](transforms=items)


def record_msg(ts: Any, rec: Any, left_joint: str = "wheel_left_joint",
               right_joint: str = "wheel_right_joint") -> Any:
    """Any record (or a list of Transforms) as its ROS message."""
    if isinstance(rec, list):
        return tf_msg(ts, rec)
    if isinstance(rec, WheelEncoders):
        return joint_state_msg(ts, rec, left_joint, right_joint)
    for cls, fn in _WRITERS.items():
        if isinstance(rec, cls):
            return fn(ts, rec)
    raise TypeError(f"no ROS message for {type(rec).__name__}")


_NP_TO_PF = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}


def pointcloud2_msg(ts: Any, r: PointCloud) -> Any:
    """sensor_msgs/PointCloud2 (unorganised, little-endian) from a structured array."""
    PF = ts.types["sensor_msgs/msg/PointField"]
    pts = np.ascontiguousarray(r.points)
    dt = pts.dtype
    layout: Mapping[str, Any] = dt.fields or {}
    fields = [PF(name=name, offset=int(layout[name][1]),
                 datatype=_NP_TO_PF[layout[name][0].str.lstrip("<>|=")], count=1)
              for name in dt.names or ()]
    return ts.types["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, r.stamp_ns, r.frame_id), height=1, width=int(pts.size),
        fields=fields, is_bigendian=False, point_step=int(dt.itemsize),
        row_step=int(dt.itemsize * pts.size), data=pts.view(np.uint8).reshape(-1),
        is_dense=True)


def pose_stamped_msg(ts: Any, r: GroundTruth) -> Any:
    """geometry_msgs/PoseStamped."""
    return ts.types["geometry_msgs/msg/PoseStamped"](
        header=_header(ts, r.stamp_ns, r.frame_id), pose=_pose(ts, r.position, r.orientation))


# --------------------------------------------------------------------------------------------
# ROS messages → records (decoding side)

def normalize_msgtype(name: str) -> str:
    """`sensor_msgs/LaserScan` (ROS 1) and `sensor_msgs/msg/LaserScan` alike → the latter."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def stamp_ns(t: Any) -> int:
    """int64 nanoseconds of a builtin_interfaces/Time (ROS 1 and ROS 2)."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def _v3(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _q(q: Any) -> np.ndarray:
    return np.array([q.x, q.y, q.z, q.w], dtype=np.float64)


_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def pointcloud2_dtype(msg: Any) -> np.dtype:
    """Structured dtype of a PointCloud2's points from its `fields` (offsets, counts, endian)."""
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _PF_DTYPES:
            raise ValueError(f"PointField {f.name!r} has unknown datatype {f.datatype}")
        base = endian + _PF_DTYPES[f.datatype]
        names.append(f.name)
        formats.append(base if f.count <= 1 else (base, (f.count,)))
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": msg.point_step})


def pointcloud2_points(msg: Any) -> np.ndarray:
    """The points of a PointCloud2 as a native-endian structured array (no loop per point)."""
    dt = pointcloud2_dtype(msg)
    n = int(msg.height) * int(msg.width)
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    row = int(msg.width) * int(msg.point_step)
    if int(msg.row_step) != row and msg.height > 1:
        data = data[: int(msg.row_step) * int(msg.height)].reshape(msg.height, msg.row_step)
        data = np.ascontiguousarray(data[:, :row]).reshape(-1)
    if data.size < n * msg.point_step:
        raise ValueError(f"PointCloud2 holds {data.size} bytes, its fields say "
                         f"{n * msg.point_step}")
    pts = np.frombuffer(data[: n * msg.point_step].tobytes(), dtype=dt, count=n)
    return pts.astype(pts.dtype.newbyteorder("="), copy=False)


class MissingJoints(ValueError):
    """A JointState without the configured wheel joints."""


_StampOf = Callable[[Any], int]  # a message header → the record's stamp (ns)


def convert(msgtype: str, msg: Any, log_ns: int, use_log_time: bool, static: bool = False,
            left_joint: str = "", right_joint: str = "") -> Any:
    """A decoded ROS message as a record (or a list of Transforms); None if not a stream type.

    Raises ValueError when the message cannot stand for its record (e.g. missing joints).
    """
    to_record = _RECORDS.get(msgtype)
    if to_record is None:
        return None

    def stamp(h: Any) -> int:
        return log_ns if use_log_time else stamp_ns(h.stamp)

    return to_record(msg, stamp, static, (left_joint, right_joint))


def _scan(msg: Any, stamp: _StampOf, static: bool, joints: tuple[str, str]) -> Scan:
    inten = np.asarray(msg.intensities, np.float32)
    ranges = np.asarray(msg.ranges, np.float32)
    return Scan(stamp(msg.header), msg.header.frame_id, float(msg.angle_min),
                float(msg.angle_increment), float(msg.range_min), float(msg.range_max),
                ranges, inten if inten.size == ranges.size else None)


def _odometry(msg: Any, stamp: _StampOf, static: bool, joints: tuple[str, str]) -> Odometry:
    return Odometry(stamp(msg.header), msg.header.frame_id, msg.child_frame_id,
                    _v3(msg.pose.pose.position), _q(msg.pose.pose.orientation),
                    _v3(msg.twist.twist.linear), _v3(msg.twist.twist.angular),
                    np.asarray(msg.pose.covariance, np.float64).reshape(6, 6),
                    np.asarray(msg.twist.covariance, np.float64).reshape(6, 6))


def _imu(msg: Any, stamp: _StampOf, static: bool, joints: tuple[str, str]) -> Imu:
    return Imu(stamp(msg.header), msg.header.frame_id, _q(msg.orientation),
               _v3(msg.angular_velocity), _v3(msg.linear_acceleration),
               np.asarray(msg.orientation_covariance, np.float64).reshape(3, 3),
               np.asarray(msg.angular_velocity_covariance, np.float64).reshape(3, 3),
               np.asarray(msg.linear_acceleration_covariance, np.float64).reshape(3, 3))


def _wheels(msg: Any, stamp: _StampOf, static: bool, joints: tuple[str, str]
            ) -> WheelEncoders:
    names = list(msg.name)
    if joints[0] not in names or joints[1] not in names:
        raise MissingJoints(f"joints {joints[0]!r}/{joints[1]!r} not in {names}")
    il, ir = names.index(joints[0]), names.index(joints[1])
    vel = np.asarray(msg.velocity, np.float64)
    return WheelEncoders(stamp(msg.header), float(msg.position[il]), float(msg.position[ir]),
                         float(vel[il]) if vel.size == len(names) else float("nan"),
                         float(vel[ir]) if vel.size == len(names) else float("nan"))


def _tf(msg: Any, stamp: _StampOf, static: bool, joints: tuple[str, str]) -> list[Transform]:
    return [Transform(stamp(t.header), t.header.frame_id.lstrip("/"),
                      t.child_frame_id.lstrip("/"), _v3(t.transform.translation),
                      _q(t.transform.rotation), static) for t in msg.transforms]


def _pose_stamped(msg: Any, stamp: _StampOf, static: bool, joints: tuple[str, str]
                  ) -> GroundTruth:
    return GroundTruth(stamp(msg.header), msg.header.frame_id, _v3(msg.pose.position),
                       _q(msg.pose.orientation))


def _pose_with_covariance(msg: Any, stamp: _StampOf, static: bool, joints: tuple[str, str]
                          ) -> GroundTruth:
    return GroundTruth(stamp(msg.header), msg.header.frame_id, _v3(msg.pose.pose.position),
                       _q(msg.pose.pose.orientation),
                       np.asarray(msg.pose.covariance, np.float64).reshape(6, 6))


def _pointcloud(msg: Any, stamp: _StampOf, static: bool, joints: tuple[str, str]
                ) -> PointCloud:
    return PointCloud(stamp(msg.header), msg.header.frame_id, pointcloud2_points(msg))


#: the record each message type of a stream becomes
_RECORDS: dict[str, Callable[[Any, _StampOf, bool, tuple[str, str]], Any]] = {
    "sensor_msgs/msg/LaserScan": _scan,
    "nav_msgs/msg/Odometry": _odometry,
    "sensor_msgs/msg/Imu": _imu,
    "sensor_msgs/msg/JointState": _wheels,
    "tf2_msgs/msg/TFMessage": _tf,
    "tf/msg/tfMessage": _tf,
    "geometry_msgs/msg/PoseStamped": _pose_stamped,
    "geometry_msgs/msg/PoseWithCovarianceStamped": _pose_with_covariance,
    "sensor_msgs/msg/PointCloud2": _pointcloud,
}
#: the message types loctool turns into records (the others are skipped and counted)
RECORD_TYPES = frozenset(_RECORDS)


_WRITERS: dict[type, Callable[[Any, Any], Any]] = {
    Scan: scan_msg, Odometry: odometry_msg, Imu: imu_msg, GroundTruth: pose_stamped_msg,
    PointCloud: pointcloud2_msg}
