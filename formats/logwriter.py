"""Writing ROS logs with rosbags' own writers: MCAP file, ROS 1 bag, ROS 2 bag folder."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any, Literal

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

LogFormat = Literal["mcap", "ros1", "ros2", "ros2-mcap"]

#: file or folder name of a written log, per format
LOG_NAMES: dict[str, str] = {"mcap": "log.mcap", "ros1": "log.bag", "ros2": "log",
                             "ros2-mcap": "log"}


class LogWriter:
    """Write messages (rosbags typestore objects) to a log; topics are added on first use.

    ``mcap``: one .mcap file (ROS 2 CDR, ros2msg schemas, chunked, indexed);
    ``ros1``: a ROS 1 bag v2.0; ``ros2``: a rosbag2 folder with sqlite3 storage;
    ``ros2-mcap``: a rosbag2 folder with mcap storage.
    """

    def __init__(self, path: Path, fmt: LogFormat, compression: str = "none"):
        self.path = Path(path)
        self.fmt = fmt
        self.compression = compression
        self.ros1 = fmt == "ros1"
        self.typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.typestore.types:  # absent from the noetic store
            self.typestore.register(get_types_from_msg(
                "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        self._conns: dict[str, Any] = {}
        self._tmp: Path | None = None
        if fmt == "ros1":
            self._writer: Any = Ros1Writer(self.path)
        elif fmt == "ros2":
            self._writer = Ros2Writer(self.path, version=8, storage_plugin=StoragePlugin.SQLITE3)
        elif fmt == "ros2-mcap":
            self._writer = Ros2Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
        elif fmt == "mcap":
            self._tmp = Path(tempfile.mkdtemp(prefix=".mcapw-", dir=self.path.parent))
            self._writer = Ros2Writer(self._tmp / "bag", version=8,
                                      storage_plugin=StoragePlugin.MCAP)
        else:  # pragma: no cover - guarded by the CLI choice
            raise ValueError(fmt)

    def __enter__(self) -> LogWriter:
        self._writer.open()
        return self

    def write(self, topic: str, stamp_ns: int, msg: Any, latching: bool = False) -> None:
        """Serialise ``msg`` with the typestore and append it at log time ``stamp_ns``."""
        msgtype = msg.__msgtype__
        conn = self._conns.get(topic)
        if conn is None:
            kw: dict[str, Any] = {"typestore": self.typestore}
            if self.ros1 and latching:
                kw["latching"] = 1
            conn = self._writer.add_connection(topic, msgtype, **kw)
            self._conns[topic] = conn
        if self.ros1:
            data = self.typestore.serialize_ros1(msg, msgtype)
        else:
            data = self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(conn, int(stamp_ns), data)

    def __exit__(self, *exc: Any) -> None:
        self._writer.close()
        if self._tmp is not None:
            if exc[0] is None:
                (mcap,) = list((self._tmp / "bag").glob("*.mcap"))
                if self.compression == "none":
                    shutil.move(str(mcap), self.path)
                else:
                    _repack(mcap, self.path, self.compression)
            shutil.rmtree(self._tmp, ignore_errors=True)


def _repack(src: Path, dst: Path, compression: str) -> None:
    """Rewrite an MCAP with compressed chunks (mcap's own writer), keeping every record."""
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression]
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        reader = make_reader(fi)
        header = reader.get_header()
        w = Writer(fo, compression=comp)
        w.start(profile=header.profile, library=header.library)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding,
                    schemas[schema.id] if schema is not None else 0, dict(channel.metadata))
            w.add_message(channels[channel.id], message.log_time, message.data,
                          message.publish_time, message.sequence)
        w.finish()
