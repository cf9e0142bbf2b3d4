"""Batch decoding of fixed-layout ROS messages through a structured numpy dtype.

rosbags' generic deserialiser costs microseconds per message; for the hot stream types
(LaserScan, Odometry, JointState, Imu, PoseStamped, PoseWithCovarianceStamped, TFMessage)
the messages of one topic share one byte layout once their strings and sequences have the
same lengths. :func:`layout_of` walks the message definition over one sample payload (CDR
alignment for ROS 2, packed for ROS 1) and returns a dtype whose fields sit at the right
offsets; a batch of payloads of that length is then one ``np.frombuffer``. Every length
prefix and string of the batch is checked against the sample; rows that differ go back to
rosbags. A test checks the result against rosbags field by field.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

_BASE = {"bool": ("u1", 1), "byte": ("u1", 1), "char": ("u1", 1), "int8": ("i1", 1),
         "uint8": ("u1", 1), "int16": ("i2", 2), "uint16": ("u2", 2), "int32": ("i4", 4),
         "uint32": ("u4", 4), "int64": ("i8", 8), "uint64": ("u8", 8), "float32": ("f4", 4),
         "float64": ("f8", 8)}


class LayoutError(ValueError):
    """The sample cannot be laid out (unsupported field kind or inconsistent bytes)."""


@dataclass(frozen=True)
class Layout:
    """A structured dtype over whole payloads, and the checks every row must pass."""

    dtype: np.dtype
    checks: tuple[str, ...]       # fields (lengths, strings) that must equal the sample's
    sample: np.ndarray            # the sample payload viewed through dtype (1 row)
    strings: dict[str, str]       # string field -> its value in the sample


class _Walker:
    def __init__(self, ts: Any, payload: bytes, cdr: bool):
        self.ts = ts
        self.buf = payload
        self.cdr = cdr
        self.base = 4 if cdr else 0
        self.pos = self.base
        self.names: list[str] = []
        self.formats: list[Any] = []
        self.offsets: list[int] = []
        self.checks: list[str] = []
        self.strings: dict[str, str] = {}

    def align(self, size: int) -> None:
        if self.cdr and size > 1:
            rel = self.pos - self.base
            self.pos += (-rel) % size

    def add(self, name: str, fmt: Any, size: int) -> None:
        self.names.append(name)
        self.formats.append(fmt)
        self.offsets.append(self.pos)
        self.pos += size
        if self.pos > len(self.buf):
            raise LayoutError("payload shorter than its definition")

    def u32(self, name: str) -> int:
        self.align(4)
        if self.pos + 4 > len(self.buf):
            raise LayoutError("payload shorter than its definition")
        (n,) = struct.unpack_from("<I", self.buf, self.pos)
        self.add(name, "<u4", 4)
        self.checks.append(name)
        return n

    def string(self, name: str) -> None:
        n = self.u32(f"#len:{name}")
        if n > len(self.buf) - self.pos:
            raise LayoutError("string longer than the rest of the payload")
        raw = bytes(self.buf[self.pos:self.pos + n])
        if n:
            self.add(name, f"S{n}", n)
            self.checks.append(name)
        self.strings[name] = raw.rstrip(b"\x00").decode("utf-8", "replace")

    def field(self, name: str, node: tuple) -> None:
        kind, detail = node
        kind = int(kind)
        if kind == 1:  # BASE
            typ = detail[0]
            if typ == "string":
                self.string(name)
                return
            if typ not in _BASE:
                raise LayoutError(f"unsupported base type {typ}")
            dt, size = _BASE[typ]
            self.align(size)
            self.add(name, "<" + dt, size)
        elif kind == 2:  # NAME: a nested message
            self.message(name, detail)
        elif kind in (3, 4):  # ARRAY, SEQUENCE
            (sub_kind, sub_detail), length = detail
            if int(kind) == 4:
                length = self.u32(f"#len:{name}")
                # every element takes a byte at least: a lying length fails here, not after
                # walking a million elements
                if length > len(self.buf) - self.pos:
                    raise LayoutError("sequence longer than the rest of the payload")
            if int(sub_kind) == 1 and sub_detail[0] in _BASE:
                dt, size = _BASE[sub_detail[0]]
                if length:
                    self.align(size)
                    self.add(name, ("<" + dt, (length,)), size * length)
                else:
                    self.names.append(name)  # empty: a zero-length field, no bytes
                    self.formats.append(("<" + dt, (0,)))
                    self.offsets.append(self.pos)
            else:
                for i in range(length):
                    self.field(f"{name}[{i}]", (sub_kind, sub_detail))
        else:
            raise LayoutError(f"unsupported node {kind}")

    def message(self, prefix: str, msgtype: str) -> None:
        _, fields = self.ts.fielddefs[msgtype]
        for fname, node in fields:
            self.field(f"{prefix}.{fname}" if prefix else fname, node)


def layout_of(ts: Any, msgtype: str, payload: bytes, cdr: bool) -> Layout:
    """The layout of ``payload`` (one serialised ``msgtype``) as a structured dtype."""
    if cdr and bytes(payload[:2]) != b"\x00\x01":
        raise LayoutError("only little-endian CDR is laid out")
    w = _Walker(ts, payload, cdr)
    w.message("", msgtype)
    # CDR pads the end to 4 (rosbags) or not at all: the remainder must be padding
    if len(payload) - w.pos > 8:
        raise LayoutError("payload longer than its definition")
    dt = np.dtype({"names": w.names, "formats": w.formats, "offsets": w.offsets,
                   "itemsize": len(payload)})
    sample = np.frombuffer(bytes(payload), dtype=dt, count=1)
    return Layout(dt, tuple(w.checks), sample, w.strings)


def view_batch(layout: Layout, payloads: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """(rows, ok): the payloads (all of the layout's length) viewed through its dtype, and
    which rows have exactly the sample's lengths and strings."""
    rows = np.frombuffer(b"".join(payloads), dtype=layout.dtype)
    ok = np.ones(rows.size, bool)
    for name in layout.checks:
        ok &= rows[name] == layout.sample[name][0]
    return rows, ok


# --------------------------------------------------------------------------------------------
# viewed rows → stream columns (the vectorised twin of rosmsg.convert)

def _stamps(rows: np.ndarray, prefix: str) -> np.ndarray:
    return (rows[f"{prefix}.stamp.sec"].astype(np.int64) * 1_000_000_000
            + rows[f"{prefix}.stamp.nanosec"].astype(np.int64))


def _xyz(rows: np.ndarray, p: str) -> np.ndarray:
    return np.stack([rows[f"{p}.x"], rows[f"{p}.y"], rows[f"{p}.z"]], axis=1).astype(np.float64)


def _xyzw(rows: np.ndarray, p: str) -> np.ndarray:
    return np.stack([rows[f"{p}.x"], rows[f"{p}.y"], rows[f"{p}.z"], rows[f"{p}.w"]],
                    axis=1).astype(np.float64)


def _cov(rows: np.ndarray, name: str, n: int) -> np.ndarray:
    return np.asarray(rows[name], np.float64).reshape(-1, n, n)


@dataclass
class Columns:
    """One batch of a stream: stamps, fixed columns, ragged columns (B, n), frames."""

    stamps: np.ndarray
    fixed: dict[str, np.ndarray]
    ragged: dict[str, np.ndarray]
    frame_id: str | None
    child_frame_id: str = ""
    tf_pairs: tuple[tuple[str, str], ...] = ()  # tf: (parent, child) of each transform slot


class NotHot(Exception):
    """No vectorised decoder for this type/kind (use the generic path)."""


_Stamps = Callable[[str], NDArray[np.int64]]  # stamps of a header prefix, per row


def columns_of(msgtype: str, kind: str, lay: Layout, rows: np.ndarray, log_ns: np.ndarray,
               use_log_time: bool, joints: tuple[str, str] = ("", "")) -> Columns:
    """Stream columns from viewed rows, exactly as rosmsg.convert + record_row produce them."""
    def stamps(prefix: str) -> NDArray[np.int64]:
        return np.asarray(log_ns, np.int64) if use_log_time else _stamps(rows, prefix)

    decode = _DECODERS.get((msgtype, kind))
    if decode is None:
        raise NotHot(f"{msgtype} as {kind}")
    return decode(lay, rows, stamps, joints)


def _laser_scan(lay: Layout, rows: np.ndarray, stamps: _Stamps, joints: tuple[str, str]
                ) -> Columns:
    ranges = np.asarray(rows["ranges"], np.float32)
    inten = np.asarray(rows["intensities"], np.float32)
    if inten.shape != ranges.shape:
        inten = np.full(ranges.shape, np.nan, np.float32)
    f = {k: rows[k].astype(np.float64) for k in ("angle_min", "angle_increment",
                                                  "range_min", "range_max")}
    return Columns(stamps("header"), f, {"ranges": ranges, "intensities": inten},
                   lay.strings.get("header.frame_id", ""))


def _odometry(lay: Layout, rows: np.ndarray, stamps: _Stamps, joints: tuple[str, str]
              ) -> Columns:
    f = {"position": _xyz(rows, "pose.pose.position"),
         "orientation": _xyzw(rows, "pose.pose.orientation"),
         "linear": _xyz(rows, "twist.twist.linear"),
         "angular": _xyz(rows, "twist.twist.angular"),
         "pose_covariance": _cov(rows, "pose.covariance", 6),
         "twist_covariance": _cov(rows, "twist.covariance", 6)}
    return Columns(stamps("header"), f, {}, lay.strings.get("header.frame_id", ""),
                   lay.strings.get("child_frame_id", ""))


def _odometry_truth(lay: Layout, rows: np.ndarray, stamps: _Stamps, joints: tuple[str, str]
                    ) -> Columns:
    f = {"position": _xyz(rows, "pose.pose.position"),
         "orientation": _xyzw(rows, "pose.pose.orientation"),
         "covariance": _cov(rows, "pose.covariance", 6)}
    return Columns(stamps("header"), f, {}, lay.strings.get("header.frame_id", ""),
                   lay.strings.get("child_frame_id", ""))


def _imu(lay: Layout, rows: np.ndarray, stamps: _Stamps, joints: tuple[str, str]) -> Columns:
    f = {"orientation": _xyzw(rows, "orientation"),
         "angular_velocity": _xyz(rows, "angular_velocity"),
         "linear_acceleration": _xyz(rows, "linear_acceleration"),
         "orientation_covariance": _cov(rows, "orientation_covariance", 3),
         "angular_velocity_covariance": _cov(rows, "angular_velocity_covariance", 3),
         "linear_acceleration_covariance": _cov(rows, "linear_acceleration_covariance", 3)}
    return Columns(stamps("header"), f, {}, lay.strings.get("header.frame_id", ""))


def _wheels(lay: Layout, rows: np.ndarray, stamps: _Stamps, joints: tuple[str, str]
            ) -> Columns:
    n = int(lay.sample["#len:name"][0])
    names = [lay.strings.get(f"name[{i}]", "") for i in range(n)]
    if joints[0] not in names or joints[1] not in names:
        raise NotHot(f"joints {joints[0]!r}/{joints[1]!r} not in {names}")
    il, ir = names.index(joints[0]), names.index(joints[1])
    pos = np.asarray(rows["position"], np.float64)
    vel = np.asarray(rows["velocity"], np.float64)
    if pos.shape[1] != n:
        raise NotHot("positions do not match names")
    v = vel[:, [il, ir]] if vel.shape[1] == n else np.full((rows.size, 2), np.nan)
    return Columns(stamps("header"), {"position": pos[:, [il, ir]], "velocity": v}, {},
                   lay.strings.get("header.frame_id", ""))


def _pose_stamped(lay: Layout, rows: np.ndarray, stamps: _Stamps, joints: tuple[str, str]
                  ) -> Columns:
    f = {"position": _xyz(rows, "pose.position"),
         "orientation": _xyzw(rows, "pose.orientation"),
         "covariance": np.full((rows.size, 6, 6), np.nan)}
    return Columns(stamps("header"), f, {}, lay.strings.get("header.frame_id", ""))


def _pose_with_covariance(lay: Layout, rows: np.ndarray, stamps: _Stamps,
                          joints: tuple[str, str]) -> Columns:
    f = {"position": _xyz(rows, "pose.pose.position"),
         "orientation": _xyzw(rows, "pose.pose.orientation"),
         "covariance": _cov(rows, "pose.covariance", 6)}
    return Columns(stamps("header"), f, {}, lay.strings.get("header.frame_id", ""))


def _tf(lay: Layout, rows: np.ndarray, stamps: _Stamps, joints: tuple[str, str]) -> Columns:
    """The k transforms of every message as k rows each (slot order), with their frames."""
    s = lay.strings
    k = int(lay.sample["#len:transforms"][0])
    if k == 0:
        return Columns(np.zeros(0, np.int64), {}, {}, None)
    st = np.stack([stamps(f"transforms[{i}].header") for i in range(k)], axis=1)
    tr = np.stack([_xyz(rows, f"transforms[{i}].transform.translation") for i in range(k)],
                  axis=1)
    rot = np.stack([_xyzw(rows, f"transforms[{i}].transform.rotation") for i in range(k)],
                   axis=1)
    pairs = tuple((s.get(f"transforms[{i}].header.frame_id", "").lstrip("/"),
                   s.get(f"transforms[{i}].child_frame_id", "").lstrip("/")) for i in range(k))
    return Columns(st.reshape(-1), {"translation": tr.reshape(-1, 3),
                                    "rotation": rot.reshape(-1, 4)}, {}, None, "", pairs)


#: the vectorised decoder of each (message type, stream kind) that has one
_DECODERS: dict[tuple[str, str], Callable[[Layout, np.ndarray, _Stamps, tuple[str, str]],
                                          Columns]] = {
    ("sensor_msgs/msg/LaserScan", "scan"): _laser_scan,
    ("nav_msgs/msg/Odometry", "odometry"): _odometry,
    ("nav_msgs/msg/Odometry", "ground_truth"): _odometry_truth,
    ("sensor_msgs/msg/Imu", "imu"): _imu,
    ("sensor_msgs/msg/JointState", "wheels"): _wheels,
    ("geometry_msgs/msg/PoseStamped", "ground_truth"): _pose_stamped,
    ("geometry_msgs/msg/PoseWithCovarianceStamped", "ground_truth"): _pose_with_covariance,
    ("tf2_msgs/msg/TFMessage", "tf"): _tf,
    ("tf/msg/tfMessage", "tf"): _tf,
}
