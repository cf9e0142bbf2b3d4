"""Log readers behind one protocol; `open_log(path)` picks the reader from the content.

Every reader yields ``(topic, log_time_ns, record)`` where record is one of the frozen
records of :mod:`loctool.pipeline.records` (a list of Transforms for tf messages). Messages of
types loctool does not use are skipped and counted; undecodable ones likewise, with a
finding. Counts come from the file's summary or index where it has one.
"""

from __future__ import annotations

import bz2
import io
import os
import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Protocol

import yaml

from loctool.pipeline.errors import FormatError
from loctool.pipeline.ingest import IngestConfig
from loctool.pipeline.robot import RobotProfile

from .rosmsg import MissingJoints, convert, normalize_msgtype

log = logging.getLogger("loctool")

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0\n"

#: message types loctool turns into records
STREAM_TYPES = {
    "sensor_msgs/msg/LaserScan": "scan",
    "sensor_msgs/msg/PointCloud2": "pointcloud",
    "nav_msgs/msg/Odometry": "odometry",
    "sensor_msgs/msg/JointState": "wheels",
    "sensor_msgs/msg/Imu": "imu",
    "tf2_msgs/msg/TFMessage": "tf",
    "tf/msg/tfMessage": "tf",
    "geometry_msgs/msg/PoseStamped": "ground_truth",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "ground_truth",
}


@dataclass
class TopicInfo:
    """A topic as the log's summary or index describes it."""

    name: str
    msgtype: str
    count: int | None = None  # None: the log does not say without reading it


@dataclass
class Finding:
    """Something wrong or noteworthy in a log (validation in the spirit of rosbag_validate)."""

    severity: str  # "warning" | "error" | "note"
    topic: str | None
    message: str

    def __str__(self) -> str:
        where = f"{self.topic}: " if self.topic else ""
        return f"{self.severity}: {where}{self.message}"


class LogReader(Protocol):
    """What every reader offers."""

    path: Path
    kind: str
    findings: list[Finding]

    def topics(self) -> dict[str, TopicInfo]: ...

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]: ...

    def close(self) -> None: ...


@dataclass
class ReadOptions:
    """What a reader needs from the config."""

    ingest: IngestConfig = field(default_factory=IngestConfig)
    robot: RobotProfile = field(default_factory=RobotProfile)
    ground_truth: Path | None = None  # a TUM file that is the ground truth stream


