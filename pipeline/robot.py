"""The robot profile: wheel geometry, odometry error constants and sensor mountings."""

from __future__ import annotations

from dataclasses import dataclass

from .schema import param, section


@dataclass(frozen=True)
class Mount:
    """A sensor's pose in ``base_link`` (REP-103: x forward, y left, z up; ZYX angles)."""

    frame_id: str = param("laser", "frame id of the sensor")
    x: float = param(0.0, "position along base_link x", unit="m")
    y: float = param(0.0, "position along base_link y", unit="m")
    z: float = param(0.0, "position along base_link z", unit="m")
    roll: float = param(0.0, "rotation about x (applied last)", unit="rad")
    pitch: float = param(0.0, "rotation about y", unit="rad")
    yaw: float = param(0.0, "rotation about z (applied first)", unit="rad")


def _laser() -> Mount:
    return Mount(frame_id="laser", x=0.1, z=0.2)


def _imu() -> Mount:
    return Mount(frame_id="imu_link")


@dataclass(frozen=True)
class RobotProfile:
    """A differential-drive robot as the chapter models it (calibration writes a fragment)."""

    wheel_diameter_left: float = param(0.15, "left wheel diameter D_L", unit="m", min=0.0,
                                       min_exclusive=True)
    wheel_diameter_right: float = param(0.15, "right wheel diameter D_R", unit="m", min=0.0,
                                        min_exclusive=True)
    wheelbase: float = param(0.34, "distance b between the wheel contact points", unit="m",
                             min=0.0, min_exclusive=True)
    encoder_ticks_per_rev: int = param(4096, "encoder resolution", unit="ticks/rev", min=1)
    odometry_wheel_diameter: float | None = param(
        None, "the wheel diameter the log's odometry poses or twists were computed with (the "
        "robot's own value; calibrate odometry --reference writes it): they are rescaled to "
        "wheel_diameter_left/right; null: taken as they are", unit="m", min=0.0,
        min_exclusive=True)
    odometry_wheelbase: float | None = param(
        None, "the wheelbase the log's odometry was computed with: its turns are rescaled to "
        "wheelbase; null: taken as they are", unit="m", min=0.0, min_exclusive=True)
    k_r: float = param(1e-5, "non-systematic error constant of the right wheel: "
                       "var(ds_r) = k_r*|ds_r|", unit="m", min=0.0)
    k_l: float = param(1e-5, "non-systematic error constant of the left wheel: "
                       "var(ds_l) = k_l*|ds_l|", unit="m", min=0.0)
    left_wheel_joint: str = param("wheel_left_joint", "JointState name of the left wheel")
    right_wheel_joint: str = param("wheel_right_joint", "JointState name of the right wheel")
    base_frame: str = param("base_link", "frame id of the robot body")
    laser: Mount = section(_laser, "laser mounting, used when the log has no /tf_static for it")
    imu: Mount = section(_imu, "IMU mounting, used when the log has no /tf_static for it")
