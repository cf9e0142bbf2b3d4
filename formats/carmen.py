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
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from loctool.pipeline.errors import FormatError
from loctool.pipeline.geometry import yaw_to_quat
from loctool.pipeline.records import Odometry, Scan, Transform

from .logs import Finding, ReaderBase, ReadOptions, TopicInfo

SCAN_TOPIC = "/scan"
ODOM_TOPIC = "/odom"


def _open_text(path: Path) -> Any:
    with open(path, "rb") as fh:
        head = fh.read(3)
    if head.startswith(b"BZh"):
        return bz2.open(path, "rt", encoding="ascii", errors="replace")
    if head.startswith(b"\x1f\x8b"):
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return open(path, "rt", encoding="ascii", errors="replace")


def _ns(text: str) -> int:
    """Decimal seconds as int64 ns, exactly (no float rounding)."""
    neg = text.startswith("-")
    sec, _, frac = text.lstrip("-").partition(".")
    ns = int(sec or 0) * 1_000_000_000 + int((frac + "000000000")[:9] or 0)
    return -ns if neg else ns


class CarmenReader(ReaderBase):
    """A CARMEN log parsed once into records (the logs are small; lines are ~40k)."""

    kind = "carmen"

    def __init__(self, path: Path, opts: ReadOptions):
        self.path = path
        self.opts = opts
        self.findings: list[Finding] = []
        self.params: dict[str, str] = {}
        self._scans: list[Scan] = []
        self._odom_lines: list[Odometry] = []
        self._laser_odom: list[Odometry] = []
        self._mount: Transform | None = None
        self._file_order: list[tuple[int, int]] = []  # (0 scan | 1 ODOM line, index)
        self.skipped: dict[str, int] = {}
        self.undecodable: dict[str, int] = {}
        self._parse()

    def _parse(self) -> None:
        c = self.opts.ingest.carmen
        untimed = 0
        bad = 0
        first_bad = None
        try:
            fh = _open_text(self.path)
            lines = fh.read().splitlines()
            fh.close()
        except (OSError, EOFError, ValueError) as err:
            raise FormatError(f"cannot read CARMEN log {self.path}: {err}") from err
        for lineno, line in enumerate(lines, 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            kind = tok[0]
            try:
                if kind == "FLASER":
                    n = int(tok[1])
                    ranges = np.array(tok[2:2 + n], dtype=np.float32)
                    if ranges.size != n or len(tok) < 8 + n:
                        raise ValueError("fewer fields than its beam count says")
                    odo = [float(v) for v in tok[5 + n:8 + n]]
                    if len(tok) >= 11 + n:
                        stamp = _ns(tok[8 + n])
                    else:
                        stamp = None
                        untimed += 1
                    inc = c.fov / (n - 1) if n % 2 == 1 else c.fov / n
                    self._add_scan(stamp, c.angle_min, inc, c.max_range, ranges, odo)
                elif kind == "ROBOTLASER1":
                    start, fov, res, max_range = (float(v) for v in tok[2:6])
                    n = int(tok[8])
                    ranges = np.array(tok[9:9 + n], dtype=np.float32)
                    nrem = int(tok[9 + n])
                    j = 10 + n + nrem
                    laser = [float(v) for v in tok[j:j + 3]]
                    robot = [float(v) for v in tok[j + 3:j + 6]]
                    stamp = _ns(tok[j + 11]) if len(tok) > j + 11 else None
                    if stamp is None:
                        untimed += 1
                    if self._mount is None:
                        self._mount = _mount_from(robot, laser, stamp or 0)
                    self._add_scan(stamp, start, res, max_range, ranges, robot)
                elif kind == "ODOM":
                    x, y, th, tv, rv = (float(v) for v in tok[1:6])
                    stamp = _ns(tok[7]) if len(tok) >= 10 else None
                    if stamp is None:
                        untimed += 1
                    self._file_order.append((1, len(self._odom_lines)))
                    self._odom_lines.append(_odom(stamp, x, y, th, tv, rv))
                elif kind == "PARAM":
                    self.params[tok[1]] = tok[2] if len(tok) > 2 else ""
                else:
                    self.skipped[kind] = self.skipped.get(kind, 0) + 1
            except (ValueError, IndexError) as err:
                bad += 1
                self.undecodable[kind] = self.undecodable.get(kind, 0) + 1
                if first_bad is None:
                    first_bad = f"line {lineno} ({kind}): {err}"
        if bad:
            self.findings.append(Finding("warning", None, f"{bad} malformed line(s) skipped, "
                                         f"first at {first_bad}"))
        if untimed:
            rate = c.nominal_rate_hz
            self.findings.append(Finding(
                "warning", None, f"{untimed} line(s) without timestamps: stamped at the "
                f"nominal {rate:g} Hz (ingest.carmen.nominal_rate_hz)"))
            self._stamp_untimed(rate)
        if not self._scans and not self._odom_lines:
            raise FormatError(f"{self.path} holds no FLASER, ROBOTLASER1 or ODOM lines")

    def _add_scan(self, stamp: int | None, amin: float, inc: float, max_range: float,
                  ranges: np.ndarray, odo: list[float]) -> None:
        ranges = np.where(ranges >= max_range, np.float32(np.inf), ranges)
        s = -1 if stamp is None else stamp
        self._file_order.append((0, len(self._scans)))
        self._scans.append(Scan(s, "laser", amin, inc, 0.0, max_range, ranges))
        self._laser_odom.append(_odom(s, odo[0], odo[1], odo[2], math.nan, math.nan))

    def _stamp_untimed(self, rate: float) -> None:
        step = int(round(1e9 / rate))
        for lst in (self._scans, self._laser_odom, self._odom_lines):
            for i, r in enumerate(lst):
                if r.stamp_ns < 0:
                    object.__setattr__(r, "stamp_ns", i * step)

    @property
    def odometry_source(self) -> str:
        return "ODOM lines" if self._odom_lines else "laser lines' odometry fields"

    def _odometry(self) -> list[Odometry]:
        return self._odom_lines or self._laser_odom

    def topics(self) -> dict[str, TopicInfo]:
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

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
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



def _odom(stamp: int | None, x: float, y: float, th: float, tv: float, rv: float) -> Odometry:
    s = -1 if stamp is None else stamp
    return Odometry(s, "odom", "base_link", np.array([x, y, 0.0]), yaw_to_quat(th),
                    np.array([tv, 0.0, 0.0]), np.array([0.0, 0.0, rv]))


def _mount_from(robot: list[float], laser: list[float], stamp: int) -> Transform:
    """The laser's pose in base_link from the two global poses ROBOTLASER1 carries."""
    dx, dy = laser[0] - robot[0], laser[1] - robot[1]
    c, s = math.cos(robot[2]), math.sin(robot[2])
    yaw = math.atan2(math.sin(laser[2] - robot[2]), math.cos(laser[2] - robot[2]))
    return Transform(stamp, "base_link", "laser", np.array([c * dx + s * dy, -s * dx + c * dy, 0.0]),
                     yaw_to_quat(yaw), static=True)
