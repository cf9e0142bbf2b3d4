"""MCAP logs: single files, folders of split .mcap files, and (through ros2.py) rosbag2
folders with mcap storage; ROS 2 (CDR) or ROS 1 encodings, through the `mcap` library.

A damaged file is read as far as it is intact (:class:`_McapScan`, as `mcap recover` does):
a chunk that fails its CRC or does not decompress is skipped and counted, a stretch that does
not parse is skipped to the next chunk the summary lists, and the loss is one finding.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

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

MCAP_MAGIC = b"\x89MCAP0\r\n"


def sniff(path: Path) -> bool:
    """An MCAP file: it starts with the MCAP magic."""
    return read_head(path).startswith(MCAP_MAGIC)


def sniff_folder(path: Path) -> bool:
    """A folder of .mcap files without a rosbag2 metadata.yaml (split recordings)."""
    return path.is_dir() and not (path / "metadata.yaml").is_file() and \
        any(path.glob("*.mcap"))


def open_folder(path: Path, opts: ReadOptions) -> McapReader:
    """The .mcap files of a folder read as one bag (its metadata rebuilt)."""
    return McapReader(path, opts, files=sorted(path.glob("*.mcap")), rebuilt=True)


_ROS_ENCODINGS = ("cdr", "ros1")


class McapReader(RosReader):
    """MCAP with ROS 2 (CDR) or ROS 1 encodings, through the `mcap` library."""

    kind = "mcap"

    def __init__(self, path: Path, opts: ReadOptions, files: list[Path] | None = None,
                 expected: dict[str, int] | None = None, rebuilt: bool = False):
        super().__init__(path, opts)
        self.files = files or [path]
        self.expected = expected  # per-topic counts from a metadata.yaml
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

    def topics(self) -> dict[str, TopicInfo]:
        """Topics and counts from the summaries, else from reading every record once."""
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
        for topic, mt, *_ in self._walk(None, count_only=True):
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
        key = f"{schema.id}:{schema.name}:{hash(schema.data)}"
        ts = self._typestores.get(key)
        if ts is None:
            ts = get_typestore(Stores.ROS1_NOETIC if encoding == "ros1" else Stores.ROS2_HUMBLE)
            if schema.data:
                try:
                    ts.register(get_types_from_msg(schema.data.decode(), schema.name))
                except (TypesysError, UnicodeDecodeError) as err:  # the built-in type is used
                    self.findings.append(Finding("warning", None, f"schema {schema.name} cannot "
                                                 f"be parsed ({one_line(err)}); using the "
                                                 "built-in one"))
            self._typestores[key] = ts
        return ts

    def raw(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """(topic, msgtype, log_ns, payload, key) of every intact message, file by file."""
        return self._walk(wanted_set(topics))

    def _walk(self, wanted: set[str] | None, count_only: bool = False
              ) -> Iterator[RawMessage]:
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
        """The typestore of a channel: the built-in store with the channel's schema."""
        schema, enc = key
        if enc not in _ROS_ENCODINGS:
            raise ValueError(f"message encoding {enc!r} is not ROS")
        return self._typestore_for(schema, enc), enc == "cdr"


_FOOTER_TAIL = 1 + 8 + 8 + 8 + 4  # footer record: opcode, length, three fields


def _mcap_summary(path: Path) -> tuple[Any, str, str]:
    """(summary or None, severity, problem): the summary section when the file ends in a
    whole footer and trailing magic and the summary passes its CRC; else what is wrong
    ("warning": damage; "note": written without a summary)."""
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
        except Exception as err:  # noqa: BLE001 - mcap raises many kinds on a bad summary
            return None, "warning", (f"the summary section does not parse ({one_line(err)}; "
                                     f"{nosum})")


#: top-level record opcodes of the MCAP format (0x80 and up are user extensions)
_MCAP_OPS = frozenset(range(0x01, 0x10))