class ReaderBase:
    """What every reader shares: findings, and use as a context manager."""

    kind = "log"
    path: Path
    findings: list[Finding]

    def close(self) -> None:
        """Release the file (readers that hold none do nothing)."""

    def __enter__(self) -> "ReaderBase":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _RosReader(ReaderBase):
    """Shared decoding for ROS-based logs: raw bytes → rosbags message → record."""

    kind = "ros"

    def __init__(self, path: Path, opts: ReadOptions):
        self.path = path
        self.opts = opts
        self.findings: list[Finding] = []
        self.skipped: dict[str, int] = {}
        self.undecodable: dict[str, int] = {}
        self._bad_reported: set[str] = set()
        self.log_stats: dict[str, list[int]] = {}  # topic -> [count, first, last] log time

    # subclasses: _topics() -> dict[str, TopicInfo]; _raw(topics) -> (topic, type, ns, bytes)
    def topics(self) -> dict[str, TopicInfo]:
        return self._topics()  # type: ignore[attr-defined]

    def codec(self, key: Any) -> tuple[Any, bool]:
        """(typestore, is_cdr) for the raw messages carrying ``key``."""
        raise NotImplementedError

    def deserialize(self, key: Any, msgtype: str, payload: Any) -> Any:
        """One raw payload as a rosbags message object."""
        ts, cdr = self.codec(key)
        return ts.deserialize_cdr(payload, msgtype) if cdr else ts.deserialize_ros1(payload,
                                                                                     msgtype)

    def raw(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, Any, Any]]:
        """(topic, msgtype, log_ns, payload, key) in file order, not decoded."""
        return self._raw(set(topics) if topics is not None else None)  # type: ignore

    def note_log_time(self, topic: str, log_ns: int) -> None:
        """Keep count, first and last log time of a topic (for info's rates)."""
        st = self.log_stats.get(topic)
        if st is None:
            self.log_stats[topic] = [1, log_ns, log_ns]
        else:
            st[0] += 1
            if log_ns < st[1]:
                st[1] = log_ns
            if log_ns > st[2]:
                st[2] = log_ns

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        use_log = self.opts.ingest.time_source == "log"
        lj, rj = self.opts.robot.left_wheel_joint, self.opts.robot.right_wheel_joint
        for topic, msgtype, log_ns, data, key in self.raw(topics):
            self.note_log_time(topic, log_ns)
            if msgtype not in STREAM_TYPES:
                self.skipped[topic] = self.skipped.get(topic, 0) + 1
                continue
            try:
                msg = self.deserialize(key, msgtype, data)
                rec = convert(msgtype, msg, log_ns, use_log, static=topic == "/tf_static",
                              left_joint=lj, right_joint=rj)
            except Exception as err:  # a lying schema, truncated payload, missing joints
                self.reject(topic, msgtype, log_ns, err)
                continue
            if rec is not None:
                yield topic, log_ns, rec

    def reject(self, topic: str, msgtype: str, log_ns: int, err: Exception) -> None:
        """Count a message that cannot become a record, with one finding per topic."""
        if isinstance(err, MissingJoints):
            self.skipped[topic] = self.skipped.get(topic, 0) + 1
            text = (f"{err}: not read as wheel encoders (set robot.left_wheel_joint and "
                    "robot.right_wheel_joint)")
            severity = "note"
        else:
            self.undecodable[topic] = self.undecodable.get(topic, 0) + 1
            text = (f"message at log time {log_ns} cannot be decoded as {msgtype} "
                    f"({type(err).__name__}: {err}); such messages are skipped and counted")
            severity = "warning"
        if topic not in self._bad_reported:
            self._bad_reported.add(topic)
            self.findings.append(Finding(severity, topic, text))


# --------------------------------------------------------------------------------------------
# MCAP (single files, rosbag2 folders with mcap storage, folders of split .mcap files)

