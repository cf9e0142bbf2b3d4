"""SE(2)/SO(3) helpers over batched numpy arrays (angles in rad, quaternions x, y, z, w)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]


def wrap_angle(a: F64 | float) -> F64:
    """Angles wrapped to (-pi, pi]."""
    w = np.remainder(np.asarray(a, dtype=np.float64) + np.pi, 2 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def yaw_to_quat(yaw: F64 | float) -> F64:
    """(N, 4) quaternions (x, y, z, w) of rotations about z."""
    y = np.asarray(yaw, dtype=np.float64)
    q = np.zeros(y.shape + (4,))
    q[..., 2] = np.sin(y / 2)
    q[..., 3] = np.cos(y / 2)
    return q


def quat_to_yaw(q: F64) -> F64:
    """Yaw (rad) of quaternions (x, y, z, w), (4,) or (N, 4): the first ZYX Euler angle, as
    scipy computes it (the one definition every stage uses; it normalises the quaternion)."""
    return np.asarray(Rotation.from_quat(np.asarray(q, np.float64)).as_euler("ZYX")[..., 0],
                      np.float64)


def rpy_to_quat(roll: float, pitch: float, yaw: float) -> F64:
    """Quaternion (x, y, z, w) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ])


def compose2(a: F64, b: F64) -> F64:
    """a ⊕ b for (…, 3) SE(2) poses (x, y, theta)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([
        a[..., 0] + c * b[..., 0] - s * b[..., 1],
        a[..., 1] + s * b[..., 0] + c * b[..., 1],
        wrap_angle(a[..., 2] + b[..., 2]),
    ], axis=-1)


def sensor_poses(base: F64, mount_x: float, mount_y: float, mount_yaw: float) -> F64:
    """(N, 3) sensor poses from (N, 3) base poses and the sensor's planar mounting."""
    b = np.asarray(base, dtype=np.float64)
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    return np.stack([b[:, 0] + c * mount_x - s * mount_y, b[:, 1] + s * mount_x + c * mount_y,
                     b[:, 2] + mount_yaw], axis=1)


def mount_pose(x: F64, mount: tuple[float, float, float]) -> tuple[float, float, float,
                                                                    float, float]:
    """Sensor pose (x_s, y_s, θ_s) of robot pose ``x`` and the derivatives ∂x_s/∂θ, ∂y_s/∂θ."""
    mx, my, mth = mount
    c, s = float(np.cos(x[2])), float(np.sin(x[2]))
    return (x[0] + c * mx - s * my, x[1] + s * mx + c * my, x[2] + mth,
            -s * mx - c * my, c * mx - s * my)


def unmount(sensor: F64, mount: tuple[float, float, float]) -> F64:
    """The robot pose(s) (…, 3) whose sensor sits at ``sensor`` (…, 3) (x, y, θ): the
    mounting undone."""
    sensor = np.asarray(sensor, dtype=np.float64)
    mx, my, mth = mount
    th = wrap_angle(sensor[..., 2] - mth)
    c, s = np.cos(th), np.sin(th)
    return np.stack([sensor[..., 0] - (c * mx - s * my), sensor[..., 1] - (s * mx + c * my),
                     th], axis=-1)


def chain2(deltas: F64) -> F64:
    """The poses reached by composing (S, 3) relative motions from the origin: pose k =
    delta_0 ⊕ … ⊕ delta_k, vectorised (headings by cumulative sum, positions by the
    cumulative sum of each step rotated into the heading before it)."""
    d = np.asarray(deltas, float)
    th = np.cumsum(d[:, 2])
    prev = np.concatenate([[0.0], th[:-1]])
    c, s = np.cos(prev), np.sin(prev)
    x = np.cumsum(c * d[:, 0] - s * d[:, 1])
    y = np.cumsum(s * d[:, 0] + c * d[:, 1])
    return np.column_stack([x, y, wrap_angle(th)])


def se3_inv(T: F64) -> F64:
    """Inverse of (…, 4, 4) rigid transforms by the transpose of their rotation (as evo
    does; exact for rotations, and what evaluation tools compare against)."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def pose_matrices(pos: F64, quat_xyzw: F64) -> F64:
    """(N, 4, 4) rigid transforms from positions (N, 3) and quaternions x, y, z, w."""
    pos = np.asarray(pos, float).reshape(-1, 3)
    T = np.tile(np.eye(4), (len(pos), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(np.asarray(quat_xyzw, float).reshape(-1, 4)).as_matrix()
    T[:, :3, 3] = pos
    return T
