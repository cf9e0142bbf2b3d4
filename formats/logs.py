"""Log readers behind one protocol; `open_log(path)` picks the reader from the content.

Every reader yields ``(topic, log_time_ns, record)`` where record is one of the frozen
records of :mod:`loctool.pipeline.records` (a list of Transforms for tf messages). Messages of
types loctool does not use are skipped and counted; undecodable ones likewise, with a
finding. Counts come from the file's summary or index where it has one.

A damaged log is read as far as it is intact: an MCAP chunk that fails its CRC or does not
decompress is skipped, a ROS 1 bag is walked past a malformed record to the next valid one,
and the loss is one finding (`ReaderBase.damaged`), or the error under ``ingest.strict``.
"""

from __future__ import annotations

import bz2
import io
import mmap
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import yaml
from loctool.pipeline.errors import FormatError
from loctool.pipeline.ingest import IngestConfig
from loctool.pipeline.robot import RobotProfile

from .rosmsg import MissingJoints, convert, normalize_msgtype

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
        return one_line(f"{self.severity}: {where}{self.message}", limit=1000)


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


def one_line(err: BaseException | str, limit: int = 200) -> str:
    """A foreign error's text as one short line (YAML and sqlite errors span several)."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= limit else text[:limit - 3] + "..."


def printable(name: str) -> str:
    """A name read from a log (topic, type) with control characters escaped: a damaged
    name stays one line wherever it is printed."""
    return name if name.isprintable() else name.encode("unicode_escape").decode("ascii")


class ReaderBase:
    """What every reader shares: findings, damage reports, use as a context manager."""

    kind = "log"
    path: Path
    opts: ReadOptions
    findings: list[Finding]

    def damaged(self, msg: str) -> None:
        """Report damage to the log: a warning finding, or with ``--strict`` the error."""
        if self.opts.ingest.strict:
            raise FormatError(f"{msg} (--strict)")
        self.findings.append(Finding("warning", None, msg))

    def close(self) -> None:
        """Release the file (readers that hold none do nothing)."""

    def __enter__(self) -> ReaderBase:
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

_ROS_ENCODINGS = ("cdr", "ros1")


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
        self._keys: dict[tuple[str, int], tuple[tuple[Any, str], str, str]] = {}
        self._summaries: list[Any] = []
        self._foreign: set[str] = set()  # topics whose encoding is not ROS (already reported)
        starts = []
        for f in self.files:
            s, severity, problem = _mcap_summary(f)
            if problem:
                if severity == "warning":
                    self.damaged(f"{f.name}: {problem}")
                else:
                    self.findings.append(Finding(severity, None, f"{f.name}: {problem}"))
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

    def _topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        if all(s is not None and s.statistics is not None for s in self._summaries):
            for s in self._summaries:
                counts = s.statistics.channel_message_counts
                for cid, ch in s.channels.items():
                    sch = s.schemas.get(ch.schema_id)
                    mt = printable(normalize_msgtype(sch.name)) if sch else ""
                    topic = printable(ch.topic)
                    info = out.setdefault(topic, TopicInfo(topic, mt, 0))
                    info.count = (info.count or 0) + counts.get(cid, 0)
                    self._foreign_encoding(ch)
            return out
        # no summary: the only way to know is to read every record once
        for topic, mt, *_ in self._raw(None, count_only=True):
            info = out.setdefault(topic, TopicInfo(topic, mt, 0))
            info.count = (info.count or 0) + 1
        return out

    def _foreign_encoding(self, channel: Any) -> bool:
        """True (and one finding per topic) when a channel's messages are not ROS encoded."""
        enc = channel.message_encoding
        if enc in _ROS_ENCODINGS:
            return False
        topic = printable(channel.topic)
        if topic not in self._foreign:
            self._foreign.add(topic)
            self.findings.append(Finding("warning", topic, (
                f"message encoding {enc!r} is not ROS (cdr or ros1): its messages are skipped "
                "and counted as undecodable")))
        return True

    def _typestore_for(self, schema: Any, encoding: str) -> Any:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        key = f"{schema.id}:{schema.name}:{hash(schema.data)}"
        ts = self._typestores.get(key)
        if ts is None:
            ts = get_typestore(Stores.ROS1_NOETIC if encoding == "ros1" else Stores.ROS2_HUMBLE)
            if schema.data:
                try:
                    ts.register(get_types_from_msg(schema.data.decode(), schema.name))
                except Exception as err:  # a damaged or odd schema: the built-in type is used
                    self.findings.append(Finding("warning", None, f"schema {schema.name} cannot "
                                                 f"be parsed ({one_line(err)}); using the "
                                                 "built-in one"))
            self._typestores[key] = ts
        return ts

    def _raw(self, wanted: set[str] | None, count_only: bool = False
             ) -> Iterator[tuple[str, str, int, Any, Any]]:
        # every file is walked record by record: mcap's SeekingReader holds O(messages)
        # memory, this holds one chunk; a truncated file yields what is intact
        n_read = 0
        keys = self._keys
        for f, summary in zip(self.files, self._summaries):
            scan = _McapScan(f, summary)
            fs = str(f)
            for schema, channel, message in scan.messages():
                km = keys.get((fs, channel.id))
                if km is None:
                    km = self._key(f, schema, channel)
                key, msgtype, topic = km
                if wanted is not None and topic not in wanted:
                    continue
                if not count_only and key[1] not in _ROS_ENCODINGS:
                    self._foreign_encoding(channel)
                    self.note_log_time(topic, message.log_time)
                    self.undecodable[topic] = self.undecodable.get(topic, 0) + 1
                    continue
                n_read += 1
                yield topic, msgtype, message.log_time, message.data, key
            if not count_only:
                self._report_scan(f, scan, n_read)

    def _key(self, f: Path, schema: Any, channel: Any) -> tuple[tuple[Any, str], str, str]:
        """(key, msgtype, topic) of a channel: one key object per channel, so batches compare
        keys by identity."""
        k = (str(f), channel.id)
        km = self._keys.get(k)
        if km is None:
            mt = printable(normalize_msgtype(schema.name)) if schema else ""
            km = self._keys[k] = ((schema, channel.message_encoding), mt,
                                  printable(channel.topic))
        return km

    def _report_scan(self, f: Path, scan: _McapScan, n_read: int) -> None:
        """Findings for one walked file: truncation, skipped chunks and stretches, losses."""
        if scan.error is not None:
            lost = ""
            if self.expected is not None:
                lost_n = max(0, sum(self.expected.values()) - n_read)
                lost = f"; {lost_n} message(s) lost of the metadata's count"
            self.damaged(f"{f.name} is truncated or corrupt after byte {scan.intact_bytes} "
                         f"({scan.error}); last intact message at log time "
                         f"{scan.last_log_time}{lost}")
        if scan.bad_chunks:
            where = "; ".join(
                f"byte {pos}" + (f", {n} message(s) per its message index" if n is not None
                                 else "") + f": {why}" for pos, why, n in scan.bad_chunks[:3])
            more = f"; {len(scan.bad_chunks) - 3} more" if len(scan.bad_chunks) > 3 else ""
            self.damaged(f"{f.name}: {len(scan.bad_chunks)} chunk(s) fail their CRC or do not "
                         f"decompress and were skipped ({where}{more})")
        if scan.skipped:
            a, b = scan.skipped[0]
            self.damaged(f"{f.name}: {len(scan.skipped)} stretch(es) of records that do not "
                         f"parse were skipped, the first bytes {a}-{b}; reading resumed at the "
                         "next chunk the summary lists")
        if scan.orphans:
            self.damaged(f"{f.name}: {scan.orphans} message(s) on channels without a readable "
                         "channel record were skipped")

    def codec(self, key: Any) -> tuple[Any, bool]:
        schema, enc = key
        if enc not in _ROS_ENCODINGS:
            raise ValueError(f"message encoding {enc!r} is not ROS")
        return self._typestore_for(schema, enc), enc == "cdr"

    def summary_is_missing(self) -> bool:
        return any(s is None for s in self._summaries)


