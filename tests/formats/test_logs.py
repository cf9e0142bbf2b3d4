"""Readers, ingest and info on logs written with the libraries' own writers."""

from __future__ import annotations

import bz2
import contextlib
import dataclasses
import gzip
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer
from rosbags.rosbag1 import Reader as Ros1BagReader
from rosbags.rosbag1 import Writer as Ros1BagWriter
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2BagWriter
from rosbags.typesys import Stores, get_typestore

from loctool.cli.main import run
from loctool.formats.config import load_config
from loctool.formats.dataset import (
    LogReport,
    ingest_log,
    load_dataset,
    log_report,
    read_string_topic,
)
from loctool.formats.logs import READERS, ReadOptions, log_kind, open_log
from loctool.formats.logwriter import LogWriter
from loctool.formats.rosmsg import odometry_msg, scan_msg
from loctool.formats.trajectory import read_tum, write_tum
from loctool.formats.worldio import load_scenario
from loctool.pipeline.errors import DataError, FormatError
from loctool.pipeline.ingest import IngestConfig, Topics
from loctool.pipeline.records import (
    GroundTruth,
    Imu,
    Odometry,
    PointCloud,
    Scan,
    Transform,
    WheelEncoders,
)
from loctool.pipeline.simulate import CLOUD_DTYPE, sim_records, simulate_run
from loctool.pipeline.stages import SimulateStage
from tests.logs_helpers import (
    SMALL,
    contract_records,
    simulate,
    tiny_scenario,
    write_carmen,
    write_contract_logs,
)

