"""Log readers behind one protocol; `open_log(path)` picks the reader from the content.

Every reader yields ``(topic, log_time_ns, record)`` where record is one of the frozen
records of :mod:`loctool.pipeline.records` (a list of Transforms for tf messages). Messages of
types loctool does not use are skipped and counted; undecodable ones likewise, with a
finding. Counts come from the file's summary or index where it has one.

A damaged log is read as far as it is intact: an MCAP chunk that fails its CRC or does not
decompress is skipped, a ROS 1 bag is walked past a malformed record to the next valid one,
and the loss is one finding (`ReaderBase.damaged`), or the error under ``ingest.strict``.

The formats are the entries of :data:`READERS` (registry.py), one module each: ``mcap``,
``ros1``, ``ros2``, ``carmen``, ``dataset``.
"""

from .base import (
           Finding,
           Item,
           LogReader,
           RawMessage,
           ReaderBase,
           ReadOptions,
           TopicInfo,
           one_line,
           read_log_yaml,
)
from .dataset import MANIFEST_VERSION, read_dataset
from .registry import READERS, LogKind, log_kind, open_log

__all__ = ["READERS", "MANIFEST_VERSION", "Finding", "Item", "LogKind", "LogReader",
           "RawMessage", "ReadOptions", "ReaderBase", "TopicInfo", "log_kind", "one_line",
           "open_log", "read_dataset", "read_log_yaml"]
