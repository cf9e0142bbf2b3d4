"""Ingested datasets: `manifest.yaml` plus one uncompressed, memory-mappable `.npy` per array.

Ingest streams every record's columns to disk as it reads (memory does not grow with the
log), then sorts by stamp, drops exact duplicates and writes the final arrays block by block.
Every later command accepts a raw log or such a folder (:func:`load_dataset`).
"""

from __future__ import annotations

import logging
import re
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from loctool.pipeline.errors import DataError, FormatError
from loctool.pipeline.ingest import clean_stamps, select_topics
from loctool.pipeline.records import (
    GroundTruth,
    Imu,
    Odometry,
    PointCloud,
    Transform,
    WheelEncoders,
)
from loctool.pipeline.streams import COLUMNS, RAGGED, Dataset, Stream, TfBuffer, record_row

from .logs import Finding, ReaderBase, ReadOptions, TopicInfo, one_line, open_log, read_log_yaml
from .scratch import scratch_dir

log = logging.getLogger("loctool")

MANIFEST_VERSION = 1
BLOCK_BYTES = 4 << 20  # rows are copied in blocks of about this size: RSS stays bounded
BATCH = 1024           # raw messages decoded together, per topic ...
BATCH_BYTES = 2 << 20  # ... or fewer when they are large (point clouds)