FORMATS = ["mcap", "ros1", "ros2", "ros2-mcap"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("logs")
    return {fmt: simulate(folder, fmt) for fmt in FORMATS} | {"folder": folder}


def _expected(folder: Path):
    sc = load_scenario(str(tiny_scenario(folder)))
    overrides = [SMALL[i + 1] for i in range(0, len(SMALL), 2)]
    cfg = load_config(SimulateStage, [], overrides)
    run = simulate_run(sc.world, sc.runs[0], cfg.simulate, cfg.robot, np.random.default_rng([1, 0]))
    return sim_records(run, cfg.simulate, cfg.robot)


@pytest.mark.parametrize("fmt", FORMATS)
def test_simulate_ingest_returns_streams_exactly(logs, fmt, tmp_path):
    expected = _expected(logs["folder"])
    ds = load_dataset(logs[fmt])
    gt = [r for _, t, r, _ in expected if t == "/ground_truth"]
    wheels = [r for _, t, r, _ in expected if t == "/joint_states"]
    scans = [r for _, t, r, _ in expected if t == "/scan"]
    g = ds.require("ground_truth")
    assert np.array_equal(g.stamps, [r.stamp_ns for r in gt])
    assert np.array_equal(g["position"], np.array([r.position for r in gt]))
    assert np.array_equal(g["orientation"], np.array([r.orientation for r in gt]))
    w = ds.require("wheels")
    assert np.array_equal(w.stamps, [r.stamp_ns for r in wheels])
    assert np.array_equal(w["position"], [[r.left_position, r.right_position] for r in wheels])
    s = ds.require("scan")
    assert len(s) == len(scans)
    for i in (0, len(scans) // 2, len(scans) - 1):
        got = s.scan(i)
        assert got.stamp_ns == scans[i].stamp_ns
        np.testing.assert_array_equal(got.ranges, scans[i].ranges)  # NaN and inf included
        np.testing.assert_array_equal(got.intensities, scans[i].intensities)
    assert np.isnan(s["ranges"]).any() and np.isinf(s["ranges"]).any()  # invalid beams kept
    assert ds.selected == {"scan": "/scan", "odometry": "/odom", "wheels": "/joint_states",
                           "imu": "/imu", "ground_truth": "/ground_truth"}


ALLOWED = (Scan, PointCloud, Odometry, WheelEncoders, Imu, GroundTruth, Transform)


@pytest.fixture(scope="module")
def contract_logs(tmp_path_factory) -> dict[str, list[Path]]:
    return write_contract_logs(tmp_path_factory.mktemp("contract"))


def _plain(rec: object) -> tuple:
    """A record as comparable plain data: every field, arrays with their dtype."""
    def value(v: object) -> object:
        return (v.dtype.str, v.tolist()) if isinstance(v, np.ndarray) else v
    return (type(rec).__name__, *(value(getattr(rec, f.name)) for f in dataclasses.fields(rec)))


def _by_type(items) -> dict[str, list[tuple]]:
    out: dict[str, list[tuple]] = {}
    for _, _, rec in items:
        for r in rec if isinstance(rec, list) else [rec]:
            out.setdefault(type(r).__name__, []).append(_plain(r))
    return out


def test_contract_logs_cover_every_registered_reader(contract_logs):
    assert set(contract_logs) == set(READERS)


@pytest.mark.parametrize("kind", list(READERS))
def test_every_reader_yields_the_same_frozen_records(contract_logs, kind):
    """The contract (rosbags' test style): the same records written in every log kind with
    the libraries' own writers come back the same from every registered reader, counted
    as its topics() says, frozen, with int stamps; raw payloads where the reader has them."""
    want = _by_type(contract_records())
    for path in contract_logs[kind]:
        assert log_kind(path) == kind, path
        with open_log(path) as reader:
            items = list(reader.messages())
            assert _by_type(items) == want, (kind, path)
            counts: dict[str, int] = {}
            for topic, log_ns, rec in items:
                assert isinstance(topic, str) and isinstance(log_ns, int), kind
                for r in rec if isinstance(rec, list) else [rec]:
                    assert isinstance(r, ALLOWED) and isinstance(r.stamp_ns, int), kind
                    with pytest.raises(dataclasses.FrozenInstanceError):
                        r.stamp_ns = 0  # type: ignore[misc]
                counts[topic] = counts.get(topic, 0) + 1
            assert {t: i.count for t, i in reader.topics().items()} == counts, kind
            assert not [f for f in reader.findings if f.severity != "note"], kind
            if reader.raw_payloads:
                assert sum(1 for _ in reader.raw()) == sum(counts.values()), kind
            else:
                with pytest.raises(FormatError, match="holds records"):
                    next(iter(reader.raw()))


def test_topics_counts_from_summary_match_messages(logs):
    for fmt in FORMATS:
        reader = open_log(logs[fmt])
        counts = {t: i.count for t, i in reader.topics().items()}
        got: dict[str, int] = {}
        for topic, _, _ in reader.messages():
            got[topic] = got.get(topic, 0) + 1
        assert counts == got, fmt
        assert reader.findings == [], (fmt, [str(f) for f in reader.findings])  # a clean log


def test_sniff_by_content_not_extension(logs, tmp_path):
    odd = tmp_path / "recording.dat"
    shutil.copy(logs["ros1"], odd)
    assert open_log(odd).kind == "ros1"
    odd2 = tmp_path / "other.bag"
    shutil.copy(logs["mcap"], odd2)
    assert open_log(odd2).kind == "mcap"


def test_missing_stream_lists_topics_of_right_type(logs):
    opts = ReadOptions(ingest=IngestConfig(topics=Topics(odometry="/nope")))
    with pytest.raises(DataError, match=r"ingest.topics.odometry: topic '/nope' does not exist; "
                                        r"topics of type nav_msgs/msg/Odometry: /odom"):
        load_dataset(logs["mcap"], opts)
    ds = load_dataset(logs["mcap"])
    with pytest.raises(DataError, match="no pointcloud stream.*ingest.topics.pointcloud"):
        ds.require("pointcloud")


# ------------------------------------------------------------------------------------------
# bad input: each one exits cleanly with one line, or warns and reads what is intact

def test_zero_length_file(loctool, tmp_path):
    f = tmp_path / "empty.mcap"
    f.write_bytes(b"")
    r = loctool("info", f)
    assert r.code == 1 and r.err.strip() == f"loctool: error: {f} is empty (0 bytes)"


def test_folder_that_is_not_a_bag(loctool, tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    r = loctool("info", tmp_path)
    assert r.code == 1 and "is a folder but not a bag" in r.err
    assert len(r.err.strip().splitlines()) == 1


def test_unknown_format_file(loctool, tmp_path):
    f = tmp_path / "x.bin"
    f.write_bytes(b"\x00\x01garbage" * 10)
    r = loctool("ingest", f, "-o", tmp_path / "out")
    assert r.code == 1 and "unknown log format" in r.err
    assert not (tmp_path / "out").exists()


def test_truncated_mcap_reads_what_is_intact(loctool, logs, tmp_path):
    src = logs["mcap"]
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    r = loctool("info", cut)
    assert r.code == 0, r
    assert "truncated or corrupt after byte" in r.out and "last intact message at log time" \
        in r.out
    full = open_log(src).topics()["/scan"].count
    ds = load_dataset(cut)
    assert 0 < len(ds.require("scan")) < full
    r = loctool("info", cut, "--strict")
    assert r.code == 1 and "--strict" in r.err and "Traceback" not in r.err


def test_truncated_ros2_mcap_bag_counts_lost_messages(logs, tmp_path):
    bag = tmp_path / "bag"
    shutil.copytree(logs["ros2-mcap"], bag)
    (f,) = bag.glob("*.mcap")
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.6)])
    reader = open_log(bag)
    n = sum(1 for _ in reader.messages())
    assert n > 0
    msg = " ".join(str(x) for x in reader.findings)
    assert "message(s) lost of the metadata's count" in msg


