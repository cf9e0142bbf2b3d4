"""ROS 1 bags (format v2.0): loctool's own record walker, resynchronising past damage, as
`rosbag reindex` would; rosbags deserialises. Counts come from the bag's index (chunk-info
records) when it is whole; otherwise every chunk is read once."""

from __future__ import annotations

import bz2
import mmap
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lz4.frame
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

from loctool.pipeline.errors import FormatError

from ..rosmsg import normalize_msgtype
from .base import (
    Finding,
    RawMessage,
    ReadOptions,
    TopicInfo,
    one_line,
    printable,
    read_head,
    wanted_set,
)
from .ros import RosReader

ROS1_MAGIC = b"#ROSBAG V2.0\n"


def sniff(path: Path) -> bool:
    """A ROS 1 bag v2.0: it starts with the '#ROSBAG V2.0' line."""
    return read_head(path).startswith(ROS1_MAGIC)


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


class Ros1Reader(RosReader):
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

    def topics(self) -> dict[str, TopicInfo]:
        """Topics and counts from the index when it is whole, else from every chunk."""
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
        """The noetic store with the bag's definition of ``msgtype`` registered; one that
        does not parse or contradicts the built-in type leaves the built-in one, and says so."""
        ts = self._typestores.get(msgtype)
        if ts is None:
            ts = get_typestore(Stores.ROS1_NOETIC)
            try:
                ts.register(get_types_from_msg(msgdef, msgtype))
            except TypesysError as err:
                self.findings.append(Finding("warning", None, (
                    f"the bag's message definition of {msgtype} cannot be used "
                    f"({one_line(err)}); its messages are decoded with the built-in "
                    "definition")))
            self._typestores[msgtype] = ts
        return ts

    def raw(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """(topic, msgtype, log_ns, payload, key) of every readable message in file order;
        the losses are reported at the end."""
        wanted = wanted_set(topics)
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
        scan, name = self._scan, self.path.name
        damaged_stretches = self._report_damage()
        total, got, lost = self._recovered(wanted)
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
            if damaged_stretches or not self._index_whole:
                self.findings.append(Finding("note", None, msg))
            return
        if missing_infos:
            msg += (f"; the bag header announces {header_chunks} chunk(s), only "
                    f"{len(scan.chunk_infos)} chunk-info record(s) are readable, so more may "
                    "be lost")
        self.damaged(msg)

    def _report_damage(self) -> bool:
        """Findings for the stretches skipped, a cut end, unreadable chunks and messages of
        unknown connections; whether any stretch was skipped."""
        scan, name = self._scan, self.path.name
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
        return bool(damage)

    def _recovered(self, wanted: set[str] | None) -> tuple[int, int, dict[str, int]]:
        """(announced, recovered, lost per topic) of the wanted topics' messages."""
        scan = self._scan
        lost: dict[str, int] = {}
        total = got = 0
        for cid, n in scan.announced().items():
            c = scan.conns.get(cid)
            topic = c.topic if c is not None else f"connection {cid}"
            if wanted is not None and topic not in wanted:
                continue
            read = scan.read_per_conn.get(cid, 0)
            total += n
            got += min(n, read)
            if read < n:
                lost[topic] = lost.get(topic, 0) + n - read
        return total, got, lost

    def codec(self, key: Any) -> tuple[Any, bool]:
        """The typestore of a connection (ROS 1 serialisation)."""
        return self._typestore(*key), False

    def close(self) -> None:
        """Release the mapping and the file."""
        self._scan.close()
