"""CARMEN logs (.clf/.log, plain, .bz2 or .gz): FLASER, ODOM, ROBOTLASER1 and PARAM lines.

Stamps are the ipc timestamp (the field before the host name: the one published relation
files refer to). FLASER lines carry no beam geometry: the configured default applies
(180° from −90°; increment fov/(n−1) for an odd beam count, fov/n for an even one, so that
361 beams are 0.5° and 180 beams 1°). Truncated FLASER lines without timestamps get stamps at
a nominal rate, with a warning. Odometry comes from ODOM lines when the log has them, else
from the odometry fields of the laser lines.
"""

from __future__ import annotations

import bz2
import gzip
import math
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import IO, TypeVar

import numpy as np

from loctool.pipeline.errors import FormatError
from loctool.pipeline.geometry import yaw_to_quat
from loctool.pipeline.records import Odometry, Scan, Transform

from .base import Finding, Item, ReaderBase, ReadOptions, TopicInfo, read_head

_R = TypeVar("_R", Scan, Odometry)

SCAN_TOPIC = "/scan"
ODOM_TOPIC = "/odom"
#: the message kinds of CARMEN lines (what the first word of a line may be)
_WORDS = ("#", "FLASER", "ODOM", "PARAM", "ROBOTLASER1", "RLASER", "SYNC", "TRUEPOS",
          "RAWLASER1", "NEWLASER")


def sniff(path: Path) -> bool:
    """A CARMEN log: bzip2 or gzip data, or text whose first word is a CARMEN message kind."""
    head = read_head(path)
    return head.startswith((b"BZh", b"\x1f\x8b")) or _looks_carmen(head)


def _looks_carmen(head: bytes) -> bool:
    try:
        text = head.decode("ascii")
    except UnicodeDecodeError:
        return False
    word = text.lstrip().split(" ", 1)[0].split("\n", 1)[0]
    return word in _WORDS or text.startswith("#")


def _open_text(path: Path) -> IO[str]:
    with open(path, "rb") as fh:
        head = fh.read(3)
    if head.startswith(b"BZh"):
        return bz2.open(path, "rt", encoding="ascii", errors="replace")
    if head.startswith(b"\x1f\x8b"):
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return open(path, encoding="ascii", errors="replace")


_INT64_MAX = 2**63 - 1


def _ns(text: str) -> int:
    """Decimal seconds as int64 ns, exactly (no float rounding)."""
    neg = text.startswith("-")
    sec, _, frac = (text[1:] if neg else text).partition(".")
    if not (sec + frac).isascii() or not (sec + frac).isdigit():
        raise ValueError(f"timestamp {text[:30]!r} is not decimal seconds")
    ns = int(sec or 0) * 1_000_000_000 + int((frac + "000000000")[:9] or 0)
    if ns > _INT64_MAX:
        raise ValueError(f"timestamp {text[:30]!r} is beyond the int64 nanosecond range")
    return -ns if neg else ns


def _finite(values: list[float], what: str) -> list[float]:
    """``values``, or ValueError when one is NaN or infinite (a damaged line)."""
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"non-finite {what}")
    return values


def _ranges(tokens: list[str]) -> np.ndarray:
    """Beam ranges as float32; one too large for float32 (a damaged digit) becomes +inf,
    which is what a range beyond max_range means anyway."""
    with np.errstate(over="ignore"):
        return np.array(tokens, dtype=np.float64).astype(np.float32)


def _read_lines(path: Path) -> tuple[list[str], str | None]:
    """The log's lines, and why reading stopped early (a damaged .gz/.bz2 stream) or None;
    the lines before the damage are kept."""
    lines: list[str] = []
    try:
        with _open_text(path) as fh:
            for line in fh:
                lines += line.splitlines()
    except (OSError, EOFError, ValueError, zlib.error) as err:
        why = " ".join(str(err).split()) or type(err).__name__
        if not lines:
            raise FormatError(f"cannot read CARMEN log {path}: {why}") from err
        return lines, why
    return lines, None


