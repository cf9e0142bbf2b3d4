"""Ingested datasets: `manifest.yaml` plus one uncompressed, memory-mappable `.npy` per array.

Ingest streams every record's columns to disk as it reads (memory does not grow with the
log), then sorts by stamp, drops exact duplicates and writes the final arrays block by block.
Every later command accepts a raw log or such a folder (:func:`load_dataset`); `loctool info`
is the same reading into a scratch folder, reported (:func:`log_report`).
"""

from __future__ import annotations

import dataclasses
import logging
import re
import shutil
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml
from numpy.typing import NDArray

from loctool.pipeline.errors import DataError, FormatError
from loctool.pipeline.ingest import clean_stamps, select_topics
from loctool.pipeline.progress import Progress, Tick, no_progress
from loctool.pipeline.results import StageResult
from loctool.pipeline.streams import COLUMNS, RAGGED, Dataset, TfBuffer, record_row

from .cdrview import Columns, Layout, LayoutError, NotHot, columns_of, layout_of, view_batch
from .logs import (
    MANIFEST_VERSION,
    Finding,
    LogReader,
    ReadOptions,
    TopicInfo,
    open_log,
    read_dataset,
)
from .logs.dataset import sniff as is_dataset
from .rosmsg import convert
from .scratch import scratch_dir
from .trajectory import read_tum

__all__ = ["IngestResult", "LogReport", "TopicRow", "ingest_log",
           "load_dataset", "log_report", "read_dataset", "read_string_topic", "validate"]

log = logging.getLogger("loctool")

I64 = NDArray[np.int64]
BLOCK_BYTES = 4 << 20  # rows are copied in blocks of about this size: RSS stays bounded
BATCH = 1024           # raw messages decoded together, per topic ...
BATCH_BYTES = 2 << 20  # ... or fewer when they are large (point clouds)


