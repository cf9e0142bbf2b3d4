"""What every log reader shares: the protocol callers use (:class:`LogReader`), the topic and
finding records it reports, the options it reads with, and :class:`ReaderBase`, the common
part of every reader (findings, damage reports, counts, use as a context manager).

A reader yields ``(topic, log_time_ns, record)`` where record is one of the frozen records of
:mod:`loctool.pipeline.records` (a list of Transforms for a tf message). Readers of ROS logs
also give the raw payloads (``raw_payloads``): ``(topic, msgtype, log_time_ns, payload,
key)``, decoded in batches by ingest and one by one by :meth:`LogReader.deserialize`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import yaml

from loctool.pipeline.errors import FormatError
from loctool.pipeline.ingest import IngestConfig
from loctool.pipeline.records import Record, Transform
from loctool.pipeline.robot import RobotProfile

from ..rosmsg import MissingJoints

#: what a reader yields per message: one record, or the Transforms of one tf message
Item = Record | list[Transform]
#: a raw message: (topic, msgtype, log time ns, payload bytes, codec key of its channel)
RawMessage = tuple[str, str, int, Any, Any]

_R = TypeVar("_R")
_B = TypeVar("_B", bound="ReaderBase")


@dataclass
class TopicInfo:
    """A topic as the log's summary or index describes it."""

    name: str
    msgtype: str
    count: int | None = None  # None: the log does not say without reading it


@dataclass
class Finding:
    """Something wrong or noteworthy in a log (validation in the spirit of rosbag_validate)."""

    severity: str  # "warning" | "error" | "note"
    topic: str | None
    message: str

    def __str__(self) -> str:
        where = f"{self.topic}: " if self.topic else ""
        return one_line(f"{self.severity}: {where}{self.message}", limit=1000)


@dataclass
class ReadOptions:
    """What a reader needs from the config."""

    ingest: IngestConfig = field(default_factory=IngestConfig)
    robot: RobotProfile = field(default_factory=RobotProfile)
    ground_truth: Path | None = None  # a TUM file that is the ground truth stream


class LogReader(Protocol):
    """What every reader offers (the registry's ``open`` returns one)."""

    path: Path
    kind: str
    raw_payloads: bool  # raw() gives ROS payloads; False: the log is read as records only
    findings: list[Finding]
    skipped: dict[str, int]       # messages of types loctool does not use, per topic
    undecodable: dict[str, int]   # messages that cannot be decoded, per topic
    log_stats: dict[str, list[int]]  # topic -> [count, first, last] log time of what was read

    def topics(self) -> dict[str, TopicInfo]:
        """Every topic with its type and count (from the summary or index where there is one)."""
        ...

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Item]]:
        """(topic, log time ns, record) of every message of ``topics`` (None: all)."""
        ...

    def raw(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """The raw messages of ``topics`` in file order, not decoded."""
        ...

    def codec(self, key: Any) -> tuple[Any, bool]:
        """(rosbags typestore, is CDR) for the raw messages carrying ``key``."""
        ...

    def deserialize(self, key: Any, msgtype: str, payload: Any) -> Any:
        """One raw payload as a rosbags message object."""
        ...

    def reject(self, topic: str, msgtype: str, log_ns: int, err: Exception) -> None:
        """Count a message that cannot become a record, with one finding per topic."""
        ...

    def note_log_time(self, topic: str, log_ns: int) -> None:
        """Keep count, first and last log time of a topic (for info's rates)."""
        ...

    def close(self) -> None:
        """Release the file."""
        ...

    def __enter__(self: _R) -> _R: ...

    def __exit__(self, *exc: object) -> None: ...


def one_line(err: BaseException | str, limit: int = 200) -> str:
    """A foreign error's text as one short line (YAML and sqlite errors span several)."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= limit else text[:limit - 3] + "..."


def printable(name: str) -> str:
    """A name read from a log (topic, type) with control characters escaped: a damaged
    name stays one line wherever it is printed."""
    return name if name.isprintable() else name.encode("unicode_escape").decode("ascii")


def wanted_set(topics: Iterable[str] | None) -> set[str] | None:
    """``topics`` as a set for membership tests (None: every topic)."""
    return set(topics) if topics is not None else None


def read_head(path: Path, n: int = 64) -> bytes:
    """The first ``n`` bytes of a file (b"" for a folder): what the sniffers look at."""
    if not path.is_file():
        return b""
    with open(path, "rb") as fh:
        return fh.read(n)


def read_log_yaml(path: Path, what: str, fix: str) -> Any:
    """A log's YAML side file (metadata.yaml, manifest.yaml) parsed; any failure is one
    FormatError line naming the file, the line and what would fix it."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise FormatError(f"{path} is not UTF-8 text (byte {err.start}), so not a {what}: "
                          f"{fix}") from err
    except OSError as err:
        raise FormatError(f"{path} cannot be read ({err.strerror or err}): {fix}") from err
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        problem = one_line(getattr(err, "problem", None) or err, 120)
        raise FormatError(f"{path}{where} is not valid YAML ({problem}), so not a {what}: "
                          f"{fix}") from err