_FOOTER_TAIL = 1 + 8 + 8 + 8 + 4  # footer record: opcode, length, three fields


def _mcap_summary(path: Path) -> tuple[Any, str, str]:
    """(summary or None, severity, problem): the summary section when the file ends in a
    whole footer and trailing magic and the summary passes its CRC; else what is wrong
    ("warning": damage; "note": written without a summary)."""
    from mcap.reader import make_reader

    nosum = "counts come from reading every message"
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        footer_pos = size - len(MCAP_MAGIC) - _FOOTER_TAIL
        if footer_pos < len(MCAP_MAGIC):
            return None, "warning", (f"only {size} bytes: no footer or trailing magic (the "
                                     "file is cut or was never closed)")
        fh.seek(footer_pos)
        tail = fh.read(_FOOTER_TAIL + len(MCAP_MAGIC))
        if tail[_FOOTER_TAIL:] != MCAP_MAGIC:
            return None, "warning", ("no trailing magic: the file is cut or was never closed "
                                     f"(summary ignored; {nosum})")
        op, ln, summary_start, _, crc = struct.unpack_from("<BQQQI", tail)
        if op != 0x02 or ln != _FOOTER_TAIL - 9:
            return None, "warning", f"no footer record before the trailing magic ({nosum})"
        if summary_start == 0:
            return None, "note", f"written without a summary section ({nosum})"
        if not len(MCAP_MAGIC) <= summary_start < footer_pos:
            return None, "warning", (f"the footer's summary_start {summary_start} lies outside "
                                     f"the file (summary ignored; {nosum})")
        if crc:
            fh.seek(summary_start)
            if zlib.crc32(fh.read(footer_pos + _FOOTER_TAIL - 4 - summary_start)) != crc:
                return None, "warning", ("the summary section fails its CRC (summary ignored; "
                                         f"{nosum})")
        try:
            fh.seek(0)
            return make_reader(fh).get_summary(), "", ""
        except Exception as err:  # mcap raises several kinds on a summary it cannot parse
            return None, "warning", (f"the summary section does not parse ({one_line(err)}; "
                                     f"{nosum})")