class CarmenReader(ReaderBase):
    """A CARMEN log parsed once into records (the logs are small; lines are ~40k)."""

    kind = "carmen"

    def __init__(self, path: Path, opts: ReadOptions):
        super().__init__(path, opts)
        self.params: dict[str, str] = {}
        self._scans: list[Scan] = []
        self._odom_lines: list[Odometry] = []
        self._laser_odom: list[Odometry] = []
        self._mount: Transform | None = None
        self._file_order: list[tuple[int, int]] = []  # (0 scan | 1 ODOM line, index)
        self._parse()

    # ---------------------------------------------------------------------------- parsing

    def _parse(self) -> None:
        """Every line into records; malformed lines counted, the rest checked after."""
        untimed = bad = 0
        first_bad = None
        lines, cut = _read_lines(self.path)
        for lineno, line in enumerate(lines, 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            try:
                untimed += self._line(tok)
            except (ValueError, IndexError) as err:
                bad += 1
                self.undecodable[tok[0]] = self.undecodable.get(tok[0], 0) + 1
                if first_bad is None:
                    first_bad = f"line {lineno} ({tok[0][:20]!r}): {err}"
        if bad:
            self.findings.append(Finding("warning", None, f"{bad} malformed line(s) skipped, "
                                         f"first at {first_bad}"))
        self._check_offset()
        self._check_end(len(lines), cut)
        if untimed:
            rate = self.opts.ingest.carmen.nominal_rate_hz
            self.findings.append(Finding(
                "warning", None, f"{untimed} line(s) without timestamps: stamped at the "
                f"nominal {rate:g} Hz (ingest.carmen.nominal_rate_hz)"))
            self._stamp_untimed(rate)
        if not self._scans and not self._odom_lines:
            raise FormatError(f"{self.path} holds no FLASER, ROBOTLASER1 or ODOM lines")

    def _line(self, tok: list[str]) -> int:
        """One line into its record; 1 when it carries no timestamp, else 0."""
        kind = tok[0]
        handler = _HANDLERS.get(kind)
        if handler is not None:
            return handler(self, tok)
        if kind.isascii() and kind.replace("_", "").isalnum() and len(kind) <= 40:
            self.skipped[kind] = self.skipped.get(kind, 0) + 1
            return 0
        raise ValueError("not a CARMEN line")  # binary garbage, not a message kind

    def _flaser(self, tok: list[str]) -> int:
        """FLASER n ranges... x y theta odom_x odom_y odom_theta [ipc_timestamp host ts]."""
        c = self.opts.ingest.carmen
        n = int(tok[1])
        if not 2 <= n <= len(tok):
            raise ValueError(f"beam count {n} is impossible")
        ranges = _ranges(tok[2:2 + n])
        if ranges.size != n or len(tok) < 8 + n:
            raise ValueError("fewer fields than its beam count says")
        odo = _finite([float(v) for v in tok[5 + n:8 + n]], "odometry")
        stamp = _ns(tok[8 + n]) if len(tok) >= 11 + n else None
        inc = c.fov / (n - 1) if n % 2 == 1 else c.fov / n
        self._add_scan(stamp, c.angle_min, inc, c.max_range, ranges, odo)
        return stamp is None

    def _robotlaser1(self, tok: list[str]) -> int:
        """ROBOTLASER1 with its own beam geometry and the laser's and robot's poses."""
        start, _, res, max_range = _finite([float(v) for v in tok[2:6]], "laser parameters")
        n = int(tok[8])
        if not 1 <= n <= len(tok):
            raise ValueError(f"beam count {n} is impossible")
        ranges = _ranges(tok[9:9 + n])
        nrem = int(tok[9 + n])
        if ranges.size != n or nrem < 0:
            raise ValueError("fewer fields than its beam count says")
        j = 10 + n + nrem
        laser = _finite([float(v) for v in tok[j:j + 3]], "laser pose")
        robot = _finite([float(v) for v in tok[j + 3:j + 6]], "robot pose")
        if len(robot) != 3:
            raise ValueError("fewer fields than its beam count says")
        stamp = _ns(tok[j + 11]) if len(tok) > j + 11 else None
        if self._mount is None:
            self._mount = _mount_from(robot, laser, stamp or 0)
        self._add_scan(stamp, start, res, max_range, ranges, robot)
        return stamp is None

    def _odom(self, tok: list[str]) -> int:
        """ODOM x y theta tv rv accel [ipc_timestamp host ts]."""
        x, y, th, tv, rv = _finite([float(v) for v in tok[1:6]], "odometry")
        stamp = _ns(tok[7]) if len(tok) >= 10 else None
        self._file_order.append((1, len(self._odom_lines)))
        self._odom_lines.append(_odometry(stamp, x, y, th, tv, rv))
        return stamp is None

    def _param(self, tok: list[str]) -> int:
        """PARAM name value."""
        self.params[tok[1]] = tok[2] if len(tok) > 2 else ""
        return 0

    def _check_offset(self) -> None:
        """Drop a PARAM robot_frontlaser_offset that is no finite number, with a finding."""
        off = self.params.get("robot_frontlaser_offset")
        if off is None:
            return
        try:
            _finite([float(off)], "offset")
        except ValueError:
            del self.params["robot_frontlaser_offset"]
            self.findings.append(Finding("warning", None, (
                f"PARAM robot_frontlaser_offset {off[:30]!r} is not a number: ignored (the "
                "robot profile's laser mounting applies)")))

    def _check_end(self, n_lines: int, cut: str | None) -> None:
        """A compressed stream damaged after ``n_lines``: damage, or an error before any
        record."""
        if cut is None:
            return
        if not self._scans and not self._odom_lines:
            raise FormatError(f"{self.path}: the compressed stream is damaged before the "
                              f"first laser or odometry line ({cut})")
        self.damaged(f"{self.path.name}: the compressed stream is damaged after line "
                     f"{n_lines} ({cut}); the lines before it were read")

    def _add_scan(self, stamp: int | None, amin: float, inc: float, max_range: float,
                  ranges: np.ndarray, odo: list[float]) -> None:
        ranges = np.where(ranges >= max_range, np.float32(np.inf), ranges)
        s = -1 if stamp is None else stamp
        self._file_order.append((0, len(self._scans)))
        self._scans.append(Scan(s, "laser", amin, inc, 0.0, max_range, ranges))
        self._laser_odom.append(_odometry(s, odo[0], odo[1], odo[2], math.nan, math.nan))

    def _stamp_untimed(self, rate: float) -> None:
        """Records without a stamp (-1) get their index times the nominal period."""
        step = int(round(1e9 / rate))
        self._scans = _stamped(self._scans, step)
        self._laser_odom = _stamped(self._laser_odom, step)
        self._odom_lines = _stamped(self._odom_lines, step)

    # ---------------------------------------------------------------------------- reading

    def _odometry(self) -> list[Odometry]:
        return self._odom_lines or self._laser_odom

    def topics(self) -> dict[str, TopicInfo]:
        """/scan, /odom and /tf_static (the laser mounting) with their counts."""
        out = {}
        if self._scans:
            out[SCAN_TOPIC] = TopicInfo(SCAN_TOPIC, "sensor_msgs/msg/LaserScan", len(self._scans))
        out[ODOM_TOPIC] = TopicInfo(ODOM_TOPIC, "nav_msgs/msg/Odometry", len(self._odometry()))
        if self._static():
            out["/tf_static"] = TopicInfo("/tf_static", "tf2_msgs/msg/TFMessage", 1)
        return out

    def _static(self) -> list[Transform]:
        if self._mount is not None:
            return [self._mount]
        off = self.params.get("robot_frontlaser_offset")
        if off is not None:
            t0 = self._scans[0].stamp_ns if self._scans else 0
            return [Transform(t0, "base_link", "laser", np.array([float(off), 0.0, 0.0]),
                              yaw_to_quat(0.0), static=True)]
        return []

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Item]]:
        """Records in file order (ingest sorts them and reports what was out of order)."""
        wanted = set(topics) if topics is not None else None
        static = self._static()
        if static and (wanted is None or "/tf_static" in wanted):
            yield "/tf_static", static[0].stamp_ns, static
        want_scan = wanted is None or SCAN_TOPIC in wanted
        want_odom = wanted is None or ODOM_TOPIC in wanted
        from_lines = bool(self._odom_lines)
        for src, i in self._file_order:
            if src == 0:
                if want_scan:
                    yield SCAN_TOPIC, self._scans[i].stamp_ns, self._scans[i]
                if want_odom and not from_lines:
                    yield ODOM_TOPIC, self._laser_odom[i].stamp_ns, self._laser_odom[i]
            elif want_odom:
                yield ODOM_TOPIC, self._odom_lines[i].stamp_ns, self._odom_lines[i]