def _mcap_chunk_records(body: bytes) -> bytes:
    """A whole Chunk record's inner records, decompressed and checked against the chunk's
    uncompressed_crc by mcap itself; raises when the chunk is damaged."""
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
        # the summary's schemas and channels: messages stay readable when the chunk that
        # defined their channel is lost; its chunk offsets are where to resynchronise
        self._schemas: dict[int, Any] = dict(summary.schemas) if summary is not None else {}
        self._channels: dict[int, Any] = dict(summary.channels) if summary is not None else {}
        self._starts = sorted(c.chunk_start_offset for c in summary.chunk_indexes) \
            if summary is not None else []
        self._known = set(self._starts)
        self._counting: list[Any] | None = None  # the bad chunk whose message indexes follow

    def messages(self) -> Iterator[tuple[Any, Any, Any]]:
        """(schema, channel, message) of every intact message in file order."""
        with open(self.path, "rb") as fh:
            end = os.fstat(fh.fileno()).st_size
            pos = len(MCAP_MAGIC)
            fh.seek(pos)
            while pos + 9 <= end:
                head = fh.read(9)
                op = head[0]
                (ln,) = struct.unpack_from("<Q", head, 1)
                truncated = pos + 9 + ln > end
                if op == 0x02 or op == 0x0F:  # footer, data end: done
                    return
                if self._starts and (op not in _MCAP_OPS and op < 0x80 or truncated
                                     or op == 0x06 and pos not in self._known):
                    # a whole file (it has a summary) derailed: go on at the next chunk
                    nxt = self._resync(pos)
                    if nxt is None:
                        return
                    pos = nxt
                    fh.seek(pos)
                    continue
                yield from self._record(fh, head, pos, end)
                if truncated:
                    self.error = self.error or "EndOfFile in a record"
                    self.intact_bytes = pos
                    return
                pos += 9 + ln
                self.intact_bytes = pos
            self.error = "EndOfFile in a record header" if pos < end else "EndOfFile: no footer"

    def _record(self, fh: IO[bytes], head: bytes, pos: int, end: int
                ) -> Iterator[tuple[Any, Any, Any]]:
        """The messages of the top-level record at ``pos`` (whose 9-byte head is read); the
        file is left at its end (or at the file's end when the record is cut)."""
        op = head[0]
        (ln,) = struct.unpack_from("<Q", head, 1)
        truncated = pos + 9 + ln > end
        if op == 0x06:  # chunk: only one chunk is in memory at a time
            self._counting = None
            body = fh.read(min(ln, end - pos - 9))
            if truncated:
                yield from self._partial_chunk(body)
            else:
                yield from self._chunk(body, pos)
        elif op == 0x07 and self._counting is not None:  # the bad chunk's message index
            self._counting[2] = (self._counting[2] or 0) + max(0, (ln - 6) // 16)
            fh.seek(min(pos + 9 + ln, end))
        elif op in (0x03, 0x04, 0x05):  # schema, channel, message outside any chunk
            self._counting = None
            body = fh.read(min(ln, end - pos - 9))
            if truncated:
                self.error = "EndOfFile in a record"
                return
            yield from self._parse(head + body)
        else:
            self._counting = None
            fh.seek(min(pos + 9 + ln, end))

    def _chunk(self, body: bytes, pos: int) -> Iterator[tuple[Any, Any, Any]]:
        """A whole chunk's messages, or (CRC mismatch, zstd/lz4 errors, cut fields) a bad
        chunk noted, counted by the message indexes that follow it."""
        try:
            inner = _mcap_chunk_records(body)
        except Exception as err:  # noqa: BLE001 - mcap and the codecs raise many kinds
            self._counting = [pos, one_line(err), None]
            self.bad_chunks.append(self._counting)
            return
        yield from self._parse(inner)

    def _parse(self, buf: bytes) -> Iterator[tuple[Any, Any, Any]]:
        """The messages of a run of records, with mcap's StreamReader; a record cut short
        ends the run (and is the error when it is not the buffer's end)."""
        bio = io.BytesIO(buf)
        try:
            for rec in StreamReader(bio, skip_magic=True, validate_crcs=False).records:
                if isinstance(rec, Schema):
                    self._schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    self._channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = self._channels.get(rec.channel_id)
                    if ch is None:
                        self.orphans += 1
                        continue
                    self.last_log_time = rec.log_time
                    yield self._schemas.get(ch.schema_id), ch, rec
        except Exception as err:  # noqa: BLE001 - mcap raises many kinds at a cut record
            if bio.tell() < len(buf) and self.error is None:  # a truncated chunk's end
                self.error = f"{type(err).__name__} inside a record"

    def _resync(self, pos: int) -> int | None:
        """The next chunk the summary lists after ``pos`` (the stretch noted as skipped);
        None, and the error, when there is none."""
        nxt = next((p for p in self._starts if p > pos), None)
        if nxt is None:
            self.error = f"a record at byte {pos} that does not parse"
            self.intact_bytes = pos
            return None
        self.skipped.append((pos, nxt))
        return nxt

    def _partial_chunk(self, body: bytes) -> Iterator[tuple[Any, Any, Any]]:
        """The intact messages of a chunk the file ends inside (uncompressed chunks only)."""
        if len(body) < 32:
            self.error = "EndOfFile in a chunk header"
            return
        (clen,) = struct.unpack_from("<I", body, 28)
        comp = bytes(body[32:32 + clen]).decode("utf-8", "replace")
        if comp:
            self.error = f"EndOfFile in a {comp} chunk"
            return
        yield from self._parse(body[32 + clen + 8:])
        self.error = self.error or "EndOfFile in a chunk"