def _rewrite_mcap_without_summary(src: Path, dst: Path) -> None:
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        r = make_reader(fi)
        w = Writer(fo, index_types=IndexType.NONE, use_chunking=False, use_statistics=False,
                   use_summary_offsets=False, repeat_channels=False, repeat_schemas=False)
        w.start(profile="ros2")
        schemas, channels = {}, {}
        for schema, channel, message in r.iter_messages():
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id])
            w.add_message(channels[channel.id], message.log_time, message.data,
                          message.publish_time)
        w.finish()


def test_mcap_without_summary_or_index(logs, tmp_path):
    dst = tmp_path / "nosummary.mcap"
    _rewrite_mcap_without_summary(logs["mcap"], dst)
    want = {t: i.count for t, i in open_log(logs["mcap"]).topics().items()}
    reader = open_log(dst)
    assert {t: i.count for t, i in reader.topics().items()} == want
    ds = load_dataset(dst)
    assert len(ds.require("scan")) == want["/scan"]


def test_ros1_bag_with_malformed_index_falls_back_to_chunks(logs, tmp_path):
    data = bytearray(logs["ros1"].read_bytes())
    i = data.index(b"index_pos=") + len(b"index_pos=")
    data[i:i + 8] = struct.pack("<Q", len(data) - 7)  # index points into garbage
    bad = tmp_path / "badindex.bag"
    bad.write_bytes(bytes(data))
    reader = open_log(bad)
    assert any("read the chunks in file order" in str(f) for f in reader.findings)
    good = load_dataset(logs["ros1"])
    ds = load_dataset(bad)
    for kind in ("scan", "odometry", "ground_truth", "wheels", "imu"):
        assert np.array_equal(ds.require(kind).stamps, good.require(kind).stamps), kind
    assert np.array_equal(ds.require("ground_truth")["position"],
                          good.require("ground_truth")["position"])