#: the parser of each line kind loctool reads
_HANDLERS: dict[str, Callable[[CarmenReader, list[str]], int]] = {
    "FLASER": CarmenReader._flaser, "ROBOTLASER1": CarmenReader._robotlaser1,
    "ODOM": CarmenReader._odom, "PARAM": CarmenReader._param,
}


def _stamped(records: Sequence[_R], step: int) -> list[_R]:
    """``records`` with each missing stamp (-1) set to its index times ``step``."""
    return [replace(r, stamp_ns=i * step) if r.stamp_ns < 0 else r
            for i, r in enumerate(records)]


def _odometry(stamp: int | None, x: float, y: float, th: float, tv: float, rv: float
              ) -> Odometry:
    s = -1 if stamp is None else stamp
    return Odometry(s, "odom", "base_link", np.array([x, y, 0.0]), yaw_to_quat(th),
                    np.array([tv, 0.0, 0.0]), np.array([0.0, 0.0, rv]))


def _mount_from(robot: list[float], laser: list[float], stamp: int) -> Transform:
    """The laser's pose in base_link from the two global poses ROBOTLASER1 carries."""
    dx, dy = laser[0] - robot[0], laser[1] - robot[1]
    c, s = math.cos(robot[2]), math.sin(robot[2])
    yaw = math.atan2(math.sin(laser[2] - robot[2]), math.cos(laser[2] - robot[2]))
    return Transform(stamp, "base_link", "laser",
                     np.array([c * dx + s * dy, -s * dx + c * dy, 0.0]), yaw_to_quat(yaw),
                     static=True)
