"""Damaged logs (issue 15, part C): every reader reads what is intact, reports the loss in
one finding, and turns what it cannot read into one line on stderr (exit 1), never an
internal error. Every log here is written by the libraries' own writers, then damaged."""

from __future__ import annotations

import bz2
import gzip
import json
import shutil
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from rosbags.rosbag1 import Writer as Ros1BagWriter
from rosbags.typesys import Stores, get_typestore

from loctool.formats.dataset import ingest_log
from loctool.formats.logs import ReadOptions, open_log
from loctool.formats.rosmsg import odometry_msg, scan_msg, tf_msg
from loctool.pipeline.errors import FormatError
from loctool.pipeline.ingest import IngestConfig
from loctool.pipeline.records import Odometry, Scan, Transform
from tests.logs_helpers import simulate, write_carmen

N_SCANS = 60


def _one_error_line(r, *needles: str) -> str:
    """The single stderr line of a failed run (exit 1), which names every needle."""
    assert r.code == 1, r
    lines = r.err.strip().splitlines()
    assert len(lines) == 1, r.err
    assert "Traceback" not in r.err and "internal error" not in r.err, r.err
    assert lines[0].startswith("loctool: error: "), r.err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _clean(r) -> None:
    """Exit 0 or 1, and never a traceback or an internal error."""
    assert r.code in (0, 1), r
    assert "Traceback" not in r.err and "internal error" not in r.err, r.err
    if r.code == 1:
        assert len(r.err.strip().splitlines()) == 1, r.err


def _info(loctool, path: Path) -> dict:
    r = loctool("info", "--json", path)
    assert r.code == 0, r
    return json.loads(r.out)


def _counts(rep: dict) -> dict[str, int]:
    return {t["topic"]: t["count"] for t in rep["topics"]}


# ------------------------------------------------------------------------------------------
# ROS 1 bags written by rosbags, in several chunks

