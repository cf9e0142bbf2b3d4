"""Columnar streams (the typed numpy arrays every stage reads) and their time association.

A stream is one topic's records as parallel arrays sharing ``stamps`` (int64 ns, sorted,
exact duplicates dropped). Variable-length data (scan ranges, cloud points) is one
concatenated array plus ``offsets`` (N + 1): record i is ``data[offsets[i]:offsets[i + 1]]``.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from .errors import DataError
from .records import GroundTruth, Imu, Odometry, Scan, WheelEncoders

F64 = NDArray[np.float64]

#: fixed-size columns per stream kind: name -> (dtype, shape of one row)
COLUMNS: dict[str, dict[str, tuple[str, tuple[int, ...]]]] = {
    "scan": {"angle_min": ("f8", ()), "angle_increment": ("f8", ()), "range_min": ("f8", ()),
             "range_max": ("f8", ())},
    "pointcloud": {},
    "odometry": {"position": ("f8", (3,)), "orientation": ("f8", (4,)),
                 "linear": ("f8", (3,)), "angular": ("f8", (3,)),
                 "pose_covariance": ("f8", (6, 6)), "twist_covariance": ("f8", (6, 6))},
    "wheels": {"position": ("f8", (2,)), "velocity": ("f8", (2,))},
    "imu": {"orientation": ("f8", (4,)), "angular_velocity": ("f8", (3,)),
            "linear_acceleration": ("f8", (3,)), "orientation_covariance": ("f8", (3, 3)),
            "angular_velocity_covariance": ("f8", (3, 3)),
            "linear_acceleration_covariance": ("f8", (3, 3))},
    "ground_truth": {"position": ("f8", (3,)), "orientation": ("f8", (4,)),
                     "covariance": ("f8", (6, 6))},
    "tf": {"translation": ("f8", (3,)), "rotation": ("f8", (4,)), "static": ("?", ()),
           "parent": ("i4", ()), "child": ("i4", ())},
}
#: variable-length columns per kind (concatenated + offsets)
RAGGED: dict[str, tuple[str, ...]] = {"scan": ("ranges", "intensities"),
                                      "pointcloud": ("points",)}

_NAN66 = np.full((6, 6), np.nan)


def record_row(kind: str, rec: Any, frames: dict[str, int] | None = None) -> dict[str, Any]:
    """One record as its fixed columns, its ragged columns, and a payload digest (tf rows
    take their frames' indices from ``frames``, adding the new ones)."""
    if kind == "scan":
        inten = rec.intensities if rec.intensities is not None else np.full(
            rec.ranges.shape, np.nan, np.float32)
        return {"angle_min": rec.angle_min, "angle_increment": rec.angle_increment,
                "range_min": rec.range_min, "range_max": rec.range_max,
                "ranges": np.asarray(rec.ranges, np.float32),
                "intensities": np.asarray(inten, np.float32),
                "_digest": zlib.crc32(np.asarray(rec.ranges, np.float32).tobytes())}
    if kind == "pointcloud":
        return {"points": rec.points, "_digest": zlib.crc32(rec.points.tobytes()[:4096])}
    if kind == "tf":
        if frames is None:  # pragma: no cover - a caller's bug, not an input's
            raise ValueError("tf rows need the frame index")
        row = {"translation": rec.translation, "rotation": rec.rotation, "static": rec.static,
               "parent": frames.setdefault(rec.parent, len(frames)),
               "child": frames.setdefault(rec.child, len(frames))}
    elif kind in _FIXED_ROWS and (kind != "odometry" or isinstance(rec, Odometry)):
        row = _FIXED_ROWS[kind](rec)
    else:  # pragma: no cover - callers pass known kinds
        raise ValueError(kind)
    row["_digest"] = zlib.crc32(b"".join(np.asarray(v, np.float64).tobytes()
                                         for v in row.values()))
    return row


def _odometry_row(rec: Odometry) -> dict[str, Any]:
    return {"position": rec.position, "orientation": rec.orientation, "linear": rec.linear,
            "angular": rec.angular, "pose_covariance": rec.pose_covariance,
            "twist_covariance": rec.twist_covariance}


def _ground_truth_row(rec: GroundTruth | Odometry) -> dict[str, Any]:
    if isinstance(rec, Odometry):  # an Odometry topic read as the ground truth
        cov = rec.pose_covariance
    else:
        cov = rec.covariance if rec.covariance is not None else _NAN66
    return {"position": rec.position, "orientation": rec.orientation, "covariance": cov}


def _wheels_row(rec: WheelEncoders) -> dict[str, Any]:
    return {"position": np.array([rec.left_position, rec.right_position]),
            "velocity": np.array([rec.left_velocity, rec.right_velocity])}


def _imu_row(rec: Imu) -> dict[str, Any]:
    return {"orientation": rec.orientation, "angular_velocity": rec.angular_velocity,
            "linear_acceleration": rec.linear_acceleration,
            "orientation_covariance": rec.orientation_covariance,
            "angular_velocity_covariance": rec.angular_velocity_covariance,
            "linear_acceleration_covariance": rec.linear_acceleration_covariance}


#: the fixed columns of a record of each kind (digested as float64)
_FIXED_ROWS: dict[str, Callable[[Any], dict[str, Any]]] = {
    "odometry": _odometry_row, "ground_truth": _ground_truth_row, "wheels": _wheels_row,
    "imu": _imu_row,
}


@dataclass(frozen=True)
class Stream:
    """One topic as columns; ``stamps`` sorted int64 ns, ``log_stamps`` when known."""

    kind: str
    topic: str
    msgtype: str
    frame_id: str
    child_frame_id: str
    stamps: NDArray[np.int64]
    columns: Mapping[str, np.ndarray]
    log_stamps: NDArray[np.int64] | None = None

    def __len__(self) -> int:
        return int(self.stamps.size)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def ragged(self, name: str, i: int) -> np.ndarray:
        """Record i's slice of a variable-length column."""
        off = self.columns["offsets"]
        return self.columns[name][off[i]:off[i + 1]]

    def scan(self, i: int) -> Scan:
        """Scan record i of a scan stream."""
        c = self.columns
        inten = self.ragged("intensities", i)
        return Scan(int(self.stamps[i]), self.frame_id, float(c["angle_min"][i]),
                    float(c["angle_increment"][i]), float(c["range_min"][i]),
                    float(c["range_max"][i]), np.asarray(self.ragged("ranges", i)),
                    None if np.isnan(inten).all() else np.asarray(inten))


@dataclass(frozen=True)
class Dataset:
    """The streams of one log: every stream by topic, and the topic chosen for each kind."""

    source: str
    streams: Mapping[str, Stream]
    selected: Mapping[str, str]   # kind -> topic
    frames: tuple[str, ...] = ()
    info: Mapping[str, Any] = field(default_factory=dict)

    def get(self, kind: str) -> Stream | None:
        """The selected stream of a kind, or None."""
        topic = self.selected.get(kind)
        return self.streams[topic] if topic is not None else None

    def require(self, kind: str, what: str = "") -> Stream:
        """The selected stream of a kind, or a DataError listing what the log has."""
        s = self.get(kind)
        if s is None:
            topics = self.info.get("topics") or {t: {"msgtype": st.msgtype}
                                                 for t, st in self.streams.items()}
            have = ", ".join(f"{t} ({v['msgtype']})" for t, v in topics.items()) or "none"
            raise DataError(f"{self.source} has no {kind} stream{what}; its topics: {have}; "
                            f"set ingest.topics.{kind} to choose one")
        return s


# ---------------------------------------------------------------------------------------------
# time association

@dataclass(frozen=True)
class Association:
    """Poses interpolated at query stamps; ``valid`` False outside the range or across gaps."""

    position: F64        # (Q, 3)
    orientation: F64     # (Q, 4) x, y, z, w
    valid: NDArray[np.bool_]
    outside: int         # queries before the first or after the last pose
    across_gap: int      # queries whose neighbours are further apart than the maximum gap


def interpolate_poses(stamps: NDArray[np.int64], position: F64, orientation: F64,
                      query: NDArray[np.int64], max_gap_ns: int) -> Association:
    """SE(3) interpolation (linear in position, slerp in rotation) at ``query`` stamps.

    Queries outside the pose stamps' range or between two poses more than ``max_gap_ns``
    apart are flagged invalid (their values are the nearest pose), never extrapolated.
    """
    stamps = np.asarray(stamps, np.int64)
    q = np.asarray(query, np.int64)
    n = stamps.size
    if n == 0:
        raise DataError("no poses to interpolate from")
    hi = np.searchsorted(stamps, q, side="left")
    exact = (hi < n) & (stamps[np.minimum(hi, n - 1)] == q)
    outside = (q < stamps[0]) | (q > stamps[-1])
    hi_c = np.clip(hi, 1, max(n - 1, 1))
    lo_c = hi_c - 1
    if n == 1:
        lo_c = hi_c = np.zeros_like(q)
    gap = (stamps[hi_c] - stamps[lo_c]) > max_gap_ns
    across = gap & ~outside & ~exact
    span = np.maximum(stamps[hi_c] - stamps[lo_c], 1)
    w = np.clip((q - stamps[lo_c]) / span, 0.0, 1.0)
    pos = position[lo_c] + w[:, None] * (position[hi_c] - position[lo_c])
    ra = Rotation.from_quat(orientation[lo_c])
    rb = Rotation.from_quat(orientation[hi_c])
    rel = (ra.inv() * rb).as_rotvec()
    rot = ra * Rotation.from_rotvec(rel * w[:, None])
    valid = ~outside & ~across
    return Association(pos, rot.as_quat(), valid, int(outside.sum()), int(across.sum()))


# ---------------------------------------------------------------------------------------------
# tf

class TfBuffer:
    """Static and dynamic transforms; lookups compose along the frame tree."""

    def __init__(self, stream: Stream | None, frames: tuple[str, ...]):
        self.frames = frames
        self.stream = stream
        self.static: dict[tuple[str, str], tuple[F64, F64]] = {}
        self._dynamic: dict[tuple[str, str], tuple[int, int]] = {}
        if stream is None or len(stream) == 0:
            return
        par = np.asarray(stream["parent"], np.int64)
        chi = np.asarray(stream["child"], np.int64)
        st = np.asarray(stream["static"], np.int64)
        code = (par * len(frames) + chi) * 2 + st
        uniq, last = np.unique(code[::-1], return_index=True)
        last = code.size - 1 - last
        for u, i in zip(uniq, last):
            p, c, s = int(u // 2 // len(frames)), int(u // 2 % len(frames)), int(u % 2)
            key = (frames[p], frames[c])
            if s:
                self.static[key] = (np.array(stream["translation"][i], float),
                                    np.array(stream["rotation"][i], float))
            else:
                self._dynamic[key] = (p, c)

    def dynamic(self, parent: str, child: str) -> tuple[np.ndarray, F64, F64]:
        """(stamps, translations, rotations) of one dynamic edge (sliced on demand)."""
        p, c = self._dynamic[(parent, child)]
        s = self.stream
        if s is None:  # pragma: no cover - only edges of a stream are dynamic
            raise KeyError((parent, child))
        m = (s["parent"] == p) & (s["child"] == c) & ~np.asarray(s["static"], bool)
        return s.stamps[m], np.asarray(s["translation"][m]), np.asarray(s["rotation"][m])

    def edges(self) -> list[tuple[str, str]]:
        """All (parent, child) pairs known."""
        return list(self.static) + list(self._dynamic)

    def _path(self, target: str, source: str) -> list[tuple[str, str, bool]] | None:
        """Edges from target down to source as (parent, child, forward)."""
        adj: dict[str, list[tuple[str, str, bool]]] = {}
        for p, c in self.edges():
            adj.setdefault(p, []).append((p, c, True))
            adj.setdefault(c, []).append((c, p, False))
        prev: dict[str, tuple[str, tuple[str, str, bool]] | None] = {target: None}
        queue = [target]
        while queue:
            f = queue.pop(0)
            if f == source:
                break
            for a, b, fwd in adj.get(f, []):
                if b not in prev:
                    prev[b] = (f, (a, b, fwd))
                    queue.append(b)
        if source not in prev:
            return None
        path = []
        node = source
        while prev[node] is not None:
            f, e = prev[node]  # type: ignore[misc]
            path.append(e)
            node = f
        return path[::-1]

    def can_transform(self, target: str, source: str) -> bool:
        """Whether the two frames are connected."""
        return target == source or self._path(target, source) is not None

    def lookup_static(self, target: str, source: str) -> tuple[F64, F64] | None:
        """Pose of ``source`` in ``target`` through static edges only (or None)."""
        if target == source:
            return np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
        path = self._path(target, source)
        if path is None:
            return None
        t, r = np.zeros(3), Rotation.identity()
        for a, b, fwd in path:
            key = (a, b) if fwd else (b, a)
            if key not in self.static:
                return None
            tt, rr = self.static[key]
            R = Rotation.from_quat(rr)
            if not fwd:
                R = R.inv()
                tt = -R.apply(tt)
            t = t + r.apply(tt)
            r = r * R
        return t, r.as_quat()

    def lookup(self, target: str, source: str, stamps_ns: np.ndarray,
               max_gap_ns: int = 500_000_000) -> tuple[F64, F64, NDArray[np.bool_]]:
        """Pose of ``source`` in ``target`` at each stamp, interpolating dynamic edges.

        Returns (translations (Q, 3), quaternions (Q, 4), valid (Q,)); a stamp outside a
        dynamic edge's range or across a gap is invalid, never extrapolated.
        """
        q = np.asarray(stamps_ns, np.int64)
        t = np.zeros((q.size, 3))
        r = Rotation.identity(q.size) if q.size else Rotation.identity(0)
        valid = np.ones(q.size, bool)
        if target == source:
            return t, r.as_quat(), valid
        path = self._path(target, source)
        if path is None:
            raise DataError(f"tf has no path from {target!r} to {source!r}; frames known: "
                            f"{', '.join(sorted({f for e in self.edges() for f in e}))}")
        for a, b, fwd in path:
            key = (a, b) if fwd else (b, a)
            if key in self.static:
                tt = np.tile(self.static[key][0], (q.size, 1))
                R = Rotation.from_quat(np.tile(self.static[key][1], (q.size, 1)))
            else:
                st, tr, rot = self.dynamic(*key)
                assoc = interpolate_poses(st, tr, rot, q, max_gap_ns)
                valid &= assoc.valid
                tt, R = assoc.position, Rotation.from_quat(assoc.orientation)
            if not fwd:
                R = R.inv()
                tt = -R.apply(tt)
            t = t + r.apply(tt)
            r = r * R
        return t, r.as_quat(), valid


@dataclass(frozen=True)
class MountChoice:
    """A sensor's pose in base_link and where it came from."""

    translation: F64
    rotation: F64
    source: str  # "tf_static" | "robot profile"


def sensor_mount(tf: TfBuffer, base: str, frame: str, profile_xyz: tuple[float, float, float],
                 profile_quat: F64) -> MountChoice:
    """/tf_static in the log wins, then the robot profile (the format's default, e.g. a CARMEN
    laser offset, arrives as /tf_static)."""
    found = tf.lookup_static(base, frame) if frame else None
    if found is not None:
        return MountChoice(found[0], found[1], "tf_static")
    return MountChoice(np.array(profile_xyz, float), np.asarray(profile_quat, float),
                       "robot profile")