def _mcap_with(tmp_path: Path, topics: list[tuple[str, str, bytes]]) -> Path:
    """An MCAP with the given (topic, msgtype, payload) messages, schemas from rosbags."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "custom.mcap"
    with open(path, "wb") as fo:
        w = Writer(fo)
        w.start(profile="ros2")
        chans = {}
        for i, (topic, msgtype, payload) in enumerate(topics):
            if topic not in chans:
                text, _ = ts.generate_msgdef(msgtype, ros_version=2)
                sid = w.register_schema(msgtype, "ros2msg", text.encode())
                chans[topic] = w.register_channel(topic, "cdr", sid)
            w.add_message(chans[topic], 1_000_000_000 + i, payload, 1_000_000_000 + i)
        w.finish()
    return path


def _scan_cdr(n: int = 8) -> bytes:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    rec = Scan(5, "laser", -1.0, 0.1, 0.1, 10.0, np.arange(n, dtype=np.float32) + 1,
               np.zeros(n, np.float32))
    return bytes(ts.serialize_cdr(scan_msg(ts, rec), "sensor_msgs/msg/LaserScan"))


def test_unknown_types_skipped_and_counted_undecodable_reported(tmp_path):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    s = ts.types["std_msgs/msg/String"](data="hello")
    hello = bytes(ts.serialize_cdr(s, "std_msgs/msg/String"))
    good = _scan_cdr()
    lying = bytearray(good)
    # the ranges sequence length: find the uint32 8 followed by 1.0f and make it huge
    k = lying.index(struct.pack("<I", 8) + struct.pack("<f", 1.0))
    lying[k:k + 4] = struct.pack("<I", 10_000)
    path = _mcap_with(tmp_path, [("/chatter", "std_msgs/msg/String", hello)] * 3 +
                      [("/scan", "sensor_msgs/msg/LaserScan", good)] * 2 +
                      [("/scan", "sensor_msgs/msg/LaserScan", bytes(lying))] +
                      [("/scan", "sensor_msgs/msg/LaserScan", b"\x00\x01\x00\x00garbage")])
    out = tmp_path / "ds"
    out.mkdir()
    res = ingest_log(path, out, ReadOptions())
    assert res.manifest["skipped"] == {"/chatter": 3}
    assert res.manifest["undecodable"] == {"/scan": 2}
    assert res.manifest["streams"]["/scan"]["count"] == 1  # two identical scans: one kept
    assert any("duplicate" in f for f in res.manifest["findings"])
    assert any("cannot be decoded" in f for f in res.manifest["findings"])


def test_ingest_command_writes_dataset_and_accepts_it_back(loctool, logs, tmp_path):
    out = tmp_path / "ds"
    r = loctool("ingest", logs["ros1"], "-o", out)
    assert r.code == 0, r
    m = yaml.safe_load((out / "manifest.yaml").read_text())
    assert m["source"]["sha256"] and m["selected"]["scan"] == "/scan"
    arr = np.load(out / m["streams"]["/scan"]["files"]["ranges"], mmap_mode="r")
    assert isinstance(arr, np.memmap)  # uncompressed, memory-mappable, no pickle
    again = load_dataset(out)
    orig = load_dataset(logs["ros1"])
    assert np.array_equal(again.require("imu")["angular_velocity"],
                          orig.require("imu")["angular_velocity"])
    r = loctool("info", out)
    assert r.code == 0 and "/scan" in r.out


def test_info_json(loctool, logs):
    r = loctool("info", logs["mcap"], "--json")
    assert r.code == 0
    rep = json.loads(r.out)
    rows = {t["topic"]: t for t in rep["topics"]}
    assert rows["/scan"]["rate_hz"] == pytest.approx(10.0, rel=0.02)
    assert rows["/ground_truth"]["type"] == "geometry_msgs/msg/PoseStamped"
    assert rep["selected"]["ground_truth"] == "/ground_truth"


# ------------------------------------------------------------------------------------------
# CARMEN

def test_carmen_odom_lines_preferred_and_stamps(tmp_path):
    f = tmp_path / "x.clf"
    write_carmen(f)
    ds = load_dataset(f)
    assert len(ds.require("scan")) == 20
    odo = ds.require("odometry")
    assert odo.stamps[0] == 1000_100_000_000  # the ODOM lines' ipc stamps, exactly
    scan = ds.require("scan").scan(0)
    assert scan.angle_min == pytest.approx(-np.pi / 2)
    assert scan.angle_increment == pytest.approx(np.pi / 180)
    reader = open_log(f)
    (mount,) = next(r for t, _, r in reader.messages() if t == "/tf_static")
    assert mount.translation[0] == pytest.approx(0.1)


def test_carmen_odometry_from_laser_lines_and_untimed_lines(tmp_path):
    f = tmp_path / "x.log"
    write_carmen(f, with_odom=False, timed=False)
    reader = open_log(f)
    assert any("without timestamps" in str(x) for x in reader.findings)
    ds = load_dataset(f)
    odo = ds.require("odometry")
    assert len(odo) == 20
    assert np.allclose(np.diff(odo.stamps), 1e8)  # nominal 10 Hz
    assert odo["position"][5, 0] == pytest.approx(0.25)


def test_carmen_bz2_and_gz(tmp_path):
    f = tmp_path / "x.clf"
    write_carmen(f)
    (tmp_path / "x.clf.bz2").write_bytes(bz2.compress(f.read_bytes()))
    (tmp_path / "x.clf.gz").write_bytes(gzip.compress(f.read_bytes()))
    for name in ("x.clf.bz2", "x.clf.gz"):
        assert len(load_dataset(tmp_path / name).require("scan")) == 20


def test_carmen_malformed_line(tmp_path):
    f = tmp_path / "x.clf"
    write_carmen(f, n=5)
    with open(f, "a") as fh:
        fh.write("FLASER 180 1.0 2.0\n")
    reader = open_log(f)
    assert any("malformed line" in str(x) for x in reader.findings)
    assert reader.topics()["/scan"].count == 5


def test_ground_truth_from_a_tum_file(loctool, logs, tmp_path):
    tum = tmp_path / "gt.tum"
    write_tum(tum, np.array([1_700_000_000_123456789, 1_700_000_001_000000000]),
              np.array([[1.0, 2, 0], [1.5, 2, 0]]), np.array([[0, 0, 0, 1.0]] * 2))
    st, pos, q = read_tum(tum)
    assert st[0] == 1_700_000_000_123456789  # the stamp survives to the nanosecond
    assert tum.read_text().split("\n")[0].split()[0] == "1700000000.123456789"
    out = tmp_path / "ds"
    r = loctool("ingest", logs["mcap"], "-o", out, "--ground-truth", tum)
    assert r.code == 0, r
    ds = load_dataset(out)
    assert ds.selected["ground_truth"] == "tum:gt.tum"
    assert "tum:gt.tum" not in ds.info["skipped"]  # the file's poses are no skipped messages
    np.testing.assert_array_equal(ds.require("ground_truth")["position"], pos)
    bad = tmp_path / "bad.tum"
    bad.write_text("1.0 2.0 3.0\n")
    r = loctool("ingest", logs["mcap"], "-o", tmp_path / "x", "--ground-truth", bad)
    assert r.code == 1 and "must have 8 entries per row" in r.err


def test_lidar3d_pointclouds_round_trip(tmp_path):
    """A 3D world gives PointCloud2 sweeps (x y z intensity t ring), and no LaserScan."""
    sc = tmp_path / "box3d.yaml"
    sc.write_text(yaml.safe_dump({"world": {"segments": [[-3, -3, 6, -3], [6, -3, 6, 3],
                                                          [6, 3, -3, 3], [-3, 3, -3, -3]],
                                            "wall_height": 2.5},
                                  "runs": [{"start": [0, 0, 0], "waypoints": [[1.0, 0]]}]}))
    out = tmp_path / "sim"
    assert run(["-q", "simulate", str(sc), "-o", str(out), "--set",
                "simulate.lidar3d.azimuth_steps=64", "--set", "simulate.lidar3d.rings=8",
                "--set", "simulate.lidar3d.sigma=0.0"]) == 0
    ds = load_dataset(out / "run_000" / "log.mcap")
    assert ds.get("scan") is None
    pc = ds.require("pointcloud")
    assert len(pc) > 10
    pts = np.asarray(pc.ragged("points", 0))
    assert pts.dtype.names == CLOUD_DTYPE.names
    # noise-free points lie on the walls, the floor (z = -0.8) or the ceiling (z = 1.7)
    x, y, z = pts["x"], pts["y"], pts["z"]
    on_floor = np.isclose(z, -0.8, atol=1e-3)
    on_ceiling = np.isclose(z, 1.7, atol=1e-3)
    # (the robot moves < 3 mm during the first sweep: points are in the frame of their instant)
    on_wall = np.isclose(np.abs(y), 3.0, atol=5e-3) | np.isclose(x, 6.0, atol=5e-3) \
        | np.isclose(x, -3.0, atol=5e-3)
    assert np.all(on_floor | on_ceiling | on_wall)
    assert set(np.unique(pts["ring"])) <= set(range(8))
    assert 0.0 <= pts["t"].min() and pts["t"].max() < 0.1
    mount = [m for m in ds.info["static_transforms"] if m["child"] == "lidar"]
    assert mount and mount[0]["translation"][2] == pytest.approx(0.8)


def test_mcap_with_ros1_encoding(tmp_path, logs):
    """An MCAP whose messages are ROS 1 serialised (ros1msg schemas) reads like the bag."""
    path = tmp_path / "ros1.mcap"
    with Ros1BagReader(logs["ros1"]) as bag, open(path, "wb") as fo:
        w = Writer(fo)
        w.start(profile="ros1")
        chans = {}
        for conn, stamp, raw in bag.messages():
            if conn.topic not in chans:
                sid = w.register_schema(conn.msgtype.replace("/msg/", "/"), "ros1msg",
                                        conn.msgdef.data.encode())
                chans[conn.topic] = w.register_channel(conn.topic, "ros1", sid)
            w.add_message(chans[conn.topic], stamp, raw, stamp)
        w.finish()
    a, b = load_dataset(path), load_dataset(logs["ros1"])
    for kind in ("scan", "odometry", "wheels", "imu", "ground_truth"):
        np.testing.assert_array_equal(a.require(kind).stamps, b.require(kind).stamps)
    np.testing.assert_array_equal(a.require("scan")["ranges"], b.require("scan")["ranges"])


def test_log_time_instead_of_header_time(logs):
    ds = load_dataset(logs["mcap"], ReadOptions(ingest=IngestConfig(time_source="log")))
    s = ds.require("scan")
    np.testing.assert_array_equal(s.stamps, s.log_stamps)


# ------------------------------------------------------------------------------------------
# the registry, the definitions a log carries, info as a library call

def test_unknown_format_names_every_registered_kind(tmp_path):
    f = tmp_path / "x.bin"
    f.write_bytes(b"\x00\x01garbage" * 10)
    with pytest.raises(FormatError, match="unknown log format") as err:
        open_log(f)
    assert all(f"{kind}: {entry.what}" in str(err.value) for kind, entry in READERS.items())


T = 1_700_000_000_000_000_000


def _scan(k: int) -> Scan:
    return Scan(T + k * 100_000_000, "laser", -1.0, 0.25, 0.1, 10.0,
                np.full(8, 1.0 + k, np.float32), None)


def test_ros1_definition_contradicting_the_builtin_type_is_a_finding(tmp_path):
    """A bag whose LaserScan definition rosbags cannot register was passed over in silence
    (`except Exception: pass`); now it is a finding, and the scans are still decoded with
    the built-in definition."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "odd.bag"
    with Ros1BagWriter(path) as w:
        c = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", msgdef="int32 x\n",
                             md5sum="0" * 32)
        for k in range(3):
            w.write(c, T + k, ts.serialize_ros1(scan_msg(ts, _scan(k)),
                                                "sensor_msgs/msg/LaserScan"))
    out = tmp_path / "ds"
    out.mkdir()
    res = ingest_log(path, out, ReadOptions())
    found = [str(f) for f in res.findings]
    assert any("definition of sensor_msgs/msg/LaserScan cannot be used" in f and
               "built-in definition" in f for f in found), found
    assert res.manifest["streams"]["/scan"]["count"] == 3