class McapReader(_RosReader):
    """MCAP with ROS 2 (CDR) or ROS 1 encodings, through the `mcap` library."""

    kind = "mcap"

    def __init__(self, path: Path, opts: ReadOptions, files: list[Path] | None = None,
                 expected: dict[str, int] | None = None, rebuilt: bool = False):
        super().__init__(path, opts)
        self.files = files or [path]
        self.expected = expected  # per-topic counts from a metadata.yaml
        self.rebuilt = rebuilt
        self._typestores: dict[str, Any] = {}
        self._keys: dict[tuple[str, int], tuple[tuple[Any, str], str]] = {}
        self._summaries = []
        self._types: dict[str, str] = {}
        self._enc: dict[str, str] = {}
        starts = []
        for f in self.files:
            s = self._summary(f)
            self._summaries.append(s)
            starts.append(s.statistics.message_start_time if s is not None and s.statistics
                          else 0)
        if len(self.files) > 1:  # read as one bag, files ordered by their start time
            order = sorted(range(len(self.files)), key=lambda i: (starts[i], str(self.files[i])))
            self.files = [self.files[i] for i in order]
            self._summaries = [self._summaries[i] for i in order]
        if rebuilt:
            self.findings.append(Finding("note", None, f"no metadata.yaml: read {len(self.files)}"
                                         " .mcap files as one bag, ordered by start time "
                                         "(metadata rebuilt)"))

    def _summary(self, f: Path) -> Any:
        from mcap.reader import make_reader

        try:
            with open(f, "rb") as fh:
                return make_reader(fh).get_summary()
        except Exception:
            return None

    def _topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        if all(s is not None for s in self._summaries):
            for s in self._summaries:
                counts = s.statistics.channel_message_counts if s.statistics else {}
                for cid, ch in s.channels.items():
                    sch = s.schemas.get(ch.schema_id)
                    mt = normalize_msgtype(sch.name) if sch else ""
                    info = out.setdefault(ch.topic, TopicInfo(ch.topic, mt, 0))
                    info.count = (info.count or 0) + counts.get(cid, 0)
            return out
        # no summary: the only way to know is to read every record once
        for topic, mt, *_ in self._raw(None, count_only=True):
            info = out.setdefault(topic, TopicInfo(topic, mt, 0))
            info.count = (info.count or 0) + 1
        return out

    def _typestore_for(self, schema: Any, encoding: str) -> Any:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        key = f"{schema.id}:{schema.name}:{hash(schema.data)}"
        ts = self._typestores.get(key)
        if ts is None:
            ts = get_typestore(Stores.ROS1_NOETIC if encoding == "ros1" else Stores.ROS2_HUMBLE)
            if schema.data:
                try:
                    ts.register(get_types_from_msg(schema.data.decode(), schema.name))
                except Exception as err:
                    self.findings.append(Finding("warning", None, f"schema {schema.name} cannot "
                                                 f"be parsed ({err}); using the built-in one"))
            self._typestores[key] = ts
        return ts

    def _raw(self, wanted: set[str] | None, count_only: bool = False
             ) -> Iterator[tuple[str, str, int, Any, Any]]:
        # every file is walked record by record: mcap's SeekingReader holds O(messages)
        # memory, this holds one chunk; a truncated file yields what is intact
        n_read = 0
        keys = self._keys
        for f, summary in zip(self.files, self._summaries):
            scan = _McapScan(f)
            fs = str(f)
            for schema, channel, message in scan.messages():
                if wanted is not None and channel.topic not in wanted:
                    continue
                n_read += 1
                km = keys.get((fs, channel.id))
                if km is None:
                    km = self._key(f, schema, channel)
                yield channel.topic, km[1], message.log_time, message.data, km[0]
            if scan.error is not None and not count_only:
                self._truncated(f, scan, n_read)

    def _key(self, f: Path, schema: Any, channel: Any) -> tuple[tuple[Any, str], str]:
        """(key, msgtype), one key object per channel so batches compare keys by identity."""
        k = (str(f), channel.id)
        km = self._keys.get(k)
        if km is None:
            mt = normalize_msgtype(schema.name) if schema else ""
            km = self._keys[k] = ((schema, channel.message_encoding), mt)
        return km

    def _truncated(self, f: Path, scan: "_McapScan", n_read: int) -> None:
        lost = ""
        if self.expected is not None:
            lost_n = max(0, sum(self.expected.values()) - n_read)
            lost = f"; {lost_n} message(s) lost of the metadata's count"
        msg = (f"{f.name} is truncated or corrupt after byte {scan.intact_bytes} "
               f"({scan.error}); last intact message at log time {scan.last_log_time}{lost}")
        if self.opts.ingest.strict:
            raise FormatError(f"{msg} (--strict)")
        self.findings.append(Finding("warning", None, msg))
        log.warning(msg)

    def codec(self, key: Any) -> tuple[Any, bool]:
        schema, enc = key
        if enc not in ("cdr", "ros1"):
            raise ValueError(f"message encoding {enc!r} is not ROS")
        return self._typestore_for(schema, enc), enc == "cdr"

    def summary_is_missing(self) -> bool:
        return any(s is None for s in self._summaries)