def _safe(topic: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", topic.strip("/")) or "root"


# --------------------------------------------------------------------------------------------
# column part files → sorted .npy arrays

class _ColumnWriter:
    """Appends one stream's rows to part files; finish() writes sorted .npy arrays."""

    def __init__(self, folder: Path, prefix: str, kind: str):
        self.folder, self.prefix, self.kind = folder, prefix, kind
        self.n = 0
        self.frame_id: str | None = None
        self.child_frame_id = ""
        self.frame_changes = 0
        self._fixed = COLUMNS[kind]
        self._files: dict[str, IO[bytes]] = {}
        self._ragged_dtype: dict[str, np.dtype] = {}
        for name in ("stamps", "log_stamps", "digest", "seq", *self._fixed, *(
                f"{r}.len" for r in RAGGED.get(kind, ()))):
            self._files[name] = open(self._part(name), "wb")
        for r in RAGGED.get(kind, ()):
            self._files[r] = open(self._part(r), "wb")

    def _part(self, name: str) -> Path:
        return self.folder / f".{self.prefix}.{name}.part"

    def _frames(self, frame: str | None, child: str, n: int) -> None:
        if frame is not None:
            if self.frame_id is None:
                self.frame_id = frame
                self.child_frame_id = child
            elif frame != self.frame_id:
                self.frame_changes += n

    def append_batch(self, stamps: np.ndarray, log_ns: np.ndarray, digests: np.ndarray,
                     seq: np.ndarray, fixed: dict[str, np.ndarray],
                     ragged: dict[str, np.ndarray], frame: str | None, child: str = "") -> None:
        """Append B rows at once (ragged columns as (B, n) arrays)."""
        f = self._files
        f["stamps"].write(np.ascontiguousarray(stamps, np.int64).tobytes())
        f["log_stamps"].write(np.ascontiguousarray(log_ns, np.int64).tobytes())
        f["digest"].write(np.ascontiguousarray(digests, np.int64).tobytes())
        f["seq"].write(np.ascontiguousarray(seq, np.int64).tobytes())
        b = len(stamps)
        for name, (dt, shape) in self._fixed.items():
            f[name].write(np.ascontiguousarray(fixed[name], dtype=dt).reshape(
                b, *shape).tobytes())
        for r in RAGGED.get(self.kind, ()):
            arr = np.ascontiguousarray(ragged[r])
            rdt = self._ragged_dtype.setdefault(r, arr.dtype)
            f[r].write(arr.astype(rdt, copy=False).tobytes())
            f[f"{r}.len"].write(np.full(b, arr.shape[1] if arr.ndim > 1 else 0,
                                        np.int64).tobytes())
        self._frames(frame, child, b)
        self.n += b

    def append(self, stamp: int, log_ns: int, row: dict[str, Any], frame: str | None,
               child: str = "", seq: int | None = None) -> None:
        """Append one record's row (record_row's columns and digest)."""
        f = self._files
        f["stamps"].write(np.int64(stamp).tobytes())
        f["log_stamps"].write(np.int64(log_ns).tobytes())
        f["digest"].write(np.int64(row["_digest"]).tobytes())
        f["seq"].write(np.int64(self.n if seq is None else seq).tobytes())
        for name, (dt, shape) in self._fixed.items():
            f[name].write(np.asarray(row[name], dtype=dt).reshape(shape).tobytes())
        for r in RAGGED.get(self.kind, ()):
            arr = np.ascontiguousarray(row[r])
            rdt = self._ragged_dtype.setdefault(r, arr.dtype)
            if arr.dtype != rdt:
                if arr.dtype.names and rdt.names and set(rdt.names) <= set(arr.dtype.names):
                    arr = np.ascontiguousarray(arr[list(rdt.names)]).astype(rdt)
                else:
                    raise FormatError(f"{self.prefix}: {r} changes type from {rdt} to "
                                      f"{arr.dtype}")
            f[r].write(arr.tobytes())
            f[f"{r}.len"].write(np.int64(arr.shape[0]).tobytes())
        self._frames(frame, child, 1)
        self.n += 1

    def finish(self, gap_ns: int) -> tuple[dict[str, str], dict[str, Any]]:
        """Write the sorted arrays; return (column -> file name, clean-up report)."""
        for fh in self._files.values():
            fh.close()
        stamps = np.fromfile(self._part("stamps"), np.int64)
        digest = np.fromfile(self._part("digest"), np.int64)
        seq = np.fromfile(self._part("seq"), np.int64)
        # ties and backward jumps in file order, whatever order batches were written in
        cleanup = clean_stamps(stamps, digest, gap_ns, seq)
        del digest, seq
        order = cleanup.order
        identity = order.size == stamps.size and bool(np.all(order[1:] > order[:-1])) and (
            order.size == 0 or order[-1] == order.size - 1)
        stats = self._stats(stamps)
        del stamps
        files = self._save_fixed(order, identity)
        files.update(self._save_ragged(order, identity))
        for name in self._files:  # exactly this writer's parts ("odom" is a prefix of others)
            self._part(name).unlink()
        report = {"records": int(self.n), "kept": int(order.size), "stats": stats,
                  "out_of_order": cleanup.out_of_order, "duplicates": cleanup.duplicates,
                  "gaps": cleanup.gaps}
        return files, report

    def _stats(self, stamps: I64) -> dict[str, float]:
        """Validation figures while the stamps are in memory (the finished arrays are not
        read again: their pages would count in RSS)."""
        stats: dict[str, float] = {}
        if self.n:
            log_ns = np.fromfile(self._part("log_stamps"), np.int64)
            stats["header_log_offset_median_s"] = float(np.median(np.abs(stamps - log_ns))) * 1e-9
            del log_ns
            if self.kind == "imu":
                acc = _read_rows(self._part("linear_acceleration"), np.dtype("f8"), 3, 0,
                                 min(self.n, 20000)).reshape(-1, 3)
                stats["imu_acceleration_median"] = float(np.median(np.linalg.norm(acc, axis=1)))
        return stats

    def _save_fixed(self, order: I64, identity: bool) -> dict[str, str]:
        """Stamps, log stamps and the fixed-size columns in ``order``."""
        files: dict[str, str] = {}
        columns = {"stamps": ("i8", ()), "log_stamps": ("i8", ()), **self._fixed}
        for name, (dt, shape) in columns.items():
            out = f"{self.prefix}.{name}.npy"
            _gather(self._part(name), np.dtype(dt), shape, order, identity, self.folder / out)
            files[name] = out
        return files

    def _save_ragged(self, order: I64, identity: bool) -> dict[str, str]:
        """The variable-length columns in ``order``, and their shared offsets."""
        files: dict[str, str] = {}
        for r in RAGGED.get(self.kind, ()):
            lens = np.fromfile(self._part(f"{r}.len"), np.int64)
            src_off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
            offsets = np.concatenate([[0], np.cumsum(lens[order])]).astype(np.int64)
            dt = self._ragged_dtype.get(r, np.dtype("f4"))
            out = f"{self.prefix}.{r}.npy"
            _gather_ragged(self._part(r), dt, src_off, order, identity, self.folder / out,
                           int(offsets[-1]))
            files[r] = out
            if "offsets" not in files:
                np.save(self.folder / f"{self.prefix}.offsets.npy", offsets)
                files["offsets"] = f"{self.prefix}.offsets.npy"
        return files

    def abort(self) -> None:
        """Close the part files (the run folder removes them)."""
        for fh in self._files.values():
            fh.close()


def _npy_writer(path: Path, dtype: np.dtype, shape: tuple[int, ...]) -> IO[bytes]:
    """An open file positioned after a .npy header for an array of ``shape``."""
    fh = open(path, "wb")
    np.lib.format.write_array_header_1_0(
        fh, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
             "shape": shape})
    return fh


