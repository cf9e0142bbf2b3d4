"""The log formats loctool reads: one entry per kind, each with how to recognise it from
the content (``sniff``) and how to open it (``open``). :func:`open_log` asks them in order;
adding a format is its module, its entry here and its tests."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from loctool.pipeline.errors import FormatError

from . import carmen, dataset, mcap, ros1, ros2
from .base import LogReader, ReadOptions


@dataclass(frozen=True)
class LogKind:
    """One registered log format."""

    what: str                                        # for the user: what such a log is
    sniff: Callable[[Path], bool]                    # does the content at path look like it
    open: Callable[[Path, ReadOptions], LogReader]   # its reader


#: every log format, asked in this order (the first whose sniff says yes reads the log;
#: folders with a loctool manifest are datasets before anything else)
READERS: dict[str, LogKind] = {
    "dataset": LogKind("loctool dataset folder (manifest.yaml)", dataset.sniff,
                       dataset.DatasetReader),
    "ros2": LogKind("rosbag2 folder (metadata.yaml, sqlite3 or mcap storage)", ros2.sniff,
                    ros2.open_rosbag2),
    "mcap-folder": LogKind("folder of split .mcap files", mcap.sniff_folder, mcap.open_folder),
    "mcap": LogKind("MCAP file", mcap.sniff, mcap.McapReader),
    "ros1": LogKind("ROS 1 bag v2.0", ros1.sniff, ros1.Ros1Reader),
    "carmen": LogKind("CARMEN log (plain, .bz2 or .gz)", carmen.sniff, carmen.CarmenReader),
}


def log_kind(path: Path) -> str:
    """The registered kind of the log at ``path``, from its content (not its extension)."""
    if not path.exists():
        raise FormatError(f"{path} does not exist")
    if path.is_file() and path.stat().st_size == 0:
        raise FormatError(f"{path} is empty (0 bytes)")
    kind = next((k for k, entry in READERS.items() if entry.sniff(path)), None)
    if kind is not None:
        return kind
    known = "; ".join(f"{k}: {entry.what}" for k, entry in READERS.items())
    if path.is_dir():
        raise FormatError(f"{path} is a folder but not a bag: no registered log kind reads it "
                          f"({known})")
    raise FormatError(f"{path}: unknown log format, not one of the registered kinds ({known})")


def open_log(path: Path | str, opts: ReadOptions | None = None) -> LogReader:
    """The reader for the log at ``path`` (chosen by content, not by extension)."""
    path = Path(path)
    return READERS[log_kind(path)].open(path, opts or ReadOptions())
