"""pipeline.geometry against independent yardsticks: SE(2) as 3×3 homogeneous matrices,
rotations and quaternions as scipy builds them, inverses by numpy.linalg."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from loctool.pipeline import geometry as g

ANGLE = st.floats(-20.0, 20.0)
POSE = st.tuples(st.floats(-50, 50), st.floats(-50, 50), ANGLE)


def _T(p) -> np.ndarray:
    """The homogeneous 3×3 matrix of an SE(2) pose."""
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


def _pose(T) -> np.ndarray:
    return np.array([T[0, 2], T[1, 2], np.arctan2(T[1, 0], T[0, 0])])


def _same_pose(a, b, atol=1e-9) -> None:
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
    np.testing.assert_allclose(g.wrap_angle(a[..., 2] - b[..., 2]), 0.0, atol=atol)


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(st.floats(-1e3, 1e3))
def test_wrap_angle_is_in_minus_pi_pi_and_keeps_the_direction(a):
    w = float(g.wrap_angle(a))
    assert -np.pi < w <= np.pi
    assert np.cos(w) == pytest.approx(np.cos(a), abs=1e-9)
    assert np.sin(w) == pytest.approx(np.sin(a), abs=1e-9)


def test_wrap_angle_edges():
    np.testing.assert_array_equal(g.wrap_angle(np.array([np.pi, -np.pi, 0.0, 3 * np.pi])),
                                  [np.pi, np.pi, 0.0, np.pi])
    assert g.wrap_angle(2 * np.pi) == pytest.approx(0.0, abs=1e-15)
    assert g.wrap_angle(0.5) == 0.5 and g.wrap_angle(-0.5) == -0.5
    assert g.wrap_angle(np.pi + 0.25) == pytest.approx(-np.pi + 0.25)


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(st.lists(ANGLE, min_size=1, max_size=5))
def test_yaw_and_quaternion_are_scipys(yaws):
    y = np.array(yaws)
    q = g.yaw_to_quat(y)
    assert q.shape == (len(y), 4)
    want = Rotation.from_euler("z", y[:, None]).as_quat()
    # q and −q are the same rotation
    np.testing.assert_allclose(np.abs(np.sum(q * want, axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.wrap_angle(g.quat_to_yaw(q) - y), 0.0, atol=1e-9)
    assert g.yaw_to_quat(0.3)[2] == pytest.approx(np.sin(0.15))


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(st.floats(-3, 3), st.floats(-1.5, 1.5), st.floats(-3, 3))
def test_rpy_to_quat_is_rz_ry_rx(roll, pitch, yaw):
    q = g.rpy_to_quat(roll, pitch, yaw)
    R = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(POSE, POSE)
def test_compose2_is_the_matrix_product(a, b):
    got = g.compose2(np.array(a), np.array(b))
    _same_pose(got, _pose(_T(a) @ _T(b)))
    assert -np.pi < got[2] <= np.pi
    batch = g.compose2(np.array([a, b]), np.array([b, a]))
    _same_pose(batch[1], _pose(_T(b) @ _T(a)))


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(st.lists(POSE, min_size=1, max_size=8))
def test_chain2_is_the_product_of_the_steps(steps):
    d = np.array(steps)
    got = g.chain2(d)
    T = np.eye(3)
    for k, step in enumerate(d):
        T = T @ _T(step)
        _same_pose(got[k], _pose(T), atol=1e-7)
    assert np.all(np.abs(got[:, 2]) <= np.pi)


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(POSE, st.tuples(st.floats(-1, 1), st.floats(-1, 1), ANGLE))
def test_mounting_is_composition_and_unmount_undoes_it(x, mount):
    x, m = np.array(x), tuple(mount)
    want = _pose(_T(x) @ _T(m))
    _same_pose(g.sensor_poses(x[None], *m)[0], want)
    xs, ys, ths, dxs, dys = g.mount_pose(x, m)
    _same_pose(np.array([xs, ys, ths]), want)
    # the derivatives of the sensor position with respect to the heading
    eps = 1e-6
    hi, lo = g.mount_pose(x + [0, 0, eps], m), g.mount_pose(x - [0, 0, eps], m)
    assert dxs == pytest.approx((hi[0] - lo[0]) / (2 * eps), abs=1e-6)
    assert dys == pytest.approx((hi[1] - lo[1]) / (2 * eps), abs=1e-6)
    _same_pose(g.unmount(want, m), x)


@settings(max_examples=50, deadline=None, derandomize=True, database=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5),
                          st.floats(-3, 3), st.floats(-1.5, 1.5), st.floats(-3, 3)),
                min_size=1, max_size=4))
def test_se3_inverse_and_pose_matrices(rows):
    a = np.array(rows)
    q = Rotation.from_euler("ZYX", a[:, 3:]).as_quat()
    T = g.pose_matrices(a[:, :3], q)
    assert T.shape == (len(a), 4, 4)
    np.testing.assert_allclose(T[:, :3, 3], a[:, :3])
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(T[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(a), 1)))
    np.testing.assert_allclose(g.se3_inv(T), np.linalg.inv(T), atol=1e-9)
    np.testing.assert_allclose(g.pose_matrices(a[0, :3], q[0])[0], T[0])


def test_single_precision_input_gives_double_precision_results():
    """Poses read as float32 (some bags' fields) are computed in float64: the results are
    float64 and equal those of the same values given as float64."""
    a32 = np.array([[1.25, -0.5, 3.0], [0.1, 0.2, -2.9]], np.float32)
    b32 = np.array([[0.3, 0.7, 0.4], [-1.0, 2.0, 3.1]], np.float32)
    a64, b64 = a32.astype(np.float64), b32.astype(np.float64)
    big = a32[:, 2] * np.float32(3)                  # beyond ±π, in float32
    for got, want in ((g.wrap_angle(big), g.wrap_angle(big.astype(np.float64))),
                      (g.yaw_to_quat(a32[:, 2]), g.yaw_to_quat(a64[:, 2])),
                      (g.compose2(a32, b64), g.compose2(a64, b64)),
                      (g.compose2(a64, b32), g.compose2(a64, b64)),
                      (g.sensor_poses(a32, 0.3, -0.1, 0.2), g.sensor_poses(a64, 0.3, -0.1, 0.2)),
                      (g.chain2(b32), g.chain2(b64))):
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, want)