def _safe(topic: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", topic.strip("/")) or "root"


class _ColumnWriter:
    """Appends one stream's rows to part files; finish() writes sorted .npy arrays."""

    def __init__(self, folder: Path, prefix: str, kind: str):
        self.folder, self.prefix, self.kind = folder, prefix, kind
        self.n = 0
        self.frame_id: str | None = None
        self.child_frame_id = ""
        self.frame_changes = 0
        self._fixed = COLUMNS[kind]
        self._files: dict[str, Any] = {}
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
            dt = self._ragged_dtype.setdefault(r, arr.dtype)
            f[r].write(arr.astype(dt, copy=False).tobytes())
            f[f"{r}.len"].write(np.full(b, arr.shape[1] if arr.ndim > 1 else 0,
                                        np.int64).tobytes())
        self._frames(frame, child, b)
        self.n += b

    def append(self, stamp: int, log_ns: int, row: dict[str, Any], frame: str | None,
               child: str = "", seq: int | None = None) -> None:
        f = self._files
        f["stamps"].write(np.int64(stamp).tobytes())
        f["log_stamps"].write(np.int64(log_ns).tobytes())
        f["digest"].write(np.int64(row["_digest"]).tobytes())
        f["seq"].write(np.int64(self.n if seq is None else seq).tobytes())
        for name, (dt, shape) in self._fixed.items():
            f[name].write(np.asarray(row[name], dtype=dt).reshape(shape).tobytes())
        for r in RAGGED.get(self.kind, ()):
            arr = np.ascontiguousarray(row[r])
            dt = self._ragged_dtype.setdefault(r, arr.dtype)
            if arr.dtype != dt:
                if arr.dtype.names and dt.names and set(dt.names) <= set(arr.dtype.names):
                    arr = np.ascontiguousarray(arr[list(dt.names)]).astype(dt)
                else:
                    raise FormatError(f"{self.prefix}: {r} changes type from {dt} to {arr.dtype}")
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
        # validation figures while the stamps are in memory (the finished arrays are not
        # read again: their pages would count in RSS)
        stats: dict[str, float] = {}
        if self.n:
            log_ns = np.fromfile(self._part("log_stamps"), np.int64)
            stats["header_log_offset_median_s"] = float(np.median(np.abs(stamps - log_ns))) * 1e-9
            del log_ns
            if self.kind == "imu":
                acc = _read_rows(self._part("linear_acceleration"), np.dtype("f8"), 3, 0,
                                 min(self.n, 20000)).reshape(-1, 3)
                stats["imu_acceleration_median"] = float(np.median(np.linalg.norm(acc, axis=1)))
        del stamps
        files: dict[str, str] = {}

        def save_fixed(name: str, dt: str, shape: tuple[int, ...]) -> None:
            out = f"{self.prefix}.{name}.npy"
            _gather(self._part(name), np.dtype(dt), shape, order, identity,
                    self.folder / out)
            files[name] = out

        save_fixed("stamps", "i8", ())
        save_fixed("log_stamps", "i8", ())
        for name, (dt, shape) in self._fixed.items():
            save_fixed(name, dt, shape)
        for r in RAGGED.get(self.kind, ()):
            lens = np.fromfile(self._part(f"{r}.len"), np.int64)
            src_off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
            new_lens = lens[order]
            offsets = np.concatenate([[0], np.cumsum(new_lens)]).astype(np.int64)
            dt = self._ragged_dtype.get(r, np.dtype("f4"))
            out = f"{self.prefix}.{r}.npy"
            _gather_ragged(self._part(r), dt, src_off, order, identity, self.folder / out,
                           int(offsets[-1]))
            files[r] = out
            if "offsets" not in files:
                np.save(self.folder / f"{self.prefix}.offsets.npy", offsets)
                files["offsets"] = f"{self.prefix}.offsets.npy"
        for p in self.folder.glob(f".{self.prefix}.*.part"):
            p.unlink()
        report = {"records": int(self.n), "kept": int(order.size), "stats": stats,
                  "out_of_order": cleanup.out_of_order, "duplicates": cleanup.duplicates,
                  "gaps": cleanup.gaps}
        return files, report

    def abort(self) -> None:
        for fh in self._files.values():
            fh.close()


def _npy_writer(path: Path, dtype: np.dtype, shape: tuple[int, ...]) -> Any:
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


def _gather(src: Path, dtype: np.dtype, shape: tuple[int, ...], order: np.ndarray,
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


def _gather_ragged(src: Path, dtype: np.dtype, src_off: np.ndarray, order: np.ndarray,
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


@dataclass
class IngestResult:
    """What ingest wrote and found."""

    manifest: dict[str, Any]
    findings: list[Finding] = field(default_factory=list)


def ingest_log(path: Path, out: Path, opts: ReadOptions,
               progress: Callable[[int], None] | None = None, fast: bool = True) -> IngestResult:
    """Read the log at ``path`` into the dataset folder ``out`` (which must exist, empty).

    ``fast=False`` decodes every message with rosbags (the reference the fast path is
    tested against).
    """
    reader = open_log(path, opts)
    try:
        return _ingest(reader, Path(path), out, opts, progress, fast=fast)
    finally:
        reader.close()


def _ingest(reader: Any, path: Path, out: Path, opts: ReadOptions,
            progress: Callable[[int], None] | None, all_topics: bool = False,
            fast: bool = True) -> IngestResult:
    cfg = opts.ingest
    topics: dict[str, TopicInfo] = reader.topics()
    selected, kinds = select_topics({t: (i.msgtype, i.count) for t, i in topics.items()},
                                    cfg.topics)
    for kind, topic in selected.items():
        log.info("%s stream: %s (%s)", kind, topic, topics[topic].msgtype)
    writers: dict[str, _ColumnWriter] = {}
    tf_writer = _ColumnWriter(out, "tf", "tf")
    frames: dict[str, int] = {}
    names: dict[str, str] = {}
    read_topics = list(topics) if all_topics else [t for t in topics if t in kinds]
    def writer_for(topic: str) -> _ColumnWriter:
        w = writers.get(topic)
        if w is None:
            prefix = _safe(topic)
            while prefix in names.values() or prefix == "tf":
                prefix += "_"
            names[topic] = prefix
            w = writers[topic] = _ColumnWriter(out, prefix, kinds[topic])
        return w

    try:
        if fast and hasattr(reader, "raw"):
            n_read = _read_batched(reader, read_topics, kinds, writer_for, tf_writer, frames,
                                   opts, progress)
        else:
            n_read = _read_records(reader, read_topics, kinds, writer_for, tf_writer, frames,
                                   progress)
        unread = sum(i.count or 0 for t, i in topics.items() if t not in read_topics)
        if n_read == 0 and unread == 0 and not any(getattr(reader, "undecodable", {}).values()):
            raise _no_messages(path, reader.findings)
    except BaseException:
        for w in (*writers.values(), tf_writer):
            w.abort()
        raise
    gap_ns = int(cfg.gap_warning_s * 1e9)
    findings: list[Finding] = list(reader.findings)
    streams: dict[str, Any] = {}
    for topic, w in writers.items():
        files, rep = w.finish(gap_ns)
        streams[topic] = {"kind": kinds[topic], "msgtype": topics[topic].msgtype,
                          "count": rep["kept"], "frame_id": w.frame_id or "",
                          "child_frame_id": w.child_frame_id, "files": files,
                          "stats": rep["stats"]}
        findings += _cleanup_findings(topic, rep, w)
    if opts.ground_truth is not None:
        from .trajectory import read_tum

        topic = f"tum:{Path(opts.ground_truth).name}"
        st, pos, quat = read_tum(Path(opts.ground_truth))
        kinds[topic] = "ground_truth"
        w = writer_for(topic)
        w.append_batch(st, st, np.arange(st.size), np.arange(st.size),
                       {"position": pos, "orientation": quat,
                        "covariance": np.full((st.size, 6, 6), np.nan)}, {}, "world")
        topics[topic] = TopicInfo(topic, "tum", int(st.size))
        files, rep = w.finish(gap_ns)
        streams[topic] = {"kind": "ground_truth", "msgtype": "tum", "count": rep["kept"],
                          "frame_id": "world", "child_frame_id": "", "files": files,
                          "stats": rep["stats"]}
        findings += _cleanup_findings(topic, rep, w)
        selected["ground_truth"] = topic
        log.info("ground truth from %s", opts.ground_truth)
    tf_files, tf_rep = tf_writer.finish(2**62)
    frame_list = sorted(frames)
    if tf_rep["records"]:
        # frame indices in sorted-name order, the same whichever path met them first
        remap = np.zeros(max(len(frames), 1), np.int32)
        for name, i in frames.items():
            remap[i] = frame_list.index(name)
        for col in ("parent", "child"):
            arr = np.load(out / tf_files[col])
            np.save(out / tf_files[col], remap[arr])
        streams["tf"] = {"kind": "tf", "msgtype": "tf2_msgs/msg/TFMessage",
                         "count": tf_rep["kept"], "frame_id": "", "child_frame_id": "",
                         "files": tf_files}
    else:
        for p in tf_files.values():
            (out / p).unlink()
    for kind, topic in list(selected.items()):
        if topic not in streams:  # e.g. a JointState without the wheel joints
            del selected[kind]
    manifest = {
        "format_version": MANIFEST_VERSION,
        "source": {"path": str(path.resolve()), "kind": reader.kind},
        "selected": dict(selected),
        "frames": frame_list,
        "streams": streams,
        "topics": {t: {"msgtype": i.msgtype, "count": i.count} for t, i in topics.items()},
        "skipped": _skipped(reader, topics, read_topics),
        "undecodable": dict(getattr(reader, "undecodable", {})),
    }
    ds = read_dataset(out, manifest)
    findings += validate(ds, opts)
    manifest["static_transforms"] = _static_list(ds)
    manifest["findings"] = [str(f) for f in findings]
    (out / "manifest.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return IngestResult(manifest, findings)


def _no_messages(path: Path, findings: list[Finding]) -> DataError:
    """The error for a log from which not one message could be read (a cut header, a
    damaged or empty file), naming what the reader found wrong."""
    why = next((f.message for f in findings if f.severity in ("warning", "error")), None)
    return DataError(f"{path}: no message could be read from this log" + (
        f" ({' '.join(why.split())})" if why else ": it holds none"))


def _read_records(reader: Any, read_topics: list[str], kinds: dict[str, str],
                  writer_for: Callable[[str], _ColumnWriter], tf_writer: _ColumnWriter,
                  frames: dict[str, int], progress: Callable[[int], None] | None) -> int:
    """Generic path: one record at a time (CARMEN logs, datasets); returns the count."""
    counted = 0
    for topic, log_ns, rec in reader.messages(read_topics):
        counted += 1
        if progress is not None and counted % 1000 == 0:
            progress(1000)
        if isinstance(rec, list):
            for t in rec:
                tf_writer.append(t.stamp_ns, log_ns, record_row("tf", t, frames), None)
            continue
        if topic not in kinds:
            continue
        writer_for(topic).append(rec.stamp_ns, log_ns, record_row(kinds[topic], rec),
                                 getattr(rec, "frame_id", None), getattr(rec, "child_frame_id", ""))
    return counted


class _Pending:
    __slots__ = ("msgtype", "key", "payloads", "log_ns", "seq", "nbytes")

    def __init__(self, msgtype: str, key: Any):
        self.msgtype, self.key = msgtype, key
        self.payloads: list[bytes] = []
        self.log_ns: list[int] = []
        self.seq: list[int] = []  # file-order index of each message in the whole log
        self.nbytes = 0


def _read_batched(reader: Any, read_topics: list[str], kinds: dict[str, str],
                  writer_for: Callable[[str], _ColumnWriter], tf_writer: _ColumnWriter,
                  frames: dict[str, int], opts: ReadOptions,
                  progress: Callable[[int], None] | None) -> int:
    """Fast path for ROS logs: raw payloads gathered per topic, decoded a batch at a time
    through structured dtypes (cdrview); what does not fit goes through rosbags. Returns
    how many messages the reader yielded."""
    from .cdrview import LayoutError, NotHot, columns_of, layout_of, view_batch
    from .rosmsg import convert

    use_log = opts.ingest.time_source == "log"
    joints = (opts.robot.left_wheel_joint, opts.robot.right_wheel_joint)
    pending: dict[str, _Pending] = {}
    layouts: dict[tuple[str, int, int], Any] = {}

    def slow(topic: str, p: _Pending, idx: list[int]) -> None:
        kind = kinds[topic]
        for i in idx:
            data, log_ns = p.payloads[i], p.log_ns[i]
            seq = p.seq[i]
            try:
                msg = reader.deserialize(p.key, p.msgtype, data)
                rec = convert(p.msgtype, msg, log_ns, use_log, static=topic == "/tf_static",
                              left_joint=joints[0], right_joint=joints[1])
            except Exception as err:
                reader.reject(topic, p.msgtype, log_ns, err)
                continue
            if rec is None:
                continue
            digest = zlib.crc32(data)
            if isinstance(rec, list):
                for j, t in enumerate(rec):
                    row = record_row("tf", t, frames)
                    row["_digest"] = digest * 64 + j
                    tf_writer.append(t.stamp_ns, log_ns, row, None, seq=seq * 64 + j)
                continue
            row = record_row(kind, rec)
            row["_digest"] = digest
            writer_for(topic).append(rec.stamp_ns, log_ns, row, getattr(rec, "frame_id", None),
                                     getattr(rec, "child_frame_id", ""), seq=seq)

    def flush(topic: str) -> None:
        p = pending[topic]
        if not p.payloads:
            return
        kind = kinds[topic]
        try:
            ts, cdr = reader.codec(p.key)
        except Exception:  # no decoder for this encoding: each message is rejected, counted
            slow(topic, p, list(range(len(p.payloads))))
            pending[topic] = _Pending(p.msgtype, p.key)
            return
        payloads = p.payloads
        lens = np.fromiter(map(len, payloads), np.int64, len(payloads))
        log_all = np.array(p.log_ns, np.int64)
        seq_all = np.array(p.seq, np.int64)
        for length in np.unique(lens):
            idx = np.nonzero(lens == length)[0]
            lk = (topic, id(p.key) if p.key is not None else 0, int(length))
            lay = layouts.get(lk, False)
            if lay is False:
                try:
                    lay = layout_of(ts, p.msgtype, payloads[idx[0]], cdr)
                except (LayoutError, ValueError, KeyError, IndexError, TypeError, struct.error):
                    lay = None  # a damaged or unusual sample: rosbags decodes (and rejects)
                layouts[lk] = lay
            if lay is None:
                slow(topic, p, idx.tolist())
                continue
            group = payloads if idx.size == len(payloads) else [payloads[i] for i in idx]
            rows, ok = view_batch(lay, group)
            good, bad = idx[ok], idx[~ok]
            if good.size:
                sel = rows if bad.size == 0 else rows[ok]
                log_arr = log_all[good]
                try:
                    cols = columns_of(p.msgtype, kind, lay, sel, log_arr, use_log, joints)
                except (NotHot, ValueError, IndexError, KeyError):
                    bad, good = idx, idx[:0]
            if good.size:
                good_payloads = group if bad.size == 0 else [payloads[i] for i in good]
                digests = np.fromiter(map(zlib.crc32, good_payloads), np.int64, good.size)
                if kind == "tf":
                    k = len(cols.tf_pairs)
                    if k:
                        par = np.array([frames.setdefault(a, len(frames))
                                        for a, _ in cols.tf_pairs], np.int32)
                        chi = np.array([frames.setdefault(b, len(frames))
                                        for _, b in cols.tf_pairs], np.int32)
                        n = good.size
                        fixed = {**cols.fixed, "parent": np.tile(par, n),
                                 "child": np.tile(chi, n),
                                 "static": np.full(n * k, topic == "/tf_static")}
                        # a message's transforms differ by slot, not only by payload
                        slot = np.tile(np.arange(k, dtype=np.int64), n)
                        seq = np.repeat(seq_all[good], k) * 64 + slot
                        tf_writer.append_batch(cols.stamps, np.repeat(log_arr, k),
                                               np.repeat(digests, k) * 64 + slot, seq, fixed,
                                               {}, None)
                else:
                    writer_for(topic).append_batch(
                        cols.stamps, log_arr, digests, seq_all[good], cols.fixed,
                        cols.ragged, cols.frame_id, cols.child_frame_id)
            if bad.size:
                slow(topic, p, bad.tolist())
        pending[topic] = _Pending(p.msgtype, p.key)

    counted = 0
    progress_done = [0]
    others = 0  # messages of topics that are no stream
    for topic, msgtype, log_ns, data, key in reader.raw(read_topics):
        p = pending.get(topic)
        if p is None or p.key is not key:
            if topic not in kinds:
                reader.skipped[topic] = reader.skipped.get(topic, 0) + 1
                reader.note_log_time(topic, log_ns)
                others += 1
                continue
            if p is not None:
                flush(topic)
            p = pending[topic] = _Pending(msgtype, key)
        p.payloads.append(data)
        p.log_ns.append(log_ns)
        p.seq.append(counted)
        counted += 1
        p.nbytes += len(data)
        if len(p.payloads) >= BATCH or p.nbytes > BATCH_BYTES:
            flush(topic)
            if progress is not None:
                progress(counted - progress_done[0])
                progress_done[0] = counted
    for topic in list(pending):
        flush(topic)
    return counted + others


def _skipped(reader: Any, topics: dict[str, TopicInfo], read: list[str]) -> dict[str, int]:
    """Messages not turned into records: types loctool does not use, joints not found."""
    out = dict(getattr(reader, "skipped", {}))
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


_REINGEST = "re-run `loctool ingest` on the source log"


def read_dataset(folder: Path, manifest: dict[str, Any] | None = None) -> Dataset:
    """A dataset folder as a Dataset whose arrays are memory-mapped; a damaged manifest or
    array (unreadable, wrong shape, offsets or frame indices out of range) is a FormatError."""
    folder = Path(folder)
    path = folder / "manifest.yaml"
    if manifest is None:
        manifest = read_log_yaml(path, "loctool dataset manifest", _REINGEST)
    if not isinstance(manifest, dict) or manifest.get("format_version") != MANIFEST_VERSION:
        raise FormatError(f"{folder}/manifest.yaml is not a loctool dataset manifest "
                          f"(format_version {MANIFEST_VERSION})")
    metas = manifest.get("streams")
    selected = manifest.get("selected")
    frames = manifest.get("frames", [])
    source = manifest.get("source")
    for key, value, want in (("streams", metas, dict), ("selected", selected, dict),
                             ("frames", frames, list), ("source", source, dict)):
        if not isinstance(value, want):
            raise FormatError(f"{path}: {key} must be a {want.__name__}: {_REINGEST}")
    streams = {}
    for topic, meta in metas.items():
        streams[topic] = _read_stream(folder, str(topic), meta, len(frames))
    for kind, topic in selected.items():
        if topic not in streams:
            raise FormatError(f"{path}: selected.{kind} names {topic!r}, which is no stream: "
                              f"{_REINGEST}")
    return Dataset(str(source.get("path", "")), streams, dict(selected),
                   tuple(str(f) for f in frames), manifest)


def _read_stream(folder: Path, topic: str, meta: Any, n_frames: int) -> Stream:
    """One stream of a dataset folder, its arrays checked against each other."""
    where = f"{folder}/manifest.yaml: streams.{topic}"
    files = meta.get("files") if isinstance(meta, dict) else None
    kind = meta.get("kind") if isinstance(meta, dict) else None
    if kind not in COLUMNS or not isinstance(files, dict) or "stamps" not in files:
        raise FormatError(f"{where} needs a known kind and files with stamps: {_REINGEST}")
    cols = {}
    for name, fname in files.items():
        try:
            cols[name] = np.load(folder / str(fname), mmap_mode="r", allow_pickle=False)
        except Exception as err:  # numpy raises several kinds on a damaged .npy header
            raise FormatError(f"{folder}/{fname} cannot be read ({one_line(err)}): "
                              f"{_REINGEST}") from err
    _check_columns(folder, kind, files, cols, n_frames)
    stamps = cols.pop("stamps")
    log_stamps = cols.pop("log_stamps", None)
    return Stream(kind, topic, str(meta.get("msgtype", "")), str(meta.get("frame_id", "")),
                  str(meta.get("child_frame_id", "")), stamps, cols, log_stamps)


def _check_columns(folder: Path, kind: str, files: dict[str, Any], cols: dict[str, Any],
                   n_frames: int) -> None:
    """Every column has a row per stamp; offsets and tf frame indices are in range."""
    def bad(name: str, problem: str) -> FormatError:
        return FormatError(f"{folder}/{files.get(name, name)}: {problem}: {_REINGEST}")

    n = cols["stamps"].shape[0] if cols["stamps"].ndim == 1 else -1
    if n < 0 or cols["stamps"].dtype.kind != "i":
        raise bad("stamps", "stamps must be one int64 column")
    for name in ("log_stamps", *COLUMNS[kind]) if "log_stamps" in cols else COLUMNS[kind]:
        want = (n, *COLUMNS[kind][name][1]) if name in COLUMNS[kind] else (n,)
        if name not in cols:
            raise bad(name, f"the {kind} column {name} is missing")
        if cols[name].shape != want:
            raise bad(name, f"shape {cols[name].shape}, {want} expected")
    ragged = RAGGED.get(kind, ())
    if ragged:
        off = cols.get("offsets")
        if off is None or off.shape != (n + 1,) or off.dtype.kind != "i":
            raise bad("offsets", f"offsets must be {n + 1} integers")
        steps = np.diff(off)
        if off[0] != 0 or (steps.size and steps.min() < 0):
            raise bad("offsets", "offsets must start at 0 and never decrease")
        for name in ragged:
            if name not in cols or cols[name].shape[:1] != (int(off[-1]),):
                raise bad(name, f"{int(off[-1])} values expected (the last offset)")
    if kind == "tf":
        for name in ("parent", "child"):
            idx = cols[name]
            if idx.size and (idx.min() < 0 or idx.max() >= n_frames):
                raise bad(name, f"frame indices outside the manifest's {n_frames} frames")


def load_dataset(path: Path | str, opts: ReadOptions | None = None,
                 progress: Callable[[int], None] | None = None) -> Dataset:
    """A raw log or an ingested dataset folder as a Dataset (a raw log is ingested to a
    scratch folder first, so memory stays bounded: inside the active run folder, else in the
    system temp dir, see :mod:`loctool.formats.scratch`)."""

    path = Path(path)
    opts = opts or ReadOptions()
    if path.is_dir() and (path / "manifest.yaml").is_file():
        return read_dataset(path)
    tmp = scratch_dir("ingest")
    ingest_log(path, tmp, opts, progress)
    return read_dataset(tmp)


class DatasetReader(ReaderBase):
    """An ingested dataset as a log reader (the same records as the raw log)."""

    kind = "dataset"

    def __init__(self, path: Path, opts: ReadOptions):
        self.path = path
        self.opts = opts
        self.ds = read_dataset(path)
        self.findings: list[Finding] = []

    def topics(self) -> dict[str, TopicInfo]:
        return {t: TopicInfo(t, s.msgtype, len(s)) for t, s in self.ds.streams.items()}

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        wanted = set(topics) if topics is not None else None
        items = []
        for topic, s in self.ds.streams.items():
            if wanted is not None and topic not in wanted and not (topic == "tf" and (
                    "/tf" in wanted or "/tf_static" in wanted)):
                continue
            items += [(int(st), topic, i) for i, st in enumerate(s.stamps)]
        items.sort(key=lambda e: e[0])
        for stamp, topic, i in items:
            s = self.ds.streams[topic]
            log_ns = int(s.log_stamps[i]) if s.log_stamps is not None else stamp
            yield topic, log_ns, _record(s, i, self.ds.frames)



def _record(s: Stream, i: int, frames: tuple[str, ...]) -> Any:
    c, st = s.columns, int(s.stamps[i])
    if s.kind == "scan":
        return s.scan(i)
    if s.kind == "pointcloud":
        return PointCloud(st, s.frame_id, np.asarray(s.ragged("points", i)))
    if s.kind == "odometry":
        return Odometry(st, s.frame_id, s.child_frame_id, *(np.asarray(c[k][i]) for k in (
            "position", "orientation", "linear", "angular", "pose_covariance",
            "twist_covariance")))
    if s.kind == "wheels":
        p, v = c["position"][i], c["velocity"][i]
        return WheelEncoders(st, float(p[0]), float(p[1]), float(v[0]), float(v[1]))
    if s.kind == "imu":
        return Imu(st, s.frame_id, *(np.asarray(c[k][i]) for k in (
            "orientation", "angular_velocity", "linear_acceleration", "orientation_covariance",
            "angular_velocity_covariance", "linear_acceleration_covariance")))
    if s.kind == "ground_truth":
        cov = np.asarray(c["covariance"][i])
        return GroundTruth(st, s.frame_id, np.asarray(c["position"][i]),
                           np.asarray(c["orientation"][i]), None if np.isnan(cov).all() else cov)
    if s.kind == "tf":
        return [Transform(st, frames[c["parent"][i]], frames[c["child"][i]],
                          np.asarray(c["translation"][i]), np.asarray(c["rotation"][i]),
                          bool(c["static"][i]))]
    raise FormatError(f"unknown stream kind {s.kind}")  # pragma: no cover


def read_string_topic(path: Path, topic: str, opts: ReadOptions | None = None
                      ) -> list[tuple[int, str]]:
    """(log time ns, text) of every std_msgs/String message on ``topic``."""
    out = []
    with open_log(path, opts) as r:
        info = r.topics().get(topic)
        if info is None:
            raise DataError(f"{path}: no topic {topic}; topics: {', '.join(sorted(r.topics()))}")
        for _, msgtype, log_ns, data, key in r.raw([topic]):
            if msgtype not in ("std_msgs/msg/String", "std_msgs/String"):
                raise DataError(f"{path}: {topic} carries {msgtype}, not std_msgs/String")
            out.append((int(log_ns), str(r.deserialize(key, msgtype, data).data)))
    return out


def cloud_frames(stream) -> tuple[list[np.ndarray], list[np.ndarray] | None, str]:
    """A pointcloud stream's clouds as (N, 3) float64 arrays with their finite points,
    the per-point times when the clouds have a t, time or timestamp field (else None),
    and that field's name ('' without one)."""
    frames, times = [], []
    tname = None
    for i in range(len(stream)):
        p = np.asarray(stream.ragged("points", i))
        if tname is None:
            tname = next((n for n in ("t", "time", "timestamp") if n in p.dtype.names), "")
        xyz = np.column_stack([p["x"], p["y"], p["z"]]).astype(np.float64)
        ok = np.all(np.isfinite(xyz), axis=1)
        frames.append(xyz[ok])
        if tname:
            times.append(np.asarray(p[tname], np.float64)[ok])
    return frames, (times if tname else None), tname or ""