def _laser_bag(path: Path, compression: str | None = None, n: int = N_SCANS) -> Path:
    """LaserScan and Odometry messages in chunks of a few messages each (rosbags' Writer)."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    w = Ros1BagWriter(path)
    w.chunk_threshold = 4000
    if compression == "bz2":
        w.set_compression(Ros1BagWriter.CompressionFormat.BZ2)
    elif compression == "lz4":
        w.set_compression(Ros1BagWriter.CompressionFormat.LZ4)
    rng = np.random.default_rng(0)
    with w:
        scan = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts)
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for i in range(n):
            t = 1_700_000_000_000_000_000 + i * 100_000_000
            rec = Scan(t, "laser", -1.5, 0.05, 0.1, 10.0,
                       (1 + rng.random(60)).astype(np.float32), np.zeros(60, np.float32))
            w.write(scan, t, ts.serialize_ros1(scan_msg(ts, rec), "sensor_msgs/msg/LaserScan"))
            o = Odometry(t, "odom", "base_link", np.array([0.1 * i, 0, 0]),
                         np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3))
            w.write(odom, t, ts.serialize_ros1(odometry_msg(ts, o), "nav_msgs/msg/Odometry"))
    return path


@dataclass
class _Rec:
    pos: int
    op: int
    header_len: int
    data_len: int

    @property
    def data(self) -> int:
        return self.pos + 8 + self.header_len


def _records(data: bytes) -> list[_Rec]:
    """The top-level records of a sound bag (the test's own minimal walker)."""
    out, i = [], 13
    while i + 8 <= len(data):
        (hl,) = struct.unpack_from("<I", data, i)
        head = data[i + 4:i + 4 + hl]
        op = head[head.index(b"op=") + 3]
        (dl,) = struct.unpack_from("<I", data, i + 4 + hl)
        out.append(_Rec(i, op, hl, dl))
        i += 8 + hl + dl
    return out


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bags")
    return {c: _laser_bag(folder / f"{c}.bag", None if c == "none" else c)
            for c in ("none", "bz2", "lz4")}


def _damaged_copy(src: Path, dst: Path, edit) -> Path:
    data = bytearray(src.read_bytes())
    edit(data, _records(bytes(data)))
    dst.write_bytes(bytes(data))
    return dst


def _index_data_after_second_chunk(recs: list[_Rec]) -> _Rec:
    chunks = [r for r in recs if r.op == 0x05]
    assert len(chunks) >= 6  # the bag really is in several chunks
    return next(r for r in recs if r.op == 0x04 and r.pos > chunks[1].pos)


@pytest.mark.parametrize("field", ["header length", "count"])
def test_ros1_malformed_index_data_record_resyncs_and_reads_every_chunk(loctool, bags,
                                                                         tmp_path, field):
    """The public bag's fault: one malformed index-data record between two chunks. Every
    chunk after it is still read; nothing is lost, so --strict passes too."""
    def edit(data: bytearray, recs: list[_Rec]) -> None:
        idx = _index_data_after_second_chunk(recs)
        if field == "header length":
            data[idx.pos:idx.pos + 4] = struct.pack("<I", idx.header_len + 3)
        else:
            k = data.index(b"count=", idx.pos) + len(b"count=")
            data[k:k + 4] = struct.pack("<I", 10_000)

    for comp in ("none", "bz2"):
        bad = _damaged_copy(bags[comp], tmp_path / f"{comp}.bag", edit)
        rep = _info(loctool, bad)
        assert _counts(rep)["/scan"] == N_SCANS and _counts(rep)["/odom"] == N_SCANS, comp
        found = " ".join(rep["findings"])
        assert "damaged stretch(es) skipped" in found and "index-data" in found, found
        r = loctool("info", "--strict", bad)
        assert r.code == 0, r


@pytest.mark.parametrize("comp", ["bz2", "lz4"])
def test_ros1_corrupted_chunk_header_loses_that_chunk_and_says_how_much(loctool, bags,
                                                                         tmp_path, comp):
    def edit(data: bytearray, recs: list[_Rec]) -> None:
        third = [r for r in recs if r.op == 0x05][2]
        data[third.pos:third.pos + 4] = struct.pack("<I", 0xFFFF)

    bad = _damaged_copy(bags[comp], tmp_path / "chunk.bag", edit)
    with open_log(bags[comp]) as whole:
        announced = whole.topics()
    rep = _info(loctool, bad)
    got = _counts(rep)
    lost = sum(announced[t].count - got[t] for t in got)
    assert 0 < lost < N_SCANS  # one chunk's messages, not the rest of the bag
    found = " ".join(rep["findings"])
    want = f"{2 * N_SCANS - lost} of the {2 * N_SCANS} message(s) the bag's chunk-info records"
    assert want in found and f"({lost} lost:" in found, found
    r = loctool("info", "--strict", bad)
    _one_error_line(r, "chunk.bag", f"({lost} lost:", "--strict")
    out = tmp_path / "ds"
    r = loctool("ingest", bad, "-o", out, "--strict")
    _one_error_line(r, "chunk.bag")
    assert not out.exists()


def test_ros1_corrupted_chunk_header_of_an_uncompressed_bag_loses_nothing(loctool, bags,
                                                                          tmp_path):
    """Inside an uncompressed chunk the message records themselves are found again."""
    def edit(data: bytearray, recs: list[_Rec]) -> None:
        third = [r for r in recs if r.op == 0x05][2]
        data[third.pos:third.pos + 4] = struct.pack("<I", 0xFFFF)

    bad = _damaged_copy(bags["none"], tmp_path / "chunk.bag", edit)
    rep = _info(loctool, bad)
    assert _counts(rep) == {"/scan": N_SCANS, "/odom": N_SCANS}
    assert any("a malformed chunk record" in f for f in rep["findings"]), rep["findings"]


def test_ros1_two_flipped_bytes_anywhere_never_crash(loctool, bags, tmp_path):
    """Two flipped bytes in headers, connection records, index and chunk data: exit 0 with
    the loss reported, or one error line."""
    for comp in ("none", "bz2"):
        recs = _records(bags[comp].read_bytes())
        # the bag header, a connection record inside the first chunk and its messages, an
        # index-data record, the index's connection and chunk-info records
        picks = recs[:3] + recs[-3:]
        size = bags[comp].stat().st_size
        offsets = sorted({min(o, size - 8) for r in picks
                          for o in (r.pos + 1, r.pos + 10, r.data - 3, r.data + 5, r.data + 40)})
        for k, off in enumerate(offsets):
            def edit(data: bytearray, _recs, off=off) -> None:
                data[off] ^= 0x5A
                data[min(len(data) - 1, off + 7)] ^= 0x81

            bad = _damaged_copy(bags[comp], tmp_path / f"flip{k}.bag", edit)
            r = loctool("info", bad)
            _clean(r)


@pytest.mark.parametrize("comp", ["none", "bz2"])
def test_ros1_truncated_bag_reads_every_whole_chunk_and_strict_fails(loctool, bags, tmp_path,
                                                                     comp):
    """A recording cut in mid-chunk (no index written): the whole chunks before the cut are
    read (an uncompressed chunk's messages up to the cut too), the cut is reported."""
    data = bags[comp].read_bytes()
    chunks = [r for r in _records(data) if r.op == 0x05]
    cut_at = chunks[4].data + 100
    bad = tmp_path / "cut.bag"
    bad.write_bytes(data[:cut_at])
    with open_log(bags[comp]) as whole:
        before = sum(1 for _ in whole.raw())  # every message of the bag
    rep = _info(loctool, bad)
    got = sum(_counts(rep).values())
    assert 0 < got < before
    found = " ".join(rep["findings"])
    assert "cut.bag is truncated or corrupt after byte" in found, found
    _one_error_line(loctool("info", "--strict", bad), "cut.bag", "truncated", "--strict")


def test_ros1_bag_without_messages_is_a_data_error(loctool, tmp_path):
    path = tmp_path / "empty.bag"
    with Ros1BagWriter(path) as w:
        w.add_connection("/scan", "sensor_msgs/msg/LaserScan",
                         typestore=get_typestore(Stores.ROS1_NOETIC))
    _one_error_line(loctool("info", path), "empty.bag", "no message could be read")
    out = tmp_path / "ds"
    _one_error_line(loctool("ingest", path, "-o", out), "empty.bag")
    assert not out.exists()


# ------------------------------------------------------------------------------------------
# MCAP: chunk CRCs, truncation, trailing magic, summary, foreign encodings

def _rewrite_mcap(src: Path, dst: Path, compression: str) -> Path:
    """The same messages through mcap's own Writer: chunks of 32 KiB with CRCs."""
    comp = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression]
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        w = Writer(fo, compression=comp, chunk_size=32 * 1024)
        w.start(profile="ros2", library="test")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(fi).iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                       schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic,
                                                          channel.message_encoding,
                                                          schemas[schema.id])
            w.add_message(channels[channel.id], message.log_time, message.data,
                          message.publish_time)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def mcaps(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("mcaps")
    plain = simulate(folder, "mcap")  # rosbags' writer: no CRCs
    return {"zstd": _rewrite_mcap(plain, folder / "zstd.mcap", "zstd"),
            "none": _rewrite_mcap(plain, folder / "crc.mcap", "none"), "plain": plain}


def _chunks(path: Path) -> list:
    with open(path, "rb") as fh:
        return sorted(make_reader(fh).get_summary().chunk_indexes,
                      key=lambda c: c.chunk_start_offset)


def _flip_in_chunk(src: Path, dst: Path, which: int = 1, where: float = 0.5) -> int:
    """Flip one byte inside the data of chunk ``which``; returns the chunk's offset."""
    c = _chunks(src)[which]
    data = bytearray(src.read_bytes())
    k = c.chunk_start_offset + c.chunk_length - int(c.compressed_size * (1 - where))
    data[k] ^= 0x10
    dst.write_bytes(bytes(data))
    return c.chunk_start_offset


@pytest.mark.parametrize("comp", ["zstd", "none"])
def test_mcap_chunk_failing_its_crc_is_skipped_counted_and_strict_fails(loctool, mcaps,
                                                                        tmp_path, comp):
    src = mcaps[comp]
    good = _info(loctool, src)
    for where in (0.3, 0.5, 0.9):
        bad = tmp_path / f"{comp}.mcap"
        offset = _flip_in_chunk(src, bad, where=where)
        rep = _info(loctool, bad)
        rows = {t["topic"]: t for t in rep["topics"]}
        for t in good["topics"]:  # no garbage stamps: every span stays within the log's
            if t["duration_s"] is not None and rows[t["topic"]]["duration_s"] is not None:
                assert rows[t["topic"]]["duration_s"] <= t["duration_s"] + 1e-6, t["topic"]
        found = " ".join(rep["findings"])
        assert f"byte {offset}" in found and "fail their CRC or do not decompress" in found
        assert "message(s) per its message index" in found
        assert sum(rep["undecodable"].values()) == 0
        _one_error_line(loctool("info", "--strict", bad), f"{comp}.mcap", f"byte {offset}",
                        "--strict")


def test_mcap_cut_inside_its_header_is_a_data_error(loctool, mcaps, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcaps["none"].read_bytes()[:20])
    _one_error_line(loctool("info", cut), "cut.mcap", "no message could be read")
    out = tmp_path / "ds"
    _one_error_line(loctool("ingest", cut, "-o", out), "cut.mcap")
    assert not out.exists()


@pytest.mark.parametrize("cut", ["trailing magic", "inside the summary"])
def test_mcap_without_trailing_magic_or_cut_in_summary_warns_and_strict_fails(loctool, mcaps,
                                                                              tmp_path, cut):
    src = mcaps["none"]
    data = src.read_bytes()
    if cut == "trailing magic":
        data = data[:-8]
    else:  # halfway between the footer's summary_start and the footer
        summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
        assert 0 < summary_start < len(data) - 8 - 29
        data = data[:(summary_start + len(data) - 8 - 29) // 2]
    bad = tmp_path / "tail.mcap"
    bad.write_bytes(data)
    rep = _info(loctool, bad)
    with open_log(src) as whole:
        want = whole.topics()
    assert _counts(rep) == {t: i.count for t, i in want.items()}  # every message read
    assert any("trailing magic" in f for f in rep["findings"]), rep["findings"]
    _one_error_line(loctool("info", "--strict", bad), "tail.mcap", "trailing magic", "--strict")


def test_mcap_json_channel_is_skipped_and_counted(loctool, tmp_path):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "json.mcap"
    with open(path, "wb") as fo:
        w = Writer(fo)
        w.start(profile="", library="test")
        js = w.register_schema("sensor_msgs/msg/LaserScan", "jsonschema", b"{}")
        jc = w.register_channel("/scan_json", "json", js)
        text, _ = ts.generate_msgdef("sensor_msgs/msg/LaserScan", ros_version=2)
        cs = w.register_schema("sensor_msgs/msg/LaserScan", "ros2msg", text.encode())
        cc = w.register_channel("/scan", "cdr", cs)
        for i in range(5):
            t = 1_000_000_000 * (i + 1)
            w.add_message(jc, t, json.dumps({"ranges": [1.0, 2.0]}).encode(), t)
            rec = Scan(t, "laser", -1.0, 0.1, 0.1, 10.0, np.ones(8, np.float32), None)
            w.add_message(cc, t, bytes(ts.serialize_cdr(scan_msg(ts, rec),
                                                        "sensor_msgs/msg/LaserScan")), t)
        w.finish()
    rep = _info(loctool, path)
    assert rep["undecodable"].get("/scan_json", 0) + rep["skipped"].get("/scan_json", 0) == 5
    assert any("/scan_json" in f and "'json' is not ROS" in f for f in rep["findings"])
    out = tmp_path / "ds"
    r = loctool("ingest", path, "-o", out, "--set", "ingest.topics.scan=/scan")
    assert r.code == 0, r
    m = yaml.safe_load((out / "manifest.yaml").read_text())
    assert m["streams"]["/scan"]["count"] == 5


def test_mcap_lying_sequence_length_of_nested_messages_is_undecodable(tmp_path):
    """A TFMessage whose transforms count says a million: rejected and counted."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    good = bytes(ts.serialize_cdr(tf_msg(ts, [Transform(5, "odom", "base_link", np.zeros(3),
                                                        np.array([0, 0, 0, 1.0]))]),
                                  "tf2_msgs/msg/TFMessage"))
    lying = bytearray(good)
    lying[4:8] = struct.pack("<I", 1_000_000)
    path = tmp_path / "tf.mcap"
    with open(path, "wb") as fo:
        w = Writer(fo)
        w.start(profile="ros2")
        text, _ = ts.generate_msgdef("tf2_msgs/msg/TFMessage", ros_version=2)
        ch = w.register_channel("/tf", "cdr", w.register_schema("tf2_msgs/msg/TFMessage",
                                                                 "ros2msg", text.encode()))
        for i, payload in enumerate([good, bytes(lying), good]):
            w.add_message(ch, 10 + i, payload, 10 + i)
        w.finish()
    out = tmp_path / "ds"
    out.mkdir()
    res = ingest_log(path, out, ReadOptions())
    assert res.manifest["undecodable"] == {"/tf": 1}


# ------------------------------------------------------------------------------------------
# rosbag2 folders, CARMEN logs, dataset folders

@pytest.fixture(scope="module")
def ros2(tmp_path_factory) -> Path:
    return simulate(tmp_path_factory.mktemp("ros2"), "ros2")


@pytest.mark.parametrize("damage, needles", [
    (lambda t: t.replace("topics_with_message_count:", "topics_with_message_count: [", 1),
     ("metadata.yaml line", "is not valid YAML", "ros2 bag reindex")),
    (lambda t: t.replace("topic_metadata:", "topic_metadatum:", 1),
     ("topics_with_message_count[0].topic_metadata.name", "ros2 bag reindex")),
    (lambda t: t.replace("- message_count: ", "- message_count: -", 1),
     ("message_count must be a count",)),
])
def test_invalid_rosbag2_metadata_is_one_line_naming_the_file(loctool, ros2, tmp_path, damage,
                                                              needles):
    bag = tmp_path / "bag"
    shutil.copytree(ros2, bag)
    meta = bag / "metadata.yaml"
    meta.write_text(damage(meta.read_text()))
    _one_error_line(loctool("info", bag), str(meta), *needles)


def test_damaged_rosbag2_database_reads_what_is_intact_or_fails_in_one_line(loctool, ros2,
                                                                           tmp_path):
    """Damage inside the timestamp index's leaf pages: sqlite fails in mid-read."""
    db = next(ros2.glob("*.db3"))
    data = db.read_bytes()
    index_leaves = [p for p in range(1, len(data) // 4096) if data[p * 4096] == 0x0A]
    assert index_leaves
    reported = 0
    for k, page in enumerate(index_leaves[:4]):
        bag = tmp_path / f"bag{k}"
        shutil.copytree(ros2, bag)
        damaged = bytearray(data)
        damaged[page * 4096 + 2000:page * 4096 + 2064] = bytes(64)
        (bag / db.name).write_bytes(bytes(damaged))
        r = loctool("info", "--json", bag)
        _clean(r)
        if r.code == 0:
            reported += any("the database is damaged after" in f
                            for f in json.loads(r.out)["findings"])
        _clean(loctool("ingest", bag, "-o", tmp_path / f"out{k}"))
    assert reported


_QOS = ("- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 0\n"
        "    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n"
        "  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n"
        "  avoid_ros_namespace_conventions: false")


def test_rosbag2_whose_metadata_qos_differs_from_the_database_is_read(loctool, ros2, tmp_path):
    """rosbag2's own Foxy samples (talker): metadata.yaml's QoS text is not the database's;
    rosbags pairs topics by it and read nothing, with no word. Now every message is read."""
    bag = tmp_path / "bag"
    shutil.copytree(ros2, bag)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if t["topic_metadata"]["name"] == "/odom":
            t["topic_metadata"]["offered_qos_profiles"] = _QOS
            want = t["message_count"]
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    out = tmp_path / "ds"
    r = loctool("ingest", bag, "-o", out)
    assert r.code == 0, r
    m = yaml.safe_load((out / "manifest.yaml").read_text())
    assert m["streams"]["/odom"]["count"] == want > 0


def test_carmen_damaged_gzip_reads_the_lines_before_the_damage(loctool, tmp_path):
    plain = tmp_path / "x.clf"
    write_carmen(plain, n=400)
    data = bytearray(gzip.compress(plain.read_bytes()))
    data[len(data) // 2] ^= 0xFF
    data[len(data) // 2 + 1] ^= 0xFF
    bad = tmp_path / "x.clf.gz"
    bad.write_bytes(bytes(data))
    rep = _info(loctool, bad)
    assert 0 < _counts(rep)["/scan"] < 400
    assert any("compressed stream is damaged after line" in f for f in rep["findings"])
    _one_error_line(loctool("info", "--strict", bad), "x.clf.gz", "--strict")
    head = tmp_path / "head.clf.bz2"
    head.write_bytes(bz2.compress(plain.read_bytes())[:30])
    _one_error_line(loctool("info", head), "head.clf.bz2")


def test_carmen_garbage_nan_and_absurd_beam_counts_are_malformed_lines(loctool, tmp_path):
    f = tmp_path / "x.clf"
    write_carmen(f, n=5)
    rest = "0.0 0.0 0.0 0.0 0.0 0.0 1000.0 nohost 0"
    with open(f, "ab") as fh:
        fh.write(b"FLASER 0 " + rest.encode() + b"\n")
        fh.write(b"FLASER 1 2.0 " + rest.encode() + b"\n")
        fh.write(b"FLASER 99999999999 2.0 " + rest.encode() + b"\n")
        fh.write(b"ODOM nan 0 0 0 0 0 1000.5 nohost 0\n")
        fh.write(b"ODOM 0 0 0 0 0 0 99999999999999999999 nohost 0\n")
        fh.write(b"ROBOTLASER1 0 -1.57 3.14 0.01 81 0.1 0 -3 1 2 3\n")
        fh.write(b"PARAM robot_frontlaser_offset zero\n")
        fh.write(b"\x89\x00\xff\xfe garbage \x01\x02\n" * 3)
    rep = _info(loctool, f)
    assert _counts(rep)["/scan"] == 5
    found = " ".join(rep["findings"])
    assert "9 malformed line(s) skipped" in found, found
    assert "robot_frontlaser_offset 'zero' is not a number" in found
    assert len(rep["skipped"]) == 0


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, mcaps) -> Path:
    out = tmp_path_factory.mktemp("ds") / "ds"
    out.mkdir()
    ingest_log(mcaps["none"], out, ReadOptions())
    return out


def _damage_dataset(src: Path, dst: Path, name: str, edit) -> Path:
    shutil.copytree(src, dst)
    f = dst / name
    f.write_bytes(edit(f.read_bytes()))
    return dst


@pytest.mark.parametrize("name, edit, needles", [
    ("manifest.yaml", lambda b: b.replace(b"streams:", b"streams: |x", 1),
     ("manifest.yaml line", "is not valid YAML", "loctool ingest")),
    ("manifest.yaml", lambda b: b.replace(b"  files:", b"  filez:", 1),
     ("needs a known kind and files with stamps",)),
    ("tf.child.npy", lambda b: b[:-8] + struct.pack("<ii", 999, 999),
     ("tf.child.npy", "frame indices outside")),
    ("scan.offsets.npy", lambda b: b[:-8] + struct.pack("<q", 7),
     ("scan.offsets.npy", "offsets")),
    ("odom.position.npy", lambda b: b[:40] + b"\x00" * 20 + b[60:],
     ("odom.position.npy", "cannot be read")),
    ("imu.stamps.npy", lambda b: b[:-16],
     ("imu.stamps.npy", "cannot be read")),
])
def test_damaged_dataset_folder_is_one_line_naming_the_file(loctool, dataset, tmp_path, name,
                                                            edit, needles):
    bad = _damage_dataset(dataset, tmp_path / "ds", name, edit)
    _one_error_line(loctool("info", bad), *needles)


def test_reader_strict_errors_are_format_errors(bags, tmp_path):
    """The library raises FormatError (not a bare exception) under ingest.strict."""
    def edit(data: bytearray, recs: list[_Rec]) -> None:
        third = [r for r in recs if r.op == 0x05][2]
        data[third.data + 20] ^= 0xFF

    bad = _damaged_copy(bags["bz2"], tmp_path / "b.bag", edit)
    out = tmp_path / "ds"
    out.mkdir()
    with pytest.raises(FormatError, match=r"b\.bag: 1 chunk\(s\) unreadable.*--strict"):
        ingest_log(bad, out, ReadOptions(ingest=IngestConfig(strict=True)))
