"""Time association, tf lookups, stamp clean-up and topic selection."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from loctool.pipeline.errors import DataError
from loctool.pipeline.geometry import yaw_to_quat
from loctool.pipeline.ingest import Topics, clean_stamps, select_topics
from loctool.pipeline.streams import Stream, TfBuffer, interpolate_poses, sensor_mount


def test_interpolation_linear_and_slerp():
    stamps = np.array([0, 1_000_000_000], np.int64)
    pos = np.array([[0.0, 0, 0], [2.0, 4, 0]])
    quat = yaw_to_quat(np.array([0.0, np.pi / 2]))
    a = interpolate_poses(stamps, pos, quat, np.array([250_000_000]), 2_000_000_000)
    np.testing.assert_allclose(a.position, [[0.5, 1.0, 0.0]])
    np.testing.assert_allclose(Rotation.from_quat(a.orientation).as_euler("zyx")[0, 0],
                               np.pi / 8)
    assert a.valid.all()


def test_interpolation_flags_outside_and_gaps():
    stamps = np.array([0, 10, 20, 1000], np.int64)
    pos = np.arange(12, dtype=float).reshape(4, 3)
    quat = np.tile([0, 0, 0, 1.0], (4, 1))
    a = interpolate_poses(stamps, pos, quat, np.array([-5, 5, 20, 500, 1001]), max_gap_ns=50)
    assert a.valid.tolist() == [False, True, True, False, False]
    assert a.outside == 2 and a.across_gap == 1


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(0, 10_000), min_size=2, max_size=50))
def test_clean_stamps_sorts_and_counts(values):
    stamps = np.array(values, np.int64)
    c = clean_stamps(stamps, keys=stamps * 7)  # same stamp and payload: duplicates
    kept = stamps[c.order]
    assert np.all(np.diff(kept) > 0)
    assert set(kept.tolist()) == set(values)
    assert c.duplicates == len(values) - len(set(values))
    assert c.out_of_order == int(np.count_nonzero(np.diff(stamps) < 0))


def test_clean_stamps_keeps_distinct_records_at_one_stamp():
    c = clean_stamps(np.array([5, 5, 5, 3]), keys=np.array([1, 2, 1, 9]))
    assert c.order.tolist() == [3, 0, 1] and c.duplicates == 1 and c.out_of_order == 1


def _tf(edges):
    frames = sorted({f for e in edges for f in e[:2]})
    idx = {f: i for i, f in enumerate(frames)}
    cols = {"parent": np.array([idx[e[0]] for e in edges], np.int32),
            "child": np.array([idx[e[1]] for e in edges], np.int32),
            "translation": np.array([e[2] for e in edges], float),
            "rotation": np.array([e[3] for e in edges], float),
            "static": np.array([e[4] for e in edges], bool)}
    stamps = np.array([e[5] for e in edges], np.int64)
    return TfBuffer(Stream("tf", "tf", "", "", "", stamps, cols), tuple(frames))


def test_tf_static_chain_and_dynamic_interpolation():
    """A tilted static mount under a turning dynamic edge: the composed pose at mid-edge is
    scipy's composition (translation by hand, rotation up to the quaternion's sign), and
    the inverse lookup is its inverse."""
    q0 = [0, 0, 0, 1.0]
    mount = Rotation.from_euler("xyz", [0.2, -0.3, np.pi / 2])   # roll and pitch: order counts
    edges = [("base_link", "laser", [0.1, 0, 0.2], list(mount.as_quat()), True, 0),
             ("odom", "base_link", [0.0, 0, 0], q0, False, 0),
             ("odom", "base_link", [1.0, 0, 0], list(yaw_to_quat(np.pi / 2)), False,
              1_000_000_000)]
    tf = _tf(edges)
    t, q = tf.lookup_static("base_link", "laser")
    np.testing.assert_allclose(t, [0.1, 0, 0.2])
    assert abs(np.dot(q, mount.as_quat())) == pytest.approx(1.0, abs=1e-12)
    t, q = tf.lookup_static("laser", "base_link")  # inverse edge
    np.testing.assert_allclose(Rotation.from_quat(q).apply([0.1, 0, 0.2]) + t, 0, atol=1e-12)
    assert abs(np.dot(q, mount.inv().as_quat())) == pytest.approx(1.0, abs=1e-12)
    tr, qq, ok = tf.lookup("odom", "laser", np.array([500_000_000, 2_000_000_000]),
                           max_gap_ns=2_000_000_000)
    # at 0.5 s base_link is at (0.5, 0, 0) turned by 45°: the mount's (0.1, 0, 0.2) turns too
    c = np.cos(np.pi / 4)
    np.testing.assert_allclose(tr[0], [0.5 + 0.1 * c, 0.1 * c, 0.2], atol=1e-12)
    want = Rotation.from_euler("z", np.pi / 4) * mount
    assert abs(np.dot(qq[0], want.as_quat())) == pytest.approx(1.0, abs=1e-12)
    assert Rotation.from_quat(qq[0]).approx_equal(want, atol=1e-12)
    assert ok.tolist() == [True, False]
    tr, qq, ok = tf.lookup("laser", "odom", np.array([500_000_000]), max_gap_ns=2_000_000_000)
    np.testing.assert_allclose(tr[0], -want.inv().apply([0.5 + 0.1 * c, 0.1 * c, 0.2]),
                               atol=1e-12)
    assert abs(np.dot(qq[0], want.inv().as_quat())) == pytest.approx(1.0, abs=1e-12)
    assert ok.tolist() == [True]
    with pytest.raises(DataError, match="no path"):
        tf.lookup("odom", "camera", np.array([0]))
    m = sensor_mount(tf, "base_link", "laser", (9, 9, 9), np.array(q0))
    assert m.source == "tf_static" and m.translation[0] == pytest.approx(0.1)
    m = sensor_mount(tf, "base_link", "imu_link", (0.0, -0.3, 0.52), np.array(q0))
    assert m.source == "robot profile" and m.translation[1] == pytest.approx(-0.3)


def test_topic_selection_rule():
    topics = {"/odom": ("nav_msgs/msg/Odometry", 100), "/wheel_odom_raw": (
        "nav_msgs/msg/Odometry", 500), "/ground_truth": ("nav_msgs/msg/Odometry", 100),
        "/scan": ("sensor_msgs/msg/LaserScan", 10), "/scan_filtered": (
        "sensor_msgs/msg/LaserScan", 10), "/front": ("sensor_msgs/msg/LaserScan", 50)}
    sel, kinds = select_topics(topics, Topics())
    assert sel["ground_truth"] == "/ground_truth"      # Odometry named like ground truth
    assert sel["odometry"] == "/wheel_odom_raw"        # hint 'odom', then most messages
    assert sel["scan"] == "/scan"                      # hint, then count, then name
    sel, _ = select_topics(topics, Topics(scan="/front", ground_truth="/odom"))
    assert sel["scan"] == "/front" and sel["ground_truth"] == "/odom"
    assert sel["odometry"] == "/wheel_odom_raw"
    with pytest.raises(DataError, match="topic '/scan' has type sensor_msgs/msg/LaserScan"):
        select_topics(topics, Topics(imu="/scan"))