def test_ros2_definition_that_does_not_parse_is_a_finding(tmp_path):
    """A rosbag2 type whose definition does not parse was passed over in silence; now the
    topic's finding says its messages cannot be decoded."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    bag = tmp_path / "bag"
    with Ros2BagWriter(bag, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        c = w.add_connection("/thing", "custom_msgs/msg/Thing", msgdef="int32 x\nint32 x",
                             rihs01="RIHS01_" + "0" * 64)
        w.write(c, T, b"\x00\x01\x00\x00\x01\x00\x00\x00")
        s = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts)
        w.write(s, T, bytes(ts.serialize_cdr(scan_msg(ts, _scan(0)),
                                             "sensor_msgs/msg/LaserScan")))
    rep = log_report(bag)
    assert any(f.startswith("warning: /thing: the bag's message definition of "
                            "custom_msgs/msg/Thing cannot be parsed") for f in rep.findings), \
        rep.findings
    assert rep.skipped == {"/thing": 1}


def test_topics_whose_names_share_a_prefix_keep_their_streams(tmp_path):
    """/odom and /odom.filtered: finishing the stream "odom" removed the part files of
    "odom.filtered" too (a glob on the prefix), and ingest failed."""
    path = tmp_path / "two.mcap"
    with LogWriter(path, "mcap") as w:
        for k in range(5):
            for topic in ("/odom", "/odom.filtered"):
                o = Odometry(T + k * 100_000_000, "odom", "base_link", np.array([k, 0, 0.0]),
                             np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3))
                w.write(topic, o.stamp_ns, odometry_msg(w.typestore, o))
    ds = load_dataset(path)
    assert len(ds.streams["/odom"]) == len(ds.streams["/odom.filtered"]) == 5
    np.testing.assert_array_equal(ds.streams["/odom.filtered"]["position"][:, 0], range(5))


def test_info_report_is_one_library_call_with_progress_per_batch(logs):
    bars: list[tuple[str, int | None, list[int]]] = []

    @contextlib.contextmanager
    def progress(label: str, total: int | None = None):
        bars.append((label, total, []))
        yield lambda n=1, **counters: bars[-1][2].append(n)

    rep = log_report(logs["mcap"], progress=progress)
    assert isinstance(rep, LogReport) and rep.kind == "mcap"
    total = sum(r.count or 0 for r in rep.topics)
    assert [(label, n) for label, n, _ in bars] == [("reading", total)]
    assert sum(bars[0][2]) == total
    assert list(rep.as_dict()) == ["log", "kind", "topics", "selected", "frames",
                                   "static_transforms", "skipped", "undecodable", "findings"]
    assert rep.lines()[0] == f"{logs['mcap']}  (mcap)"


def test_string_topic_of_a_dataset_is_a_format_error(logs, tmp_path):
    """A dataset holds records, not the raw messages a String topic needs: one error line
    (it was an AttributeError, an internal error)."""
    ds = tmp_path / "ds"
    ds.mkdir()
    ingest_log(logs["mcap"], ds, ReadOptions())
    with pytest.raises(FormatError, match="holds records, not raw ROS messages"):
        read_string_topic(ds, "/scan")