#: top-level record opcodes of the MCAP format (0x80 and up are user extensions)
_MCAP_OPS = frozenset(range(0x01, 0x10))


def _mcap_chunk_records(body: bytes) -> bytes:
    """A whole Chunk record's inner records, decompressed and checked against the chunk's
    uncompressed_crc by mcap itself; raises when the chunk is damaged."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk
    from mcap.stream_reader import get_chunk_data_stream

    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    if chunk.compression not in ("", "zstd", "lz4"):
        raise ValueError(f"unknown compression {chunk.compression[:20]!r}")
    if chunk.uncompressed_size > 1 << 32:
        raise ValueError(f"uncompressed_size {chunk.uncompressed_size} is absurd")
    stream, n = get_chunk_data_stream(chunk, validate_crc=True)
    return stream.read(n)


class _McapScan:
    """Record-by-record reading of an MCAP, as `mcap recover` does.

    Top-level records are walked by their length prefix; each whole chunk is decompressed and
    checked against its CRC (mcap's own check) and its records parsed with mcap's
    StreamReader. A damaged chunk is skipped and counted with the messages its message index
    lists; where the summary lists the chunks, a stretch that does not parse is skipped to the
    next chunk. A truncated file yields every intact message, also those inside a partly
    written uncompressed chunk, then records where it stopped.
    """

    def __init__(self, path: Path, summary: Any = None):
        self.path = path
        self.summary = summary
        self.error: str | None = None
        self.intact_bytes = 0
        self.last_log_time: int | None = None
        self.bad_chunks: list[list[Any]] = []        # [byte offset, why, messages or None]
        self.skipped: list[tuple[int, int]] = []     # stretches jumped over (first, next)
        self.orphans = 0                             # messages of channels never defined

    def messages(self) -> Iterator[tuple[Any, Any, Any]]:
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        s = self.summary
        # the summary's schemas and channels: messages stay readable when the chunk that
        # defined their channel is lost
        schemas: dict[int, Any] = dict(s.schemas) if s is not None else {}
        channels: dict[int, Any] = dict(s.channels) if s is not None else {}
        starts = sorted(c.chunk_start_offset for c in s.chunk_indexes) if s is not None else []
        known = set(starts)

        def parse(buf: bytes) -> Iterator[tuple[Any, Any, Any]]:
            bio = io.BytesIO(buf)
            try:
                for rec in StreamReader(bio, skip_magic=True, validate_crcs=False).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        ch = channels.get(rec.channel_id)
                        if ch is None:
                            self.orphans += 1
                            continue
                        self.last_log_time = rec.log_time
                        yield schemas.get(ch.schema_id), ch, rec
            except Exception as err:  # mcap raises several kinds at a record cut short
                if bio.tell() < len(buf) and self.error is None:  # a truncated chunk's end
                    self.error = f"{type(err).__name__} inside a record"

        def resync(pos: int) -> int | None:
            nxt = next((p for p in starts if p > pos), None)
            if nxt is not None:
                self.skipped.append((pos, nxt))
            return nxt

        with open(self.path, "rb") as fh:
            end = os.fstat(fh.fileno()).st_size
            pos = len(MCAP_MAGIC)
            fh.seek(pos)
            counting: list[Any] | None = None  # the bad chunk whose message indexes follow
            while pos + 9 <= end:
                head = fh.read(9)
                op = head[0]
                (ln,) = struct.unpack_from("<Q", head, 1)
                body_end = pos + 9 + ln
                truncated = body_end > end
                if op == 0x02 or op == 0x0F:  # footer, data end: done
                    return
                if starts and (op not in _MCAP_OPS and op < 0x80 or truncated
                               or op == 0x06 and pos not in known):
                    # a whole file (it has a summary) derailed: go on at the next chunk
                    nxt = resync(pos)
                    if nxt is None:
                        self.error = f"a record at byte {pos} that does not parse"
                        self.intact_bytes = pos
                        return
                    pos = nxt
                    fh.seek(pos)
                    continue
                if op == 0x06:  # chunk: only one chunk is in memory at a time
                    counting = None
                    body = fh.read(min(ln, end - pos - 9))
                    if truncated:
                        yield from self._partial_chunk(body, parse)
                        self.intact_bytes = pos
                        return
                    try:
                        inner = _mcap_chunk_records(body)
                    except Exception as err:  # CRC mismatch, zstd/lz4 errors, cut fields
                        counting = [pos, one_line(err), None]
                        self.bad_chunks.append(counting)
                    else:
                        yield from parse(inner)
                elif op == 0x07 and counting is not None:  # the bad chunk's message index
                    counting[2] = (counting[2] or 0) + max(0, (ln - 6) // 16)
                    fh.seek(min(body_end, end))
                elif op in (0x03, 0x04, 0x05):
                    counting = None
                    body = fh.read(min(ln, end - pos - 9))
                    if truncated:
                        self.error = "EndOfFile in a record"
                        self.intact_bytes = pos
                        return
                    yield from parse(head + body)
                else:
                    counting = None
                    fh.seek(min(body_end, end))
                if truncated:
                    self.error = self.error or "EndOfFile in a record"
                    self.intact_bytes = pos
                    return
                pos = body_end
                self.intact_bytes = pos
            self.error = "EndOfFile in a record header" if pos < end else "EndOfFile: no footer"

    def _partial_chunk(self, body: bytes, parse: Any) -> Iterator[tuple[Any, Any, Any]]:
        """The intact messages of a chunk the file ends inside (uncompressed chunks only)."""
        if len(body) < 32:
            self.error = "EndOfFile in a chunk header"
            return
        (clen,) = struct.unpack_from("<I", body, 28)
        comp = bytes(body[32:32 + clen]).decode("utf-8", "replace")
        if comp:
            self.error = f"EndOfFile in a {comp} chunk"
            return
        yield from parse(body[32 + clen + 8:])
        self.error = self.error or "EndOfFile in a chunk"


# --------------------------------------------------------------------------------------------
# ROS 1 bags: loctool's own record walker (ROS bag format v2.0), resynchronising past damage

#: record op codes of the ROS bag v2.0 format, and the header fields each must carry
#: (field name -> byte size, None for a string)
_ROS1_FIELDS: dict[int, dict[bytes, int | None]] = {
    0x02: {b"conn": 4, b"time": 8},                                     # message data
    0x03: {b"index_pos": 8, b"conn_count": 4, b"chunk_count": 4},       # bag header
    0x04: {b"ver": 4, b"conn": 4, b"count": 4},                         # index data
    0x05: {b"compression": None, b"size": 4},                           # chunk
    0x06: {b"ver": 4, b"chunk_pos": 8, b"start_time": 8, b"end_time": 8,
           b"count": 4},                                                # chunk info
    0x07: {b"conn": 4, b"topic": None},                                 # connection
}
_ROS1_NAMES = {0x02: "message", 0x03: "bag header", 0x04: "index-data", 0x05: "chunk",
               0x06: "chunk-info", 0x07: "connection"}
_ROS1_COMPRESSION = (b"none", b"bz2", b"lz4")
_ROS1_MAX_HEADER = 1 << 16  # record headers hold a few short fields (the definitions are data)
_ROS1_OP_FIELD = b"\x04\x00\x00\x00op="  # the 4-byte "op=X" field every record header carries
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


@dataclass
class _Ros1Record:
    """One record of a bag: its op, header fields and where its data lies."""

    op: int
    fields: dict[bytes, bytes]
    start: int
    data: int
    end: int

    def u32(self, name: bytes) -> int:
        return int(_U32.unpack(self.fields[name])[0])

    def u64(self, name: bytes) -> int:
        return int(_U64.unpack(self.fields[name])[0])


def _ros1_record(buf: Any, pos: int, end: int, ops: Iterable[int] = _ROS1_FIELDS
                 ) -> _Ros1Record | None:
    """The record at ``buf[pos:]`` if its header parses and its fields are sane, else None."""
    if pos < 0 or pos + 8 > end:
        return None
    (hl,) = _U32.unpack_from(buf, pos)
    if hl < 8 or hl > _ROS1_MAX_HEADER or pos + 8 + hl > end:
        return None
    fields: dict[bytes, bytes] = {}
    i, stop = pos + 4, pos + 4 + hl
    while i < stop:
        if i + 4 > stop:
            return None
        (n,) = _U32.unpack_from(buf, i)
        i += 4
        eq = buf.find(b"=", i, i + n) if 0 < n <= stop - i else -1
        if eq < 0:
            return None
        fields[bytes(buf[i:eq])] = bytes(buf[eq + 1:i + n])
        i += n
    op_raw = fields.get(b"op", b"")
    op = op_raw[0] if len(op_raw) == 1 else -1
    if op not in ops or op not in _ROS1_FIELDS:
        return None
    for name, size in _ROS1_FIELDS[op].items():
        value = fields.get(name)
        if value is None or (size is not None and len(value) != size):
            return None
    (dl,) = _U32.unpack_from(buf, stop)
    rec = _Ros1Record(op, fields, pos, stop + 4, stop + 4 + dl)
    if rec.end > end:
        return None
    if op == 0x05 and fields[b"compression"] not in _ROS1_COMPRESSION:
        return None
    if op == 0x04 and (rec.u32(b"ver") != 1 or dl != 12 * rec.u32(b"count")):
        return None
    if op == 0x06 and (rec.u32(b"ver") != 1 or dl != 8 * rec.u32(b"count")):
        return None
    return rec


def _ros1_resync(buf: Any, pos: int, end: int, ops: Iterable[int] = _ROS1_FIELDS
                 ) -> _Ros1Record | None:
    """The first valid record starting after ``pos``: found by its "op=" header field, the
    record start searched backwards from there (writers put a few fields before op)."""
    hit = pos
    while True:
        hit = buf.find(_ROS1_OP_FIELD, hit + 1, end)
        if hit < 0:
            return None
        for start in range(hit - 4, max(pos, hit - 260), -1):
            (hl,) = _U32.unpack_from(buf, start)
            if start + 4 + hl >= hit + 8 and hl <= _ROS1_MAX_HEADER:
                rec = _ros1_record(buf, start, end, ops)
                if rec is not None:
                    return rec


def _ros1_walk(buf: Any, start: int, end: int, damage: list[tuple[int, int, str]],
               ops: Iterable[int] = _ROS1_FIELDS, base: int = 0) -> Iterator[_Ros1Record]:
    """The records of ``buf[start:end]`` in order; a stretch that does not parse is skipped
    up to the next valid record and noted in ``damage`` as (first byte, bytes, what)."""
    pos = start
    while pos + 8 <= end:
        rec = _ros1_record(buf, pos, end, ops)
        if rec is None:
            rec = _ros1_resync(buf, pos, end, ops)
            nxt = end if rec is None else rec.start
            damage.append((base + pos, nxt - pos, _ros1_what(buf, pos, end)))
            if rec is None:
                return
        yield rec
        pos = rec.end
    if pos < end:
        damage.append((base + pos, end - pos, "a record header cut short"))


def _ros1_what(buf: Any, pos: int, end: int) -> str:
    """What lies at a position that does not parse as a record (for the finding): the kind
    of the first op field near it."""
    probe = buf.find(_ROS1_OP_FIELD, pos, min(end, pos + 300))
    if probe >= 0 and probe + 8 <= end and buf[probe + 7] in _ROS1_NAMES:
        return f"a malformed {_ROS1_NAMES[buf[probe + 7]]} record"
    return "bytes that are no record"


@dataclass
class _Ros1Conn:
    """A connection record: topic, normalised type and message definition."""

    topic: str
    msgtype: str
    msgdef: str


class _Ros1Scan:
    """A ROS 1 bag v2.0 read record by record in file order, as `rosbag reindex` would.

    The first pass walks the top-level records (chunk data is not read): the bag header,
    connections, chunk-info records (what the bag announces) and where each chunk lies. A
    stretch that does not parse (a malformed index-data record, a damaged chunk header) is
    skipped to the next record whose header fields parse, so every intact chunk is read. The
    second pass decompresses one chunk at a time and yields its messages.
    """

    def __init__(self, path: Path):
        self.path = path
        self._fh = open(path, "rb")
        try:
            size = os.fstat(self._fh.fileno()).st_size
            self._buf: Any = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ) \
                if size else b""
        except (OSError, ValueError) as err:
            self._fh.close()
            raise FormatError(f"{path} cannot be read: {err}") from err
        if not self._buf[:len(ROS1_MAGIC)] == ROS1_MAGIC:
            self.close()
            raise FormatError(f"{path} is not a ROS 1 bag v2.0 (no '#ROSBAG V2.0' line)")
        self.header: _Ros1Record | None = None
        self.conns: dict[int, _Ros1Conn] = {}
        self.chunk_infos: list[_Ros1Record] = []
        self.damage: list[tuple[int, int, str]] = []     # (first byte, bytes, what), top level
        # what the last messages() pass met: damage inside chunks, chunks that do not
        # decompress, messages per connection, messages of undefined connections
        self.chunk_damage: list[tuple[int, int, str]] = []
        self.bad_chunks: list[tuple[int, str]] = []       # (byte offset, why)
        self.read_per_conn: dict[int, int] = {}
        self.orphans = 0
        self.size = len(self._buf)
        self._items: list[_Ros1Record] = []               # chunks and stray messages
        self._first_index = -1                            # where the index section starts
        self._walk_top()

    def close(self) -> None:
        """Release the mapping and the file."""
        if isinstance(self._buf, mmap.mmap):
            self._buf.close()
        self._fh.close()

    def _walk_top(self) -> None:
        buf, end = self._buf, len(self._buf)
        for rec in _ros1_walk(buf, len(ROS1_MAGIC), end, self.damage):
            if rec.op == 0x03 and self.header is None:
                self.header = rec
            elif rec.op == 0x07:
                cid = rec.u32(b"conn")
                if self._first_index < 0 and self._items:
                    self._first_index = rec.start
                self._connection(cid, rec.fields[b"topic"], buf[rec.data:rec.end], top=True)
            elif rec.op == 0x06:
                if self._first_index < 0:
                    self._first_index = rec.start
                self.chunk_infos.append(rec)
            elif rec.op in (0x05, 0x02):
                self._items.append(rec)

    def _connection(self, cid: int, topic: bytes, data: bytes, top: bool) -> None:
        # the index's copies (top level) win over those inside chunks: they agree in a sound
        # bag, and the index is what the counts refer to
        if cid in self.conns and not top:
            return
        fields = _ros1_fields(data)
        name = topic.decode("utf-8", "replace")
        name = "/" * name.startswith("/") + "/".join(x for x in name.split("/") if x)
        msgtype = normalize_msgtype(fields.get(b"type", b"").decode("utf-8", "replace"))
        self.conns[cid] = _Ros1Conn(printable(name), printable(msgtype),
                                    fields.get(b"message_definition", b"").decode("utf-8",
                                                                                  "replace"))

    def announced(self) -> dict[int, int]:
        """Messages per connection as the chunk-info records announce them."""
        out: dict[int, int] = {}
        for rec in self.chunk_infos:
            data = self._buf[rec.data:rec.end]
            for k in range(0, len(data) - 7, 8):
                cid, n = struct.unpack_from("<II", data, k)
                out[cid] = out.get(cid, 0) + n
        return out

    def index_problem(self) -> str | None:
        """Why the bag's index cannot be trusted for counts (None: it is whole)."""
        if self.header is None:
            return "no readable bag header record"
        chunks = sum(1 for r in self._items if r.op == 0x05)
        if self.header.u32(b"chunk_count") != len(self.chunk_infos):
            return (f"the bag header announces {self.header.u32(b'chunk_count')} chunk(s), "
                    f"{len(self.chunk_infos)} chunk-info record(s) are readable")
        if chunks != len(self.chunk_infos):
            return f"{len(self.chunk_infos)} chunk-info record(s) for {chunks} readable chunk(s)"
        if self.header.u32(b"conn_count") != len(self.conns):
            return (f"the bag header announces {self.header.u32(b'conn_count')} "
                    f"connection(s), {len(self.conns)} are readable")
        missing = set(self.announced()) - set(self.conns)
        if missing:
            return f"chunk-info records name connection(s) {sorted(missing)} never defined"
        index_pos = self.header.u64(b"index_pos")
        if self._first_index >= 0 and index_pos != self._first_index:
            return (f"index_pos {index_pos} in the bag header does not point at the index "
                    f"(byte {self._first_index})")
        return None

    def messages(self) -> Iterator[tuple[_Ros1Conn, int, bytes]]:
        """(connection, log time ns, raw payload) of every readable message, in file order."""
        self.chunk_damage, self.bad_chunks, self.orphans = [], [], 0
        read = self.read_per_conn = {}
        conns = self.conns
        for item in self._items:
            if item.op == 0x02:
                records: Iterable[tuple[_Ros1Record, Any]] = ((item, self._buf),)
            else:
                chunk = self._chunk_data(item)
                if chunk is None:
                    continue
                records = ((r, chunk) for r in _ros1_walk(
                    chunk, 0, len(chunk), self.chunk_damage, (0x02, 0x07), base=item.data))
            for rec, buf in records:
                cid = rec.u32(b"conn")
                if rec.op == 0x07:
                    self._connection(cid, rec.fields[b"topic"], buf[rec.data:rec.end], top=False)
                    continue
                conn = conns.get(cid)
                if conn is None:
                    self.orphans += 1
                    continue
                sec, nsec = struct.unpack("<II", rec.fields[b"time"])
                read[cid] = read.get(cid, 0) + 1
                yield conn, sec * 1_000_000_000 + nsec, bytes(buf[rec.data:rec.end])

    def _chunk_data(self, rec: _Ros1Record) -> Any:
        """A chunk's records, decompressed; None (and a bad chunk noted) when that fails."""
        comp = rec.fields[b"compression"]
        raw = self._buf[rec.data:rec.end]
        try:
            if comp == b"bz2":
                data = bz2.decompress(raw)
            elif comp == b"lz4":
                import lz4.frame

                data = lz4.frame.decompress(raw)
            else:
                data = raw
        except (OSError, EOFError, ValueError, RuntimeError, MemoryError) as err:
            self.bad_chunks.append((rec.start, f"{comp.decode()} data does not decompress: "
                                    f"{one_line(err)}"))
            return None
        if len(data) != rec.u32(b"size"):
            self.chunk_damage.append((rec.start, 0, f"a chunk of {len(data)} bytes whose "
                                      f"header says {rec.u32(b'size')}"))
        return data


def _ros1_fields(data: bytes) -> dict[bytes, bytes]:
    """The ``name=value`` fields of a connection record's data (the type and definition);
    a malformed tail is ignored."""
    fields = {}
    i = 0
    while i + 4 <= len(data):
        (n,) = _U32.unpack_from(data, i)
        i += 4
        key, eq, val = data[i:i + n].partition(b"=")
        if not eq:
            break
        fields[key] = val
        i += n
    return fields


class Ros1Reader(_RosReader):
    """ROS 1 bag v2.0, walked record by record in file order (:class:`_Ros1Scan`); rosbags
    deserialises. Counts come from the bag's index (chunk-info records) when it is whole."""

    kind = "ros1"

    def __init__(self, path: Path, opts: ReadOptions):
        super().__init__(path, opts)
        self._typestores: dict[str, Any] = {}
        self._scan = _Ros1Scan(path)
        problem = self._scan.index_problem()
        self._index_whole = problem is None and not self._scan.damage
        if problem is not None:
            self.findings.append(Finding("warning", None, f"bag index unreadable ({problem}); "
                                         "read the chunks in file order instead"))

    def _topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        if self._index_whole:
            counts = self._scan.announced()
            for cid, c in self._scan.conns.items():
                info = out.setdefault(c.topic, TopicInfo(c.topic, c.msgtype, 0))
                info.count = (info.count or 0) + counts.get(cid, 0)
            return out
        # without a whole index the only way to know is to read every chunk once
        scan = _Ros1Scan(self.path)
        try:
            for c, _, _ in scan.messages():
                info = out.setdefault(c.topic, TopicInfo(c.topic, c.msgtype, 0))
                info.count = (info.count or 0) + 1
        finally:
            scan.close()
        return out

    def _typestore(self, msgtype: str, msgdef: str) -> Any:
        ts = self._typestores.get(msgtype)
        if ts is None:
            from rosbags.typesys import Stores, get_types_from_msg, get_typestore

            ts = get_typestore(Stores.ROS1_NOETIC)
            try:
                ts.register(get_types_from_msg(msgdef, msgtype))
            except Exception:  # a damaged or odd definition: the built-in type is used
                pass
            self._typestores[msgtype] = ts
        return ts

    def _raw(self, wanted: set[str] | None) -> Iterator[tuple[str, str, int, Any, Any]]:
        keys: dict[int, tuple[str, str]] = {}
        scan = self._scan
        for c, ts, raw in scan.messages():
            if wanted is None or c.topic in wanted:
                key = keys.get(id(c))
                if key is None:
                    key = keys[id(c)] = (c.msgtype, c.msgdef)
                yield c.topic, c.msgtype, ts, raw, key
        self._report_losses(wanted)

    def _report_losses(self, wanted: set[str] | None) -> None:
        """Findings for what the walk skipped, and the messages recovered against what the
        chunk-info records announce (``--strict``: any loss is an error)."""
        scan = self._scan
        name = self.path.name
        damage = scan.damage + scan.chunk_damage
        if damage:
            first, n, what = min(damage)
            size = f", {n} bytes" if n else ""
            self.findings.append(Finding("warning", None, (
                f"{name}: {len(damage)} damaged stretch(es) skipped, the first at byte "
                f"{first} ({what}{size}); reading resumed at the next valid record")))
        if scan.damage and scan.damage[-1][0] + scan.damage[-1][1] >= scan.size:
            self.damaged(f"{name} is truncated or corrupt after byte {scan.damage[-1][0]}: no "
                         "valid record follows")
        if scan.bad_chunks:
            pos, why = scan.bad_chunks[0]
            self.damaged(f"{name}: {len(scan.bad_chunks)} chunk(s) unreadable and skipped, the "
                         f"first at byte {pos} ({why})")
        if scan.orphans:
            self.damaged(f"{name}: {scan.orphans} message(s) of connections with no readable "
                         "connection record skipped")
        announced = scan.announced()
        lost: dict[str, int] = {}
        total = got = 0
        for cid, n in announced.items():
            c = scan.conns.get(cid)
            topic = c.topic if c is not None else f"connection {cid}"
            if wanted is not None and topic not in wanted:
                continue
            total += n
            got += min(n, scan.read_per_conn.get(cid, 0))
            if scan.read_per_conn.get(cid, 0) < n:
                lost[topic] = lost.get(topic, 0) + n - scan.read_per_conn.get(cid, 0)
        header_chunks = scan.header.u32(b"chunk_count") if scan.header is not None else None
        missing_infos = header_chunks is not None and header_chunks > len(scan.chunk_infos)
        if not total:
            recovered = sum(scan.read_per_conn.values())
            msg = (f"{name}: {recovered} message(s) recovered; no readable chunk-info record "
                   "announces any (a bag cut before its index was written?)")
        elif not lost:
            msg = f"{name}: all {total} message(s) the bag's chunk-info records announce were " \
                  "recovered"
        else:
            worst = ", ".join(f"{t} {n}" for t, n in sorted(lost.items(), key=lambda e: -e[1])[:3])
            msg = (f"{name}: {got} of the {total} message(s) the bag's chunk-info records "
                   f"announce were recovered ({total - got} lost: {worst})")
        if not lost and not scan.bad_chunks and not missing_infos:
            if damage or not self._index_whole:
                self.findings.append(Finding("note", None, msg))
            return
        if missing_infos:
            msg += (f"; the bag header announces {header_chunks} chunk(s), only "
                    f"{len(scan.chunk_infos)} chunk-info record(s) are readable, so more may "
                    "be lost")
        self.damaged(msg)

    def codec(self, key: Any) -> tuple[Any, bool]:
        return self._typestore(*key), False

    def close(self) -> None:
        self._scan.close()


# --------------------------------------------------------------------------------------------
# ROS 2 bags with sqlite3 storage (rosbags)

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
        except Exception as err:  # rosbags, yaml and sqlite raise many kinds on a bad bag
            raise FormatError(f"cannot read ROS 2 bag {path}: {one_line(err)} (a damaged "
                              "database or metadata.yaml: `ros2 bag reindex` rebuilds the "
                              "latter)") from err
        self._ts = get_typestore(Stores.ROS2_HUMBLE)
        self._registered: set[str] = set()

    def _topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        for c in self._reader.connections:
            info = out.setdefault(c.topic, TopicInfo(c.topic, c.msgtype, 0))
            info.count = (info.count or 0) + c.msgcount
        return out

    def _raw(self, wanted: set[str] | None) -> Iterator[tuple[str, str, int, Any, Any]]:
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
        # rosbags pairs each database's topics with metadata.yaml's by name, type and QoS;
        # where the two QoS texts differ (rosbag2's own Foxy samples) it would read nothing:
        # the databases' own connections are offered too, and pair with themselves
        files = getattr(getattr(self._reader, "storage", None), "storages", ())
        own = [x for st in files for x in st.connections if wanted is None or x.topic in wanted]
        read: dict[str, int] = {}
        try:
            for c, ts, raw in self._reader.messages(connections=conns + own):
                read[c.topic] = read.get(c.topic, 0) + 1
                yield c.topic, c.msgtype, ts, raw, None
        except Exception as err:  # sqlite3 and rosbags errors on a damaged database file
            self.damaged(f"{self.path.name}: the database is damaged after "
                         f"{sum(read.values())} message(s) ({one_line(err)}); the rest "
                         "cannot be read")
            return
        announced: dict[str, int] = {}
        for c in conns:
            announced[c.topic] = announced.get(c.topic, 0) + c.msgcount
        lost = {t: n - read.get(t, 0) for t, n in announced.items() if read.get(t, 0) < n}
        if lost:
            worst = ", ".join(f"{t} {n}" for t, n in sorted(lost.items(), key=lambda e: -e[1])[:3])
            self.damaged(f"{self.path.name}: {sum(read.values())} of the "
                         f"{sum(announced.values())} message(s) metadata.yaml announces were "
                         f"read ({sum(lost.values())} lost: {worst})")

    def codec(self, key: Any) -> tuple[Any, bool]:
        return self._ts, True

    def close(self) -> None:
        self._reader.close()


# --------------------------------------------------------------------------------------------
# choosing the reader from the content

def read_log_yaml(path: Path, what: str, fix: str) -> Any:
    """A log's YAML side file (metadata.yaml, manifest.yaml) parsed; any failure is one
    FormatError line naming the file, the line and what would fix it."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise FormatError(f"{path} is not UTF-8 text (byte {err.start}), so not a {what}: "
                          f"{fix}") from err
    except OSError as err:
        raise FormatError(f"{path} cannot be read ({err.strerror or err}): {fix}") from err
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        problem = one_line(getattr(err, "problem", None) or err, 120)
        raise FormatError(f"{path}{where} is not valid YAML ({problem}), so not a {what}: "
                          f"{fix}") from err


_REINDEX = "restore it or rebuild it with `ros2 bag reindex`"


def _read_metadata(folder: Path) -> dict[str, Any]:
    """The rosbag2_bagfile_information of a bag folder, with the keys loctool uses checked."""
    path = folder / "metadata.yaml"
    meta = read_log_yaml(path, "rosbag2 metadata file", _REINDEX)
    info = meta.get("rosbag2_bagfile_information") if isinstance(meta, dict) else None
    if not isinstance(info, dict):
        raise FormatError(f"{path} has no rosbag2_bagfile_information mapping: {_REINDEX}")

    def bad(key: str, want: str) -> FormatError:
        return FormatError(f"{path}: rosbag2_bagfile_information.{key} must be {want}: "
                           f"{_REINDEX}")

    if not isinstance(info.get("storage_identifier", "sqlite3"), str):
        raise bad("storage_identifier", "a string (sqlite3 or mcap)")
    files = info.get("relative_file_paths", [])
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise bad("relative_file_paths", "a list of file names")
    topics = info.get("topics_with_message_count", [])
    if not isinstance(topics, list):
        raise bad("topics_with_message_count", "a list")
    for i, t in enumerate(topics):
        key = f"topics_with_message_count[{i}]"
        tm = t.get("topic_metadata") if isinstance(t, dict) else None
        if not isinstance(tm, dict) or not isinstance(tm.get("name"), str):
            raise bad(f"{key}.topic_metadata.name", "a topic name")
        n = t.get("message_count")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise bad(f"{key}.message_count", "a count >= 0")
    return info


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
            missing = [f for f in files if not f.is_file()]
            if missing:
                raise FormatError(f"{path}: metadata.yaml lists {missing[0].name}, which is "
                                  f"missing: {_REINDEX}")
            if not files:
                raise FormatError(f"{path}: metadata.yaml lists no .mcap files "
                                  "(relative_file_paths is empty): " + _REINDEX)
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