class _McapScan:
    """Record-by-record reading of an MCAP without (usable) summary, as `mcap recover` does.

    Top-level records are walked by their length prefix; the records inside each chunk are
    parsed with mcap's own StreamReader. A truncated file yields every intact message, also
    those inside a partly written uncompressed chunk, then records where it stopped.
    """

    def __init__(self, path: Path):
        self.path = path
        self.error: str | None = None
        self.intact_bytes = 0
        self.last_log_time: int | None = None

    def messages(self) -> Iterator[tuple[Any, Any, Any]]:
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}

        def parse(buf: bytes) -> Iterator[tuple[Any, Any, Any]]:
            bio = io.BytesIO(buf)
            try:
                for rec in StreamReader(bio, skip_magic=True, validate_crcs=False).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message) and rec.channel_id in channels:
                        ch = channels[rec.channel_id]
                        self.last_log_time = rec.log_time
                        yield schemas.get(ch.schema_id), ch, rec
            except Exception as err:
                if bio.tell() < len(buf) and self.error is None:  # a truncated chunk's end
                    self.error = f"{type(err).__name__} inside a record"

        with open(self.path, "rb") as fh:
            end = os.fstat(fh.fileno()).st_size
            pos = len(MCAP_MAGIC)
            fh.seek(pos)
            while pos + 9 <= end:
                head = fh.read(9)
                op = head[0]
                (ln,) = struct.unpack_from("<Q", head, 1)
                body_end = pos + 9 + ln
                truncated = body_end > end
                if op == 0x02 or op == 0x0F:  # footer, data end: done
                    return
                if op == 0x06:  # chunk: only one chunk is in memory at a time
                    body = fh.read(min(ln, end - pos - 9))
                    if len(body) < 32:
                        self.error = "EndOfFile in a chunk header"
                        return
                    (clen,) = struct.unpack_from("<I", body, 28)
                    comp = body[32:32 + clen].decode()
                    inner = body[32 + clen + 8:]
                    if comp:
                        if truncated:
                            self.error = f"EndOfFile in a {comp} chunk"
                            return
                        inner = _decompress(comp, inner)
                    yield from parse(inner)
                elif op in (0x03, 0x04, 0x05):
                    body = fh.read(min(ln, end - pos - 9))
                    if truncated:
                        self.error = "EndOfFile in a record"
                        return
                    yield from parse(head + body)
                else:
                    fh.seek(min(body_end, end))
                if truncated:
                    self.error = self.error or "EndOfFile in a chunk"
                    self.intact_bytes = pos
                    return
                pos = body_end
                self.intact_bytes = pos
            self.error = "EndOfFile in a record header" if pos < end else "EndOfFile: no footer"


def _decompress(comp: str, buf: bytes) -> bytes:
    if comp == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(buf, max_output_size=1 << 32)
    if comp == "lz4":
        import lz4.frame

        return lz4.frame.decompress(buf)
    raise FormatError(f"MCAP chunk compression {comp!r} is not supported")


# --------------------------------------------------------------------------------------------
# ROS 1 bags and ROS 2 sqlite3 bags (rosbags)

class Ros1Reader(_RosReader):
    """ROS 1 bag v2.0 through rosbags; a malformed index falls back to reading chunks."""

    kind = "ros1"

    def __init__(self, path: Path, opts: ReadOptions):
        super().__init__(path, opts)
        from rosbags.rosbag1 import Reader

        self._reader: Any = None
        self._fallback = False
        try:
            self._reader = Reader(path)
            self._reader.open()
        except Exception as err:
            self._reader = None
            self._fallback = True
            self.findings.append(Finding("warning", None, f"bag index unreadable ({err}); "
                                         "read the chunks in file order instead"))
            log.warning("%s: index unreadable (%s); reading chunks in order", path, err)
        self._typestores: dict[str, Any] = {}

    def _topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        if self._reader is not None:
            for c in self._reader.connections:
                info = out.setdefault(c.topic, TopicInfo(c.topic, c.msgtype, 0))
                info.count = (info.count or 0) + c.msgcount
            return out
        for topic, mt, *_ in _scan_ros1_chunks(self.path):
            info = out.setdefault(topic, TopicInfo(topic, mt, 0))
            info.count = (info.count or 0) + 1
        return out

    def _typestore(self, msgtype: str, msgdef: str) -> Any:
        ts = self._typestores.get(msgtype)
        if ts is None:
            from rosbags.typesys import Stores, get_types_from_msg, get_typestore

            ts = get_typestore(Stores.ROS1_NOETIC)
            try:
                ts.register(get_types_from_msg(msgdef, msgtype))
            except Exception:
                pass
            self._typestores[msgtype] = ts
        return ts

    def _raw(self, wanted: set[str] | None) -> Iterator[tuple[str, str, int, Any]]:
        if self._reader is not None:
            conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
            keys = {id(c): (c.msgtype, c.msgdef.data if hasattr(c.msgdef, "data") else c.msgdef)
                    for c in conns}
            for c, ts, raw in self._reader.messages(connections=conns):
                yield c.topic, c.msgtype, ts, raw, keys[id(c)]
            return
        keys2: dict[tuple[str, str], tuple[str, str]] = {}
        for topic, mt, ts, (_, msgdef, raw) in _scan_ros1_chunks(self.path, with_defs=True):
            if wanted is None or topic in wanted:
                yield topic, mt, ts, raw, keys2.setdefault((mt, msgdef), (mt, msgdef))

    def codec(self, key: Any) -> tuple[Any, bool]:
        return self._typestore(*key), False

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()


