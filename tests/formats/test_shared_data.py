"""loctool on real public recordings (../shared/data through LOCTOOL_DATA)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from loctool.formats.dataset import load_dataset
from loctool.formats.logs import open_log


def counts(path) -> dict[str, int]:
    return {t: i.count for t, i in open_log(path).topics().items()}


def test_husky_counts_from_index(shared_data):
    c = counts(shared_data / "bags/ros1/husky_robot_localization_test1.bag")
    assert c["/imu/data"] == 11865
    assert c["/husky_velocity_controller/odom"] == 3952
    assert c["/fix"] == 989


def test_info_reports_the_readme_counts(loctool, shared_data):
    r = loctool("info", shared_data / "bags/ros1/husky_robot_localization_test1.bag", "--json")
    assert r.code == 0, r
    rows = {t["topic"]: t for t in json.loads(r.out)["topics"]}
    assert rows["/imu/data"]["count"] == 11865
    assert rows["/husky_velocity_controller/odom"]["count"] == 3952
    assert rows["/imu/data"]["rate_hz"] == pytest.approx(30.0, rel=0.01)


def test_split_mcap_folder_read_as_one_bag(loctool, shared_data):
    folder = shared_data / "bags/ros2/mcap/reindex_test_bags/multiple_files"
    reader = open_log(folder)
    assert len(reader.files) == 3
    n = sum(1 for _ in reader.raw())
    assert n == counts(folder)["/chatter"] == 3177
    r = loctool("info", folder)
    assert r.code == 0 and "metadata rebuilt" in r.out


def test_nav2_mcap(shared_data):
    c = counts(shared_data / "bags/mcap/nav2_turtlebot_sim.mcap")
    assert c == {"/odom": 2639, "/tf": 5422, "/tf_static": 1, "/amcl_pose": 135}
    ds = load_dataset(shared_data / "bags/mcap/nav2_turtlebot_sim.mcap")
    assert len(ds.require("odometry")) == 2639
    assert ds.selected["ground_truth"] == "/amcl_pose"  # the only pose topic
    assert np.all(np.diff(ds.require("odometry").stamps) >= 0)


def test_intel_ingests_13631_scans_in_time_order(shared_data):
    path = shared_data / "carmen/intel.clf.bz2"
    ds = load_dataset(path)
    scans = ds.require("scan")
    assert len(scans) == 13631
    assert np.all(np.diff(scans.stamps) >= 0)
    assert len(ds.require("odometry")) == 26915
    assert any("/scan: 631 time jump(s) backwards" in f for f in ds.info["findings"])
    first = scans.scan(0)
    assert first.ranges.size == 180 and first.angle_increment == pytest.approx(np.pi / 180)


@pytest.mark.parametrize("name, n_scans, n_odom", [
    ("fr079.clf.bz2", 4934, 8951),
    ("mit-csail.clf.bz2", 1988, 1988),          # odometry only inside FLASER
    ("fr-clinic_robotlaser.clf.bz2", 6917, 6917),
    ("laserazosSM3.log", 778, 778),
])
def test_other_carmen_logs(shared_data, name, n_scans, n_odom):
    ds = load_dataset(shared_data / "carmen" / name)
    assert len(ds.require("scan")) == n_scans
    assert len(ds.require("odometry")) == n_odom


def test_laserazos_untimed_lines_warned(shared_data):
    reader = open_log(shared_data / "carmen/laserazosSM3.log")
    assert any("778 line(s) without timestamps" in str(f) for f in reader.findings)
    scan = load_dataset(shared_data / "carmen/laserazosSM3.log").require("scan").scan(0)
    assert scan.ranges.size == 361 and scan.angle_increment == pytest.approx(np.pi / 360)


def test_robotlaser1_carries_its_own_geometry(shared_data):
    scan = load_dataset(shared_data / "carmen/fr-clinic_robotlaser.clf.bz2").require("scan").scan(0)
    assert scan.angle_min == pytest.approx(-1.570796)
    assert scan.angle_increment == pytest.approx(0.017453)
    assert scan.range_max == pytest.approx(81.9)


def _rosbags_tf(path):
    """Every transform of /tf and /tf_static as rosbags' reader decodes it, in stamp order:
    stamps, translations, rotations, child frames."""
    stamps, trans, rots, child = [], [], [], []
    with AnyReader([path]) as r:
        cons = [c for c in r.connections if c.topic in ("/tf", "/tf_static")]
        for c, _, raw in r.messages(connections=cons):
            for x in r.deserialize(raw, c.msgtype).transforms:
                stamps.append(x.header.stamp.sec * 1_000_000_000 + x.header.stamp.nanosec)
                t, q = x.transform.translation, x.transform.rotation
                trans.append((t.x, t.y, t.z))
                rots.append((q.x, q.y, q.z, q.w))
                child.append(x.child_frame_id)
    o = np.argsort(stamps, kind="stable")
    return (np.array(stamps)[o], np.array(trans)[o], np.array(rots)[o],
            np.array(child)[o].tolist())


@pytest.mark.parametrize("rel", ["bags/ros1/evo_tf_example.bag", "bags/ros2/evo_tf_example"])
def test_tf_equals_rosbags_reader(shared_data, rel):
    """The tf stream of the ROS 1 and the ROS 2 recording of evo's example, transform for
    transform, against rosbags' own reader and deserialiser."""
    ds = load_dataset(shared_data / rel)
    tf = ds.streams["tf"]
    stamps, trans, rots, child = _rosbags_tf(shared_data / rel)
    assert len(tf) == len(stamps) > 500
    np.testing.assert_array_equal(tf.stamps, stamps)
    np.testing.assert_array_equal(tf["translation"], trans)
    np.testing.assert_array_equal(tf["rotation"], rots)
    assert [ds.frames[i] for i in tf["child"]] == child


def test_evo_example_ground_truth_chosen_by_name(shared_data):
    ds = load_dataset(shared_data / "bags/ros1/evo_ROS_example.bag")
    assert ds.selected["ground_truth"] == "groundtruth"
    assert len(ds.streams["ORB-SLAM"]) == 8362


def test_old_tf_messages_and_gravity_check(shared_data):
    ds = load_dataset(shared_data / "bags/ros1/husky_gps_data.bag")
    assert len(ds.streams["tf"]) >= 3034
    assert any("acceleration magnitude" in f for f in ds.info["findings"])


def _library_counts(path) -> dict[str, int]:
    """Messages per topic as the format's own library counts them: mcap's summary for an
    MCAP file, rosbags' reader for ROS 1 bags and ROS 2 bag folders."""
    out: dict[str, int] = {}
    if path.suffix == ".mcap":
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
        for cid, n in summary.statistics.channel_message_counts.items():
            topic = summary.channels[cid].topic
            out[topic] = out.get(topic, 0) + n
        return out
    with AnyReader([path]) as r:
        for c in r.connections:
            out[c.topic] = out.get(c.topic, 0) + c.msgcount
    return out


def test_every_shared_bag_reads(loctool, shared_data):
    """Every bag of the shared data: `info` exits 0 without a traceback, and each topic's
    message count is the one mcap's or rosbags' reader gives."""
    paths = [p for p in (shared_data / "bags").rglob("*") if p.suffix in (".bag", ".mcap")
             and "ros2" not in p.parts]
    paths += [p.parent for p in (shared_data / "bags/ros2").rglob("metadata.yaml")]
    assert len(paths) >= 10
    for p in paths:
        r = loctool("info", p)
        assert r.code == 0, (p, r)
        assert "Traceback" not in r.err
        assert counts(p) == _library_counts(p), p