class ReaderBase:
    """What every reader shares: findings, counts, damage reports, use as a context manager.

    Readers of records only (CARMEN, datasets) keep ``raw_payloads`` False; their raw(),
    codec() and deserialize() say so in a FormatError."""

    kind = "log"
    raw_payloads = False

    def __init__(self, path: Path, opts: ReadOptions):
        self.path = path
        self.opts = opts
        self.findings: list[Finding] = []
        self.skipped: dict[str, int] = {}
        self.undecodable: dict[str, int] = {}
        self.log_stats: dict[str, list[int]] = {}
        self._bad_reported: set[str] = set()

    def topics(self) -> dict[str, TopicInfo]:
        """Every topic with its type and count."""
        raise NotImplementedError

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Item]]:
        """(topic, log time ns, record) of every message of ``topics``."""
        raise NotImplementedError

    def raw(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Raw payloads: only ROS logs have them."""
        raise FormatError(f"{self.path}: a {self.kind} log holds records, not raw ROS "
                          "messages (pass the original ROS log)")

    def codec(self, key: Any) -> tuple[Any, bool]:
        """The typestore of raw payloads: only ROS logs have one."""
        raise FormatError(f"{self.path}: a {self.kind} log holds no ROS-encoded messages")

    def deserialize(self, key: Any, msgtype: str, payload: Any) -> Any:
        """One raw payload as a rosbags message object."""
        ts, cdr = self.codec(key)
        if cdr:
            return ts.deserialize_cdr(payload, msgtype)
        return ts.deserialize_ros1(payload, msgtype)

    def damaged(self, msg: str) -> None:
        """Report damage to the log: a warning finding, or with ``--strict`` the error."""
        if self.opts.ingest.strict:
            raise FormatError(f"{msg} (--strict)")
        self.findings.append(Finding("warning", None, msg))

    def note_log_time(self, topic: str, log_ns: int) -> None:
        """Keep count, first and last log time of a topic (for info's rates)."""
        st = self.log_stats.get(topic)
        if st is None:
            self.log_stats[topic] = [1, log_ns, log_ns]
        else:
            st[0] += 1
            if log_ns < st[1]:
                st[1] = log_ns
            if log_ns > st[2]:
                st[2] = log_ns

    def reject(self, topic: str, msgtype: str, log_ns: int, err: Exception) -> None:
        """Count a message that cannot become a record, with one finding per topic."""
        if isinstance(err, MissingJoints):
            self.skipped[topic] = self.skipped.get(topic, 0) + 1
            text = (f"{err}: not read as wheel encoders (set robot.left_wheel_joint and "
                    "robot.right_wheel_joint)")
            severity = "note"
        else:
            self.undecodable[topic] = self.undecodable.get(topic, 0) + 1
            text = (f"message at log time {log_ns} cannot be decoded as {msgtype} "
                    f"({type(err).__name__}: {err}); such messages are skipped and counted")
            severity = "warning"
        if topic not in self._bad_reported:
            self._bad_reported.add(topic)
            self.findings.append(Finding(severity, topic, text))

    def close(self) -> None:
        """Release the file (readers that hold none do nothing)."""

    def __enter__(self: _B) -> _B:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
