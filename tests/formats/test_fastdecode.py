"""The batched structured-dtype decoder gives exactly what rosbags' deserialiser gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from loctool.formats.cdrview import LayoutError, layout_of, view_batch
from loctool.formats.dataset import ingest_log, read_dataset
from loctool.formats.logs import ReadOptions
from tests.logs_helpers import simulate


def assert_same_datasets(path: Path, tmp_path: Path) -> int:
    fast, slow = tmp_path / "fast", tmp_path / "slow"
    fast.mkdir()
    slow.mkdir()
    a = ingest_log(path, fast, ReadOptions(), fast=True)
    b = ingest_log(path, slow, ReadOptions(), fast=False)
    assert a.manifest["streams"].keys() == b.manifest["streams"].keys()
    assert a.manifest["frames"] == b.manifest["frames"]
    da, db = read_dataset(fast), read_dataset(slow)
    n = 0
    for topic, sa in da.streams.items():
        sb = db.streams[topic]
        assert (sa.frame_id, sa.child_frame_id) == (sb.frame_id, sb.child_frame_id), topic
        np.testing.assert_array_equal(sa.stamps, sb.stamps, err_msg=topic)
        np.testing.assert_array_equal(sa.log_stamps, sb.log_stamps, err_msg=topic)
        assert sa.columns.keys() == sb.columns.keys(), topic
        for name in sa.columns:
            np.testing.assert_array_equal(sa[name], sb[name], err_msg=f"{topic} {name}")
            assert sa[name].dtype == sb[name].dtype, (topic, name)
        n += len(sa)
    return n


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2"])
def test_generated_logs(tmp_path, fmt):
    path = simulate(tmp_path, fmt)
    assert assert_same_datasets(path, tmp_path) > 1000


@pytest.mark.parametrize("rel", [
    "bags/ros1/husky_robot_localization_test1.bag",   # Imu, Odometry (ROS 1)
    "bags/mcap/nav2_turtlebot_sim.mcap",              # Odometry, TFMessage, PoseWithCov (CDR)
    "bags/ros1/evo_ROS_example.bag",                  # PoseStamped
    "bags/ros2/evo_tf_example",                       # tf in a sqlite3 rosbag2
    "bags/ros1/husky_gps_data.bag",                   # old tf/tfMessage, JointState, Imu
    "bags/ros1/ardrone_imu.bag",
])
def test_real_logs(shared_data, tmp_path, rel):
    assert assert_same_datasets(shared_data / rel, tmp_path) > 100


def test_layout_rejects_what_it_cannot_lay_out():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    msg = ts.types["std_msgs/msg/String"](data="abc")
    raw = bytes(ts.serialize_cdr(msg, "std_msgs/msg/String"))
    lay = layout_of(ts, "std_msgs/msg/String", raw, cdr=True)
    other = bytes(ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="abd"),
                                   "std_msgs/msg/String"))
    rows, ok = view_batch(lay, [raw, other])
    assert ok.tolist() == [True, False]  # same length, different string: not the sample's
    with pytest.raises(LayoutError):
        layout_of(ts, "std_msgs/msg/String", raw[:6], cdr=True)
    big_endian = b"\x00\x00" + raw[2:]
    with pytest.raises(LayoutError):
        layout_of(ts, "std_msgs/msg/String", big_endian, cdr=True)