def _ros1_header(buf: bytes) -> dict[str, bytes]:
    fields = {}
    i = 0
    while i + 4 <= len(buf):
        (n,) = struct.unpack_from("<I", buf, i)
        i += 4
        key, _, val = buf[i:i + n].partition(b"=")
        fields[key.decode()] = val
        i += n
    return fields


def _scan_ros1_chunks(path: Path, with_defs: bool = False
                      ) -> Iterator[tuple[str, str, int, Any]]:
    """Read a ROS 1 bag's records in file order, ignoring its index (malformed-index fallback)."""
    conns: dict[int, tuple[str, str, str]] = {}
    with open(path, "rb") as fh:
        data = fh.read()
    if not data.startswith(ROS1_MAGIC):
        raise FormatError(f"{path} is not a ROS 1 bag v2.0")

    def records(buf: bytes, start: int) -> Iterator[tuple[dict[str, bytes], bytes]]:
        i = start
        while i + 4 <= len(buf):
            (hl,) = struct.unpack_from("<I", buf, i)
            if i + 4 + hl + 4 > len(buf):
                return
            header = _ros1_header(buf[i + 4:i + 4 + hl])
            (dl,) = struct.unpack_from("<I", buf, i + 4 + hl)
            body = buf[i + 8 + hl:i + 8 + hl + dl]
            i += 8 + hl + dl
            yield header, body

    def handle(header: dict[str, bytes], body: bytes) -> Iterator[tuple[str, str, int, Any]]:
        op = header.get("op", b"\x00")[0]
        if op == 0x07:  # connection
            cid = struct.unpack("<I", header["conn"])[0]
            h = _ros1_header(body)
            mt = normalize_msgtype(h.get("type", b"").decode())
            conns[cid] = (header["topic"].decode(), mt, h.get("message_definition", b"").decode())
        elif op == 0x02:  # message data
            cid = struct.unpack("<I", header["conn"])[0]
            sec, nsec = struct.unpack("<II", header["time"])
            if cid in conns:
                topic, mt, msgdef = conns[cid]
                yield topic, mt, sec * 1_000_000_000 + nsec, (mt, msgdef, body) if with_defs \
                    else body

    for header, body in records(data, len(ROS1_MAGIC)):
        if header.get("op", b"\x00")[0] == 0x05:  # chunk
            comp = header.get("compression", b"none").decode()
            if comp == "bz2":
                body = bz2.decompress(body)
            elif comp == "lz4":
                import lz4.frame

                body = lz4.frame.decompress(body)
            elif comp != "none":
                raise FormatError(f"{path}: chunk compression {comp!r} not supported")
            for h2, b2 in records(body, 0):
                yield from handle(h2, b2)
        else:
            yield from handle(header, body)


class Ros2SqliteReader(_RosReader):
    """ROS 2 bag folder with sqlite3 storage (possibly split), through rosbags."""

    kind = "ros2"

    def __init__(self, path: Path, opts: ReadOptions):
        super().__init__(path, opts)
        from rosbags.rosbag2 import Reader
        from rosbags.typesys import Stores, get_typestore

        try:
            self._reader = Reader(path)
            self._reader.open()
        except Exception as err:
            raise FormatError(f"cannot read ROS 2 bag {path}: {err}") from err
        self._ts = get_typestore(Stores.ROS2_HUMBLE)
        self._registered: set[str] = set()

    def _topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        for c in self._reader.connections:
            info = out.setdefault(c.topic, TopicInfo(c.topic, c.msgtype, 0))
            info.count = (info.count or 0) + c.msgcount
        return out

    def _raw(self, wanted: set[str] | None) -> Iterator[tuple[str, str, int, Any]]:
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        for c in conns:
            if c.msgtype not in self._registered and c.msgtype not in self._ts.types:
                from rosbags.typesys import get_types_from_msg

                md = getattr(c, "msgdef", None)
                text = getattr(md, "data", md) if md is not None else ""
                if text:
                    try:
                        self._ts.register(get_types_from_msg(text, c.msgtype))
                    except Exception:
                        pass
            self._registered.add(c.msgtype)
        for c, ts, raw in self._reader.messages(connections=conns):
            yield c.topic, c.msgtype, ts, raw, None

    def codec(self, key: Any) -> tuple[Any, bool]:
        return self._ts, True

    def close(self) -> None:
        self._reader.close()


