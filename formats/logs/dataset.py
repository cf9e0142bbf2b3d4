"""Ingested dataset folders (`manifest.yaml` plus one .npy per column, written by
:func:`loctool.formats.dataset.ingest_log`): read memory-mapped as a Dataset, or as a log
whose records are the same as the raw log's."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from loctool.pipeline.errors import FormatError
from loctool.pipeline.records import (
    GroundTruth,
    Imu,
    Odometry,
    PointCloud,
    Transform,
    WheelEncoders,
)
from loctool.pipeline.streams import COLUMNS, RAGGED, Dataset, Stream

from .base import Item, ReaderBase, ReadOptions, TopicInfo, one_line, read_log_yaml

MANIFEST_VERSION = 1
_REINGEST = "re-run `loctool ingest` on the source log"


def sniff(path: Path) -> bool:
    """A loctool dataset folder: it holds manifest.yaml."""
    return path.is_dir() and (path / "manifest.yaml").is_file()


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
    metas = _entry(path, manifest, "streams", dict)
    selected = _entry(path, manifest, "selected", dict)
    frames = _entry(path, manifest, "frames", list, [])
    source = _entry(path, manifest, "source", dict)
    streams = {topic: _read_stream(folder, str(topic), meta, len(frames))
               for topic, meta in metas.items()}
    for kind, topic in selected.items():
        if topic not in streams:
            raise FormatError(f"{path}: selected.{kind} names {topic!r}, which is no stream: "
                              f"{_REINGEST}")
    return Dataset(str(source.get("path", "")), streams, dict(selected),
                   tuple(str(f) for f in frames), manifest)


def _entry(path: Path, manifest: dict[str, Any], key: str, want: type, default: Any = None
           ) -> Any:
    """``manifest[key]``, which must be a ``want`` (a FormatError naming the key if not)."""
    value = manifest.get(key, default)
    if not isinstance(value, want):
        raise FormatError(f"{path}: {key} must be a {want.__name__}: {_REINGEST}")
    return value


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


class DatasetReader(ReaderBase):
    """An ingested dataset as a log reader (the same records as the raw log)."""

    kind = "dataset"

    def __init__(self, path: Path, opts: ReadOptions):
        super().__init__(path, opts)
        self.ds = read_dataset(path)

    def topics(self) -> dict[str, TopicInfo]:
        """Every stream (one merged "tf" stream) with its record count."""
        return {t: TopicInfo(t, s.msgtype, len(s)) for t, s in self.ds.streams.items()}

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Item]]:
        """The records of the streams asked for, in stamp order (ties: stream order);
        "/tf" or "/tf_static" asks for the merged tf stream."""
        wanted = set(topics) if topics is not None else None
        names = [t for t in self.ds.streams if wanted is None or t in wanted or (
            t == "tf" and ("/tf" in wanted or "/tf_static" in wanted))]
        streams = [self.ds.streams[t] for t in names]
        if not streams:
            return
        stamps = np.concatenate([np.asarray(s.stamps, np.int64) for s in streams])
        which = np.repeat(np.arange(len(streams)), [len(s) for s in streams])
        index = np.concatenate([np.arange(len(s)) for s in streams])
        for k in np.argsort(stamps, kind="stable"):
            s, i = streams[which[k]], int(index[k])
            log_ns = int(s.log_stamps[i]) if s.log_stamps is not None else int(stamps[k])
            yield names[which[k]], log_ns, _record(s, i, self.ds.frames)


def _record(s: Stream, i: int, frames: tuple[str, ...]) -> Item:
    """Record i of a stream, as the raw log's reader gives it."""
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
