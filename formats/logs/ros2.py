"""rosbag2 folders (or one of their .db3 files): metadata.yaml checked by loctool, then the
sqlite3 storage read through rosbags, or the mcap storage through :mod:`.mcap`."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

from loctool.pipeline.errors import FormatError

from .base import (
    Finding,
    RawMessage,
    ReadOptions,
    TopicInfo,
    one_line,
    read_head,
    read_log_yaml,
    wanted_set,
)
from .mcap import McapReader
from .ros import RosReader

_REINDEX = "restore it or rebuild it with `ros2 bag reindex`"


def sniff(path: Path) -> bool:
    """A rosbag2 folder (it holds metadata.yaml), or a sqlite3 file with one beside it."""
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return read_head(path).startswith(b"SQLite format 3") and \
        (path.parent / "metadata.yaml").is_file()


def open_rosbag2(path: Path, opts: ReadOptions) -> RosReader:
    """The reader of a rosbag2 folder's storage (sqlite3 or mcap), from its metadata.yaml."""
    if path.is_file():
        path = path.parent
    meta = _read_metadata(path)
    if meta.get("storage_identifier", "sqlite3") != "mcap":
        return Ros2SqliteReader(path, opts)
    expected = {t["topic_metadata"]["name"]: int(t["message_count"])
                for t in meta.get("topics_with_message_count", [])}
    files = [path / f for f in meta.get("relative_file_paths", [])]
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise FormatError(f"{path}: metadata.yaml lists {missing[0].name}, which is "
                          f"missing: {_REINDEX}")
    if not files:
        raise FormatError(f"{path}: metadata.yaml lists no .mcap files "
                          "(relative_file_paths is empty): " + _REINDEX)
    return McapReader(path, opts, files=files, expected=expected)


def _read_metadata(folder: Path) -> dict[str, Any]:
    """The rosbag2_bagfile_information of a bag folder, with the keys loctool uses checked."""
    path = folder / "metadata.yaml"
    meta = read_log_yaml(path, "rosbag2 metadata file", _REINDEX)
    info = meta.get("rosbag2_bagfile_information") if isinstance(meta, dict) else None
    if not isinstance(info, dict):
        raise FormatError(f"{path} has no rosbag2_bagfile_information mapping: {_REINDEX}")

    def bad(key: str, want: str) -> FormatError:
        return FormatError(f"{path}: rosbag2_bagfile_information.{key} must be {want}: "
                           f"{_REINDEX}")

    if not isinstance(info.get("storage_identifier", "sqlite3"), str):
        raise bad("storage_identifier", "a string (sqlite3 or mcap)")
    files = info.get("relative_file_paths", [])
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise bad("relative_file_paths", "a list of file names")
    topics = info.get("topics_with_message_count", [])
    if not isinstance(topics, list):
        raise bad("topics_with_message_count", "a list")
    for i, t in enumerate(topics):
        key = f"topics_with_message_count[{i}]"
        tm = t.get("topic_metadata") if isinstance(t, dict) else None
        if not isinstance(tm, dict) or not isinstance(tm.get("name"), str):
            raise bad(f"{key}.topic_metadata.name", "a topic name")
        n = t.get("message_count")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise bad(f"{key}.message_count", "a count >= 0")
    return info


class Ros2SqliteReader(RosReader):
    """ROS 2 bag folder with sqlite3 storage (possibly split), through rosbags."""

    kind = "ros2"

    def __init__(self, path: Path, opts: ReadOptions):
        super().__init__(path, opts)
        try:
            self._reader = Reader(path)
            self._reader.open()
        except Exception as err:  # rosbags, yaml and sqlite raise many kinds on a bad bag
            raise FormatError(f"cannot read ROS 2 bag {path}: {one_line(err)} (a damaged "
                              "database or metadata.yaml: `ros2 bag reindex` rebuilds the "
                              "latter)") from err
        self._ts = get_typestore(Stores.ROS2_HUMBLE)
        self._registered: set[str] = set()

    def topics(self) -> dict[str, TopicInfo]:
        """Topics and counts as metadata.yaml gives them."""
        out: dict[str, TopicInfo] = {}
        for c in self._reader.connections:
            info = out.setdefault(c.topic, TopicInfo(c.topic, c.msgtype, 0))
            info.count = (info.count or 0) + c.msgcount
        return out

    def _register(self, conns: list[Any]) -> None:
        """The bag's definitions of types the built-in store lacks; one that does not parse
        is a finding (its messages then cannot be decoded)."""
        for c in conns:
            if c.msgtype not in self._registered and c.msgtype not in self._ts.types:
                md = getattr(c, "msgdef", None)
                text = getattr(md, "data", md) if md is not None else ""
                if text:
                    try:
                        self._ts.register(get_types_from_msg(text, c.msgtype))
                    except TypesysError as err:
                        self.findings.append(Finding("warning", c.topic, (
                            f"the bag's message definition of {c.msgtype} cannot be parsed "
                            f"({one_line(err)}); its messages cannot be decoded")))
            self._registered.add(c.msgtype)

    def raw(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """(topic, msgtype, log_ns, payload, None) in the databases' order; what the
        databases lose against metadata.yaml is reported at the end."""
        wanted = wanted_set(topics)
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        self._register(conns)
        # rosbags pairs each database's topics with metadata.yaml's by name, type and QoS;
        # where the two QoS texts differ (rosbag2's own Foxy samples) it would read nothing:
        # the databases' own connections are offered too, and pair with themselves
        files = getattr(getattr(self._reader, "storage", None), "storages", ())
        own = [x for st in files for x in st.connections if wanted is None or x.topic in wanted]
        read: dict[str, int] = {}
        try:
            for c, ts, raw in self._reader.messages(connections=conns + own):
                read[c.topic] = read.get(c.topic, 0) + 1
                yield c.topic, c.msgtype, ts, raw, None
        except Exception as err:  # noqa: BLE001 - sqlite3 and rosbags on a damaged database
            self.damaged(f"{self.path.name}: the database is damaged after "
                         f"{sum(read.values())} message(s) ({one_line(err)}); the rest "
                         "cannot be read")
            return
        self._report_losses(conns, read)

    def _report_losses(self, conns: list[Any], read: dict[str, int]) -> None:
        """Messages metadata.yaml announces that the databases did not give."""
        announced: dict[str, int] = {}
        for c in conns:
            announced[c.topic] = announced.get(c.topic, 0) + c.msgcount
        lost = {t: n - read.get(t, 0) for t, n in announced.items() if read.get(t, 0) < n}
        if lost:
            worst = ", ".join(f"{t} {n}" for t, n in sorted(lost.items(), key=lambda e: -e[1])[:3])
            self.damaged(f"{self.path.name}: {sum(read.values())} of the "
                         f"{sum(announced.values())} message(s) metadata.yaml announces were "
                         f"read ({sum(lost.values())} lost: {worst})")

    def codec(self, key: Any) -> tuple[Any, bool]:
        """The ROS 2 store with the bag's own definitions (CDR)."""
        return self._ts, True

    def close(self) -> None:
        """Close the databases."""
        self._reader.close()
