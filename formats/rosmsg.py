"""Records ⇄ ROS messages (rosbags' typestore classes), for ROS 1 and ROS 2 alike."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from loctool.pipeline.records import GroundTruth, Imu, Odometry, Scan, Transform, WheelEncoders


def _time(ts: Any, stamp_ns: int) -> Any:
    T = ts.types["builtin_interfaces/msg/Time"]
    return T(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def _header(ts: Any, stamp_ns: int, frame_id: str, seq: int = 0) -> Any:
    H = ts.types["std_msgs/msg/Header"]
    if "seq" in H.__dataclass_fields__:
        return H(seq=seq, stamp=_time(ts, stamp_ns), frame_id=frame_id)
    return H(stamp=_time(ts, stamp_ns), frame_id=frame_id)


def _vec3(ts: Any, v: Sequence[float]) -> Any:
    return ts.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _point(ts: Any, v: Sequence[float]) -> Any:
    return ts.types["geometry_msgs/msg/Point"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(ts: Any, q: Sequence[float]) -> Any:
    return ts.types["geometry_msgs/msg/Quaternion"](
        x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _pose(ts: Any, p: Sequence[float], q: Sequence[float]) -> Any:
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


def pose_stamped_msg(ts: Any, r: GroundTruth) -> Any:
    """geometry_msgs/PoseStamped."""
    return ts.types["geometry_msgs/msg/PoseStamped"](
        header=_header(ts, r.stamp_ns, r.frame_id), pose=_pose(ts, r.position, r.orientation))