def _read_rows(src: Path, dtype: np.dtype, row: int, start: int, stop: int) -> np.ndarray:
    """Rows [start, stop) of a raw part file, read (not mapped: RSS stays bounded)."""
    item = dtype.itemsize * row
    with open(src, "rb") as fh:
        fh.seek(start * item)
        return np.fromfile(fh, dtype=dtype, count=(stop - start) * row)


def _gather(src: Path, dtype: np.dtype, shape: tuple[int, ...], order: I64,
            identity: bool, dst: Path) -> None:
    """Write src's rows in ``order`` as a .npy, block by block."""
    row = int(np.prod(shape)) if shape else 1
    block = max(1, BLOCK_BYTES // (row * dtype.itemsize))
    with _npy_writer(dst, dtype, (order.size, *shape)) as out:
        for i in range(0, order.size, block):
            idx = order[i:i + block]
            if identity:
                rows = _read_rows(src, dtype, row, i, i + idx.size)
            else:
                lo, hi = int(idx.min()), int(idx.max()) + 1
                rows = _read_rows(src, dtype, row, lo, hi).reshape(hi - lo, row)[idx - lo]
            np.ascontiguousarray(rows).tofile(out)


def _gather_ragged(src: Path, dtype: np.dtype, src_off: I64, order: I64,
                   identity: bool, dst: Path, total: int) -> None:
    """Write the variable-length records of src in ``order`` as one flat .npy."""
    with _npy_writer(dst, dtype, (total,)) as out:
        if identity:
            step = max(1, BLOCK_BYTES // dtype.itemsize)
            for i in range(0, total, step):
                _read_rows(src, dtype, 1, i, min(i + step, total)).tofile(out)
            return
        per_record = dtype.itemsize * max(1, total // max(1, order.size))
        per = max(1, int(BLOCK_BYTES // max(1, per_record)))
        for i in range(0, order.size, per):
            idx = order[i:i + per]
            starts, ln = src_off[idx], src_off[idx + 1] - src_off[idx]
            if ln.sum() == 0:
                continue
            lo, hi = int(starts.min()), int((starts + ln).max())
            chunk = _read_rows(src, dtype, 1, lo, hi)
            # element positions of the chosen records, without a loop per record
            rep = np.repeat(starts - lo - np.concatenate([[0], np.cumsum(ln)[:-1]]), ln)
            chunk[rep + np.arange(int(ln.sum()))].tofile(out)


class _Sink:
    """The column writers of one ingest: one per stream topic, one for the merged tf."""

    def __init__(self, out: Path, kinds: dict[str, str]):
        self.out, self.kinds = out, kinds
        self.writers: dict[str, _ColumnWriter] = {}
        self.tf = _ColumnWriter(out, "tf", "tf")
        self.frames: dict[str, int] = {}  # tf frame name -> index, in the order met
        self._prefixes: set[str] = {"tf"}

    def writer_for(self, topic: str) -> _ColumnWriter:
        """The writer of a stream topic (made on its first record)."""
        w = self.writers.get(topic)
        if w is None:
            prefix = _safe(topic)
            while prefix in self._prefixes:
                prefix += "_"
            self._prefixes.add(prefix)
            w = self.writers[topic] = _ColumnWriter(self.out, prefix, self.kinds[topic])
        return w

    def abort(self) -> None:
        """Close every part file."""
        for w in (*self.writers.values(), self.tf):
            w.abort()


# --------------------------------------------------------------------------------------------
# reading: the generic path (records) and the fast path (raw payloads in batches)

def _read_records(reader: LogReader, read_topics: list[str], sink: _Sink, tick: Tick) -> int:
    """Generic path: one record at a time (CARMEN logs, datasets); returns the count."""
    counted = 0
    kinds = sink.kinds
    for topic, log_ns, rec in reader.messages(read_topics):
        counted += 1
        if counted % 1000 == 0:
            tick(1000)
        if isinstance(rec, list):
            for t in rec:
                sink.tf.append(t.stamp_ns, log_ns, record_row("tf", t, sink.frames), None)
            continue
        if topic not in kinds:
            continue
        sink.writer_for(topic).append(rec.stamp_ns, log_ns, record_row(kinds[topic], rec),
                                      getattr(rec, "frame_id", None),
                                      getattr(rec, "child_frame_id", ""))
    return counted


class _Pending:
    """The raw messages of one topic (and one channel key) waiting to be decoded."""

    __slots__ = ("msgtype", "key", "payloads", "log_ns", "seq", "nbytes")

    def __init__(self, msgtype: str, key: Any):
        self.msgtype, self.key = msgtype, key
        self.payloads: list[bytes] = []
        self.log_ns: list[int] = []
        self.seq: list[int] = []  # file-order index of each message in the whole log
        self.nbytes = 0

    def add(self, payload: bytes, log_ns: int, seq: int) -> bool:
        """Queue one message; True when the batch is full."""
        self.payloads.append(payload)
        self.log_ns.append(log_ns)
        self.seq.append(seq)
        self.nbytes += len(payload)
        return len(self.payloads) >= BATCH or self.nbytes > BATCH_BYTES


class _BatchDecoder:
    """Fast path for ROS logs: raw payloads gathered per topic, decoded a batch at a time
    through structured dtypes (cdrview); what does not fit goes through rosbags."""

    def __init__(self, reader: LogReader, sink: _Sink, opts: ReadOptions):
        self.reader, self.sink = reader, sink
        self.use_log = opts.ingest.time_source == "log"
        self.joints = (opts.robot.left_wheel_joint, opts.robot.right_wheel_joint)
        self.pending: dict[str, _Pending] = {}
        self.layouts: dict[tuple[str, int, int], Layout | None] = {}

    def run(self, read_topics: list[str], tick: Tick) -> int:
        """Read every raw message of ``read_topics``; how many the reader yielded."""
        counted = done = others = 0  # others: messages of topics that are no stream
        kinds, reader = self.sink.kinds, self.reader
        for topic, msgtype, log_ns, data, key in reader.raw(read_topics):
            p = self.pending.get(topic)
            if p is None or p.key is not key:
                if topic not in kinds:
                    reader.skipped[topic] = reader.skipped.get(topic, 0) + 1
                    reader.note_log_time(topic, log_ns)
                    others += 1
                    continue
                if p is not None:
                    self.flush(topic)
                p = self.pending[topic] = _Pending(msgtype, key)
            full = p.add(data, log_ns, counted)
            counted += 1
            if full:
                self.flush(topic)
                tick(counted - done)
                done = counted
        for topic in list(self.pending):
            self.flush(topic)
        tick(counted - done)
        return counted + others

    def flush(self, topic: str) -> None:
        """Decode a topic's pending messages, a group of equal length at a time."""
        p = self.pending.pop(topic)
        if not p.payloads:
            return
        try:
            ts, cdr = self.reader.codec(p.key)
        except (ValueError, FormatError):  # no decoder for this encoding: each is rejected
            self._slow(topic, p, list(range(len(p.payloads))))
            return
        lens = np.fromiter(map(len, p.payloads), np.int64, len(p.payloads))
        log_ns, seq = np.array(p.log_ns, np.int64), np.array(p.seq, np.int64)
        for length in np.unique(lens):
            self._decode_group(topic, p, (ts, cdr), np.nonzero(lens == length)[0], log_ns, seq)

    def _layout(self, topic: str, p: _Pending, ts: Any, cdr: bool, sample: bytes
                ) -> Layout | None:
        """The layout of a topic's payloads of the sample's length (None: rosbags decodes)."""
        lk = (topic, id(p.key) if p.key is not None else 0, len(sample))
        if lk not in self.layouts:
            try:
                self.layouts[lk] = layout_of(ts, p.msgtype, sample, cdr)
            except (LayoutError, ValueError, KeyError, IndexError, TypeError, struct.error):
                self.layouts[lk] = None  # a damaged or unusual sample: rosbags decodes
        return self.layouts[lk]

    def _decode_group(self, topic: str, p: _Pending, codec: tuple[Any, bool], idx: I64,
                      log_ns: I64, seq_all: I64) -> None:
        """Payloads ``idx`` (all of one length) viewed through their layout; the rows that
        do not match the layout's sample go through rosbags."""
        payloads = p.payloads
        lay = self._layout(topic, p, *codec, payloads[idx[0]])
        if lay is None:
            self._slow(topic, p, idx.tolist())
            return
        group = payloads if idx.size == len(payloads) else [payloads[i] for i in idx]
        rows, ok = view_batch(lay, group)
        good, bad = idx[ok], idx[~ok]
        if good.size:
            log_arr = log_ns[good]
            try:
                cols = columns_of(p.msgtype, self.sink.kinds[topic], lay,
                                  rows if bad.size == 0 else rows[ok], log_arr, self.use_log,
                                  self.joints)
            except (NotHot, ValueError, IndexError, KeyError):
                bad, good = idx, idx[:0]
        if good.size:
            good_payloads = group if bad.size == 0 else [payloads[i] for i in good]
            digests = np.fromiter(map(zlib.crc32, good_payloads), np.int64, good.size)
            seq = seq_all[good]
            if self.sink.kinds[topic] == "tf":
                self._write_tf(topic, cols, log_arr, digests, seq)
            else:
                self.sink.writer_for(topic).append_batch(
                    cols.stamps, log_arr, digests, seq, cols.fixed, cols.ragged,
                    cols.frame_id, cols.child_frame_id)
        if bad.size:
            self._slow(topic, p, bad.tolist())

    def _write_tf(self, topic: str, cols: Columns, log_arr: I64, digests: I64, seq: I64
                  ) -> None:
        """The k transforms of each of n tf messages as n·k rows of the merged tf stream."""
        k = len(cols.tf_pairs)
        if not k:
            return
        frames = self.sink.frames
        par = np.array([frames.setdefault(a, len(frames)) for a, _ in cols.tf_pairs], np.int32)
        chi = np.array([frames.setdefault(b, len(frames)) for _, b in cols.tf_pairs], np.int32)
        n = seq.size
        fixed = {**cols.fixed, "parent": np.tile(par, n), "child": np.tile(chi, n),
                 "static": np.full(n * k, topic == "/tf_static")}
        # a message's transforms differ by slot, not only by payload
        slot = np.tile(np.arange(k, dtype=np.int64), n)
        self.sink.tf.append_batch(cols.stamps, np.repeat(log_arr, k),
                                  np.repeat(digests, k) * 64 + slot,
                                  np.repeat(seq, k) * 64 + slot, fixed, {}, None)

    def _slow(self, topic: str, p: _Pending, idx: list[int]) -> None:
        """Messages ``idx`` decoded one by one by rosbags (or rejected and counted)."""
        kind, sink = self.sink.kinds[topic], self.sink
        for i in idx:
            data, log_ns, seq = p.payloads[i], p.log_ns[i], p.seq[i]
            try:
                msg = self.reader.deserialize(p.key, p.msgtype, data)
                rec = convert(p.msgtype, msg, log_ns, self.use_log, static=topic == "/tf_static",
                              left_joint=self.joints[0], right_joint=self.joints[1])
            except Exception as err:  # noqa: BLE001 - rosbags on a lying payload raises any
                self.reader.reject(topic, p.msgtype, log_ns, err)  # kind: rejected, counted
                continue
            if rec is None:
                continue
            digest = zlib.crc32(data)
            if isinstance(rec, list):
                for j, t in enumerate(rec):
                    row = record_row("tf", t, sink.frames)
                    row["_digest"] = digest * 64 + j
                    sink.tf.append(t.stamp_ns, log_ns, row, None, seq=seq * 64 + j)
                continue
            row = record_row(kind, rec)
            row["_digest"] = digest
            sink.writer_for(topic).append(rec.stamp_ns, log_ns, row,
                                          getattr(rec, "frame_id", None),
                                          getattr(rec, "child_frame_id", ""), seq=seq)


# --------------------------------------------------------------------------------------------
# ingest: read, finish the streams, write the manifest

@dataclass
class IngestResult:
    """What ingest wrote and found."""

    manifest: dict[str, Any]
    findings: list[Finding] = field(default_factory=list)

    def stage_result(self, log_path: Path) -> StageResult:
        """The ingest run's metrics, summary line and findings (logged), for its run folder
        (the arrays and manifest.yaml are in it already)."""
        m = self.manifest
        metrics = {"streams": {t: s["count"] for t, s in m["streams"].items()},
                   "selected": m["selected"], "findings": len(self.findings),
                   "skipped_messages": sum(m["skipped"].values()),
                   "undecodable_messages": sum(m["undecodable"].values())}
        summary = f"ingested {log_path}: " + ", ".join(
            f"{t} {s['count']}" for t, s in m["streams"].items())
        loud = ("warning", "error")
        return StageResult(metrics, summary,
                           notes=[str(f) for f in self.findings if f.severity not in loud],
                           warnings=[str(f) for f in self.findings if f.severity in loud])


def ingest_log(path: Path, out: Path, opts: ReadOptions, progress: Progress = no_progress,
               fast: bool = True, sha256: str | None = None) -> IngestResult:
    """Read the log at ``path`` into the dataset folder ``out`` (which must exist, empty).

    ``fast=False`` decodes every message with rosbags (the reference the fast path is
    tested against); ``sha256`` of the log goes into the manifest's source.
    """
    with open_log(path, opts) as reader:
        return _ingest(reader, Path(path), out, opts, progress, fast=fast, sha256=sha256)


def _ingest(reader: LogReader, path: Path, out: Path, opts: ReadOptions, progress: Progress,
            all_topics: bool = False, fast: bool = True, sha256: str | None = None,
            topics: dict[str, TopicInfo] | None = None) -> IngestResult:
    """Read, finish every stream, validate and write manifest.yaml (the named steps)."""
    topics = dict(reader.topics() if topics is None else topics)
    selected, kinds = select_topics({t: (i.msgtype, i.count) for t, i in topics.items()},
                                    opts.ingest.topics)
    for kind, topic in selected.items():
        log.info("%s stream: %s (%s)", kind, topic, topics[topic].msgtype)
    read_topics = list(topics) if all_topics else [t for t in topics if t in kinds]
    sink = _Sink(out, kinds)
    try:
        _read(reader, path, topics, read_topics, sink, opts, progress, fast)
    except BaseException:
        sink.abort()
        raise
    skipped = _skipped(reader, topics, read_topics)
    if opts.ground_truth is not None:
        _add_tum_ground_truth(sink, Path(opts.ground_truth), topics, selected)
    findings: list[Finding] = list(reader.findings)
    streams = _finish_streams(sink, topics, int(opts.ingest.gap_warning_s * 1e9), findings)
    frames = _finish_tf(sink, streams)
    source = {"path": str(path.resolve()), "kind": reader.kind}
    if sha256 is not None:
        source["sha256"] = sha256
    manifest = _manifest(source, selected, frames, streams, topics, skipped,
                         dict(reader.undecodable))
    return _validated(out, manifest, findings, opts)


def _manifest(source: dict[str, str], selected: dict[str, str], frames: list[str],
              streams: dict[str, Any], topics: dict[str, TopicInfo], skipped: dict[str, int],
              undecodable: dict[str, int]) -> dict[str, Any]:
    """The manifest of a dataset (kinds whose topic gave no stream are not selected: e.g.
    a JointState without the wheel joints)."""
    return {
        "format_version": MANIFEST_VERSION,
        "source": source,
        "selected": {k: t for k, t in selected.items() if t in streams},
        "frames": frames,
        "streams": streams,
        "topics": {t: {"msgtype": i.msgtype, "count": i.count} for t, i in topics.items()},
        "skipped": skipped,
        "undecodable": undecodable,
    }


def _validated(out: Path, manifest: dict[str, Any], findings: list[Finding],
               opts: ReadOptions) -> IngestResult:
    """The dataset read back and validated; its static transforms and every finding into
    the manifest, written last (a folder with manifest.yaml is a whole dataset)."""
    ds = read_dataset(out, manifest)
    findings += validate(ds, opts)
    manifest["static_transforms"] = _static_list(ds)
    manifest["findings"] = [str(f) for f in findings]
    (out / "manifest.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return IngestResult(manifest, findings)


def _read(reader: LogReader, path: Path, topics: dict[str, TopicInfo], read_topics: list[str],
          sink: _Sink, opts: ReadOptions, progress: Progress, fast: bool) -> None:
    """Every message of ``read_topics`` into the sink, batched where the reader has raw
    payloads; a log that yields nothing at all is a DataError."""
    total = sum(topics[t].count or 0 for t in read_topics)
    with progress("reading", total or None) as tick:
        if fast and reader.raw_payloads:
            n_read = _BatchDecoder(reader, sink, opts).run(read_topics, tick)
        else:
            n_read = _read_records(reader, read_topics, sink, tick)
    unread = sum(i.count or 0 for t, i in topics.items() if t not in read_topics)
    if n_read == 0 and unread == 0 and not any(reader.undecodable.values()):
        raise _no_messages(path, reader.findings)


def _no_messages(path: Path, findings: list[Finding]) -> DataError:
    """The error for a log from which not one message could be read (a cut header, a
    damaged or empty file), naming what the reader found wrong."""
    why = next((f.message for f in findings if f.severity in ("warning", "error")), None)
    return DataError(f"{path}: no message could be read from this log" + (
        f" ({' '.join(why.split())})" if why else ": it holds none"))


def _add_tum_ground_truth(sink: _Sink, tum: Path, topics: dict[str, TopicInfo],
                          selected: dict[str, str]) -> None:
    """A TUM trajectory file as the ground-truth stream (it replaces the log's choice)."""
    topic = f"tum:{tum.name}"
    st, pos, quat = read_tum(tum)
    sink.kinds[topic] = "ground_truth"
    sink.writer_for(topic).append_batch(
        st, st, np.arange(st.size), np.arange(st.size),
        {"position": pos, "orientation": quat, "covariance": np.full((st.size, 6, 6), np.nan)},
        {}, "world")
    topics[topic] = TopicInfo(topic, "tum", int(st.size))
    selected["ground_truth"] = topic
    log.info("ground truth from %s", tum)


def _finish_streams(sink: _Sink, topics: dict[str, TopicInfo], gap_ns: int,
                    findings: list[Finding]) -> dict[str, Any]:
    """Each stream's sorted arrays and its manifest entry; its clean-up into ``findings``."""
    streams: dict[str, Any] = {}
    for topic, w in sink.writers.items():
        files, rep = w.finish(gap_ns)
        streams[topic] = {"kind": sink.kinds[topic], "msgtype": topics[topic].msgtype,
                          "count": rep["kept"], "frame_id": w.frame_id or "",
                          "child_frame_id": w.child_frame_id, "files": files,
                          "stats": rep["stats"]}
        findings += _cleanup_findings(topic, rep, w)
    return streams


def _finish_tf(sink: _Sink, streams: dict[str, Any]) -> list[str]:
    """The merged tf stream (frame indices renumbered in sorted-name order, the same
    whichever path met them first) into ``streams``; the frame names."""
    tf_files, tf_rep = sink.tf.finish(2**62)
    frames = sink.frames
    frame_list = sorted(frames)
    if not tf_rep["records"]:
        for p in tf_files.values():
            (sink.out / p).unlink()
        return frame_list
    remap = np.zeros(max(len(frames), 1), np.int32)
    for name, i in frames.items():
        remap[i] = frame_list.index(name)
    for col in ("parent", "child"):
        arr = np.load(sink.out / tf_files[col])
        np.save(sink.out / tf_files[col], remap[arr])
    streams["tf"] = {"kind": "tf", "msgtype": "tf2_msgs/msg/TFMessage",
                     "count": tf_rep["kept"], "frame_id": "", "child_frame_id": "",
                     "files": tf_files}
    return frame_list


def _skipped(reader: LogReader, topics: dict[str, TopicInfo], read: list[str]
             ) -> dict[str, int]:
    """Messages not turned into records: types loctool does not use, joints not found."""
    out = dict(reader.skipped)
    for t, info in topics.items():
        if t not in read and info.count:
            out[t] = out.get(t, 0) + info.count
    return out


def _cleanup_findings(topic: str, rep: dict[str, Any], w: _ColumnWriter) -> list[Finding]:
    out = []
    if rep["out_of_order"]:
        out.append(Finding("warning", topic, f"{rep['out_of_order']} time jump(s) backwards; "
                           "records sorted by stamp"))
    if rep["duplicates"]:
        out.append(Finding("warning", topic, f"{rep['duplicates']} exact duplicate(s) dropped"))
    if rep["gaps"]:
        longest = max(b - a for a, b in rep["gaps"]) * 1e-9
        out.append(Finding("warning", topic, f"{len(rep['gaps'])} gap(s) longer than the "
                           f"warning threshold, longest {longest:.2f} s at stamp "
                           f"{rep['gaps'][0][0]}"))
    if w.frame_changes:
        out.append(Finding("warning", topic, f"frame_id changes {w.frame_changes} time(s) "
                           f"(first: {w.frame_id!r})"))
    return out


def validate(ds: Dataset, opts: ReadOptions) -> list[Finding]:
    """Findings in the spirit of Cartographer's rosbag_validate."""
    out: list[Finding] = []
    meta = ds.info.get("streams", {})
    for topic, s in ds.streams.items():
        st = meta.get(topic, {}).get("stats", {})
        off = st.get("header_log_offset_median_s")
        if s.kind != "tf" and off is not None and off > 1.0:
            out.append(Finding("warning", topic, f"header stamps differ from log time by "
                               f"{off:.3f} s (median); use ingest.time_source: log if "
                               "the headers are wrong"))
        g = st.get("imu_acceleration_median")
        if s.kind == "imu" and g is not None and not 3.0 <= g <= 30.0:
            out.append(Finding("warning", topic, f"IMU acceleration magnitude {g:.2f} m/s²"
                               " (median) is outside [3, 30]: not in m/s² or gravity "
                               "removed?"))
    tf = TfBuffer(ds.streams.get("tf"), ds.frames)
    base = opts.robot.base_frame
    for topic, s in ds.streams.items():
        if s.kind in ("scan", "pointcloud", "imu") and s.frame_id and s.frame_id != base:
            if not tf.can_transform(base, s.frame_id):
                out.append(Finding("note", topic, f"frame {s.frame_id!r} is not connected to "
                                   f"{base!r} in tf; its mounting comes from the robot profile"))
    return out


def _static_list(ds: Dataset) -> list[dict[str, Any]]:
    tf = TfBuffer(ds.streams.get("tf"), ds.frames)
    return [{"parent": p, "child": c, "translation": [float(v) for v in t],
             "rotation": [float(v) for v in r]} for (p, c), (t, r) in tf.static.items()]


def load_dataset(path: Path | str, opts: ReadOptions | None = None,
                 progress: Progress = no_progress) -> Dataset:
    """A raw log or an ingested dataset folder as a Dataset (a raw log is ingested to a
    scratch folder first, so memory stays bounded: inside the active run folder, else in the
    system temp dir, see :mod:`loctool.formats.scratch`)."""
    path = Path(path)
    if is_dataset(path):
        return read_dataset(path)
    tmp = scratch_dir("ingest")
    ingest_log(path, tmp, opts or ReadOptions(), progress)
    ds = read_dataset(tmp)
    # a run of `loctool simulate` has its truth.yaml beside the log: its robot is the
    # profile's by construction
    simulated = (path.parent / "truth.yaml").is_file()
    return dataclasses.replace(ds, info={**ds.info, "simulated": simulated})


# --------------------------------------------------------------------------------------------
# `loctool info`: every topic read into a scratch dataset, reported

@dataclass(frozen=True)
class TopicRow:
    """One topic of a log as info reports it (stamps and rates of what was read)."""

    topic: str
    type: str
    count: int | None
    rate_hz: float | None
    first_stamp_ns: int | None
    last_stamp_ns: int | None
    duration_s: float | None
    stream: str | None  # the stream kind it was read as, None: not a stream


@dataclass(frozen=True)
class LogReport:
    """What `loctool info` prints: topics, chosen streams, frames, counts and findings."""

    log: str
    kind: str
    topics: list[TopicRow]
    selected: dict[str, str]
    frames: list[str]
    static_transforms: list[dict[str, Any]]
    skipped: dict[str, int]
    undecodable: dict[str, int]
    findings: list[str]

    def as_dict(self) -> dict[str, Any]:
        """The report as plain data (info --json)."""
        return dataclasses.asdict(self)

    def lines(self) -> list[str]:
        """The report as text: a header, a table of topics, the streams, the findings."""
        w = max([len(r.topic) for r in self.topics] + [5])
        tw = max([len(r.type) for r in self.topics] + [4])
        out = [f"{self.log}  ({self.kind})",
               f"{'topic':<{w}}  {'type':<{tw}}  {'count':>7}  {'rate Hz':>8}  "
               f"{'first stamp s':>20}  {'duration s':>10}  stream"]
        for r in self.topics:
            rate = "-" if r.rate_hz is None else f"{r.rate_hz:.2f}"
            dur = "-" if r.duration_s is None else f"{r.duration_s:.2f}"
            count = "-" if r.count is None else str(r.count)
            out.append(f"{r.topic:<{w}}  {r.type:<{tw}}  {count:>7}  {rate:>8}  "
                       f"{_fmt_stamp(r.first_stamp_ns):>20}  {dur:>10}  {r.stream or ''}")
        if self.selected:
            out.append("streams: " + ", ".join(f"{k}={v}" for k, v in self.selected.items()))
        out += [f"  {f}" for f in self.findings]
        return out


def _fmt_stamp(ns: int | None) -> str:
    return "-" if ns is None else f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def log_report(path: Path | str, opts: ReadOptions | None = None,
               progress: Progress = no_progress) -> LogReport:
    """Every topic of the log at ``path`` read (into a scratch dataset, removed after) and
    reported with its count, rate, span, the streams chosen and the findings."""
    path = Path(path)
    opts = opts or ReadOptions()
    tmp = scratch_dir("info")
    try:
        with open_log(path, opts) as reader:
            topics = reader.topics()
            res = _ingest(reader, path, tmp, opts, progress, all_topics=True, topics=topics)
        ds = read_dataset(tmp, res.manifest)
        m = res.manifest
        return LogReport(str(path), reader.kind,
                         [_topic_row(t, i, ds, reader.log_stats) for t, i in topics.items()],
                         dict(ds.selected), list(ds.frames), m.get("static_transforms", []),
                         m["skipped"], m["undecodable"], [str(f) for f in res.findings])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _topic_row(name: str, info: TopicInfo, ds: Dataset, stats: dict[str, list[int]]
               ) -> TopicRow:
    """A topic's count, span and rate: from its stream, else from the log times read."""
    s = ds.streams.get(name)
    first = last = None
    n = info.count
    if s is not None and len(s):
        first, last = int(s.stamps[0]), int(s.stamps[-1])
    elif name in stats:
        first, last = stats[name][1], stats[name][2]
    if n is None and name in stats:
        n = stats[name][0]
    dur = (last - first) * 1e-9 if first is not None and last is not None else None
    rate = (n - 1) / dur if n and n > 1 and dur else None
    return TopicRow(name, info.msgtype, n, None if rate is None else round(rate, 3), first,
                    last, None if dur is None else round(dur, 6),
                    s.kind if s is not None else None)


# --------------------------------------------------------------------------------------------
# other readings of a log

def read_string_topic(path: Path, topic: str, opts: ReadOptions | None = None
                      ) -> list[tuple[int, str]]:
    """(log time ns, text) of every std_msgs/String message on ``topic``."""
    out = []
    with open_log(path, opts) as r:
        known = r.topics()
        if topic not in known:
            raise DataError(f"{path}: no topic {topic}; topics: {', '.join(sorted(known))}")
        for _, msgtype, log_ns, data, key in r.raw([topic]):
            if msgtype not in ("std_msgs/msg/String", "std_msgs/String"):
                raise DataError(f"{path}: {topic} carries {msgtype}, not std_msgs/String")
            out.append((int(log_ns), str(r.deserialize(key, msgtype, data).data)))
    return out