# --------------------------------------------------------------------------------------------
# choosing the reader from the content

def _read_metadata(folder: Path) -> dict[str, Any]:
    try:
        meta = yaml.safe_load((folder / "metadata.yaml").read_text())
        return meta["rosbag2_bagfile_information"]
    except Exception as err:
        raise FormatError(f"{folder}/metadata.yaml is not a rosbag2 metadata file ({err})") \
            from err


def sniff(path: Path) -> str:
    """The kind of log at ``path``: mcap, ros1, ros2, mcap-folder, carmen or dataset."""
    if not path.exists():
        raise FormatError(f"{path} does not exist")
    if path.is_dir():
        if (path / "manifest.yaml").is_file():
            return "dataset"
        if (path / "metadata.yaml").is_file():
            return "ros2"
        if sorted(path.glob("*.mcap")):
            return "mcap-folder"
        raise FormatError(f"{path} is a folder but not a bag: no metadata.yaml, no .mcap files, "
                          "no loctool manifest.yaml")
    if path.stat().st_size == 0:
        raise FormatError(f"{path} is empty (0 bytes)")
    with open(path, "rb") as fh:
        head = fh.read(64)
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if head.startswith(b"SQLite format 3") and (path.parent / "metadata.yaml").is_file():
        return "ros2-file"
    if head.startswith(b"BZh") or head.startswith(b"\x1f\x8b") or _looks_carmen(head):
        return "carmen"
    raise FormatError(f"{path}: unknown log format (not MCAP, ROS 1 bag, ROS 2 bag, CARMEN "
                      "log or loctool dataset)")


def _looks_carmen(head: bytes) -> bool:
    try:
        text = head.decode("ascii")
    except UnicodeDecodeError:
        return False
    word = text.lstrip().split(" ", 1)[0].split("\n", 1)[0]
    return word in ("#", "FLASER", "ODOM", "PARAM", "ROBOTLASER1", "RLASER", "SYNC", "TRUEPOS",
                    "RAWLASER1", "NEWLASER") or text.startswith("#")


def open_log(path: Path | str, opts: ReadOptions | None = None) -> Any:
    """The reader for the log at ``path`` (chosen by content, not only by extension)."""
    path = Path(path)
    opts = opts or ReadOptions()
    kind = sniff(path)
    if kind == "mcap":
        return McapReader(path, opts)
    if kind == "ros1":
        return Ros1Reader(path, opts)
    if kind == "ros2-file":
        path, kind = path.parent, "ros2"
    if kind == "ros2":
        meta = _read_metadata(path)
        storage = meta.get("storage_identifier", "sqlite3")
        expected = {t["topic_metadata"]["name"]: int(t["message_count"])
                    for t in meta.get("topics_with_message_count", [])}
        if storage == "mcap":
            files = [path / f for f in meta.get("relative_file_paths", [])]
            missing = [f for f in files if not f.exists()]
            if missing:
                raise FormatError(f"{path}: metadata.yaml lists {missing[0].name}, which is "
                                  "missing")
            return McapReader(path, opts, files=files, expected=expected)
        return Ros2SqliteReader(path, opts)
    if kind == "mcap-folder":
        return McapReader(path, opts, files=sorted(path.glob("*.mcap")), rebuilt=True)
    if kind == "carmen":
        from .carmen import CarmenReader

        return CarmenReader(path, opts)
    if kind == "dataset":
        from .dataset import DatasetReader

        return DatasetReader(path, opts)
    raise FormatError(f"{path}: unsupported log kind {kind}")  # pragma: no cover
