"""Ingest settings, and the pure stream clean-up every reader's output goes through:
sorting by stamp, dropping exact duplicates, finding gaps and time jumps."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .errors import DataError
from .schema import param, section


@dataclass(frozen=True)
class Topics:
    """Topic per stream; null means "found by message type" (see the README's rule)."""

    scan: str | None = param(None, "sensor_msgs/LaserScan topic")
    pointcloud: str | None = param(None, "sensor_msgs/PointCloud2 topic")
    odometry: str | None = param(None, "nav_msgs/Odometry topic")
    wheels: str | None = param(None, "sensor_msgs/JointState topic with the wheel joints")
    imu: str | None = param(None, "sensor_msgs/Imu topic")
    ground_truth: str | None = param(
        None, "PoseStamped / PoseWithCovarianceStamped / Odometry topic of the reference")


@dataclass(frozen=True)
class Carmen:
    """Defaults for CARMEN logs, whose FLASER lines do not carry their beam geometry
    (nominal_rate_hz at most 10 kHz: faster, consecutive stamps would coincide)."""

    fov: float = param(math.pi, "FLASER field of view", unit="rad", min=0.0, min_exclusive=True,
                       max=2 * math.pi)
    angle_min: float = param(-math.pi / 2, "angle of the first FLASER beam", unit="rad")
    max_range: float = param(81.0, "ranges at or above this are no-return beams", unit="m",
                             min=0.0, min_exclusive=True)
    nominal_rate_hz: float = param(
        10.0, "stamp rate given to lines without timestamps", unit="Hz", min=0.0,
        min_exclusive=True, max=10_000.0)


@dataclass(frozen=True)
class IngestConfig:
    """How logs are read into streams."""

    time_source: Literal["header", "log"] = param(
        "header", "stamp of each record: the message header's, or the log's receive time")
    topics: Topics = section(Topics, "topic overrides")
    carmen: Carmen = section(Carmen, "CARMEN log defaults")
    max_interpolation_gap_s: float = param(
        0.5, "longest odometry/ground-truth gap a scan stamp may be interpolated across",
        unit="s", min=0.0, min_exclusive=True)
    gap_warning_s: float = param(1.0, "a stream gap longer than this is reported", unit="s",
                                 min=0.0, min_exclusive=True)
    strict: bool = param(False, "treat a truncated or partly unreadable log as an error")


@dataclass(frozen=True)
class StampCleanup:
    """What sorting a stream's stamps found."""

    order: np.ndarray  # indices that sort the stream and drop duplicates
    out_of_order: int
    duplicates: int
    gaps: list[tuple[int, int]]  # (stamp before, stamp after) of each gap, ns


def clean_stamps(stamps_ns: np.ndarray, keys: np.ndarray | None = None,
                 gap_ns: int = 1_000_000_000, seq: np.ndarray | None = None) -> StampCleanup:
    """Stable sort by stamp (ties in file order ``seq``); drop exact duplicates.

    ``keys`` is a per-record digest of the payload: two records are duplicates only when
    both stamp and payload agree (the first in file order is kept), so bursts of distinct
    scans at one stamp are kept.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    n = stamps.size
    if n == 0:
        return StampCleanup(np.zeros(0, np.int64), 0, 0, [])
    seq = np.arange(n, dtype=np.int64) if seq is None else np.asarray(seq, np.int64)
    file_order = None if np.all(seq[1:] > seq[:-1]) else np.argsort(seq, kind="stable")
    in_file = stamps if file_order is None else stamps[file_order]
    steps = np.diff(in_file)
    out_of_order = int(np.count_nonzero(steps < 0))
    if out_of_order == 0:
        # the common case, already in time order: no N-long sort, only equal-stamp runs
        order = np.arange(n, dtype=np.int64) if file_order is None else file_order
        order, dup_count = _drop_tied_duplicates(order, in_file, steps, keys)
    else:
        order, dup_count = _sort_dropping_duplicates(stamps, seq, keys)
    st = stamps[order]
    idx = np.nonzero(np.diff(st) > gap_ns)[0]
    gaps = [(int(st[i]), int(st[i + 1])) for i in idx]
    return StampCleanup(order.astype(np.int64), out_of_order, dup_count, gaps)


def _drop_tied_duplicates(order: np.ndarray, in_file: np.ndarray, steps: np.ndarray,
                          keys: np.ndarray | None) -> tuple[np.ndarray, int]:
    """``order`` (time order already) without the later of two records with the same stamp
    and key; only the runs of equal stamps are looked at."""
    tied = np.nonzero(steps == 0)[0]
    if keys is None or not tied.size:
        return order, 0
    k = np.asarray(keys)[order]
    cand = np.unique(np.concatenate([tied, tied + 1]))
    c = cand[np.lexsort((cand, k[cand], in_file[cand]))]
    dup = np.zeros(c.size, bool)
    dup[1:] = (in_file[c[1:]] == in_file[c[:-1]]) & (k[c[1:]] == k[c[:-1]])
    dup_count = int(dup.sum())
    if dup_count:
        keep = np.ones(order.size, bool)
        keep[c[dup]] = False
        order = order[keep]
    return order, dup_count


def _sort_dropping_duplicates(stamps: np.ndarray, seq: np.ndarray, keys: np.ndarray | None
                              ) -> tuple[np.ndarray, int]:
    """The stable stamp order (ties by ``seq``) without the later of two records with the
    same stamp and key."""
    order = np.lexsort((seq, stamps))
    if keys is None:
        return order, 0
    k = np.asarray(keys)
    by_key = np.lexsort((seq, k, stamps))
    s, kk = stamps[by_key], k[by_key]
    dup = np.zeros(stamps.size, bool)
    dup[1:] = (s[1:] == s[:-1]) & (kk[1:] == kk[:-1])
    dup_count = int(dup.sum())
    if dup_count:
        is_dup = np.zeros(stamps.size, bool)
        is_dup[by_key[dup]] = True
        order = order[~is_dup[order]]
    return order, dup_count


#: message types accepted for each stream kind
KIND_TYPES: dict[str, tuple[str, ...]] = {
    "scan": ("sensor_msgs/msg/LaserScan",),
    "pointcloud": ("sensor_msgs/msg/PointCloud2",),
    "odometry": ("nav_msgs/msg/Odometry",),
    "wheels": ("sensor_msgs/msg/JointState",),
    "imu": ("sensor_msgs/msg/Imu",),
    "ground_truth": ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
                     "nav_msgs/msg/Odometry"),
    "tf": ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"),
}
#: words in a topic name that break ties between topics of the right type
HINTS: dict[str, tuple[str, ...]] = {
    "scan": ("scan", "laser"), "pointcloud": ("points", "cloud", "velodyne", "lidar", "ouster"),
    "odometry": ("odom",), "wheels": ("joint", "wheel"), "imu": ("imu",),
    "ground_truth": ("ground_truth", "groundtruth", "truth", "gt", "mocap", "vicon"),
}


def _has_hint(topic: str, kind: str) -> bool:
    name = topic.lower()
    tokens = set(re.split(r"[^a-z0-9]+", name))
    return any((h in tokens) if len(h) <= 3 else (h in name) for h in HINTS.get(kind, ()))


def topic_kind(topic: str, msgtype: str) -> str | None:
    """The stream kind of a topic by type; Odometry named like ground truth is ground truth."""
    if msgtype == "nav_msgs/msg/Odometry":
        return "ground_truth" if _has_hint(topic, "ground_truth") else "odometry"
    for kind, types in KIND_TYPES.items():
        if kind != "ground_truth" and msgtype in types:
            return kind
    if msgtype in KIND_TYPES["ground_truth"]:
        return "ground_truth"
    return None


def select_topics(topics: dict[str, tuple[str, int | None]], overrides: Topics
                  ) -> tuple[dict[str, str], dict[str, str]]:
    """Choose one topic per stream kind; return (kind -> topic, topic -> kind).

    Rule: ``ingest.topics.<kind>`` if set (it must exist with an accepted type); else among
    the topics whose type gives that kind, prefer those whose name carries the kind's hint
    (``scan``, ``odom``, ``imu``, ``ground_truth``/``gt``, ...), then the most messages, then
    the name. tf topics are all read (one merged tf stream).
    """
    kinds = {t: topic_kind(t, mt) for t, (mt, _) in topics.items()}
    selected: dict[str, str] = {}
    for kind in ("scan", "pointcloud", "odometry", "wheels", "imu", "ground_truth"):
        want = getattr(overrides, kind)
        if want is not None:
            if want not in topics or topics[want][0] not in KIND_TYPES[kind]:
                right = [t for t, (mt, _) in topics.items() if mt in KIND_TYPES[kind]]
                what = "does not exist" if want not in topics else \
                    f"has type {topics[want][0]}"
                raise DataError(f"ingest.topics.{kind}: topic {want!r} {what}; topics of type "
                                f"{' or '.join(KIND_TYPES[kind])}: {', '.join(right) or 'none'}")
            kinds[want] = kind
            selected[kind] = want
    for kind in ("scan", "pointcloud", "odometry", "wheels", "imu", "ground_truth"):
        if kind in selected:
            continue
        cands = [t for t, k in kinds.items() if k == kind and t not in selected.values()]
        if cands:
            selected[kind] = min(cands, key=lambda t: (not _has_hint(t, kind),
                                                       -(topics[t][1] or 0), t))
    return selected, {t: k for t, k in kinds.items() if k is not None}
