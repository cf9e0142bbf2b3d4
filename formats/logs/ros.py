"""The decoding every ROS log reader shares: raw payload → rosbags message → record."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from ..rosmsg import RECORD_TYPES, convert
from .base import Item, RawMessage, ReaderBase


class RosReader(ReaderBase):
    """A ROS log (MCAP, ROS 1 bag, rosbag2): subclasses give topics(), raw() and codec();
    messages() decodes the raw payloads one by one through rosbags."""

    kind = "ros"
    raw_payloads = True

    def raw(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """(topic, msgtype, log_ns, payload, key) in file order, not decoded."""
        raise NotImplementedError

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Item]]:
        """Every message of a stream type as its record; the rest skipped and counted."""
        use_log = self.opts.ingest.time_source == "log"
        lj, rj = self.opts.robot.left_wheel_joint, self.opts.robot.right_wheel_joint
        for topic, msgtype, log_ns, data, key in self.raw(topics):
            self.note_log_time(topic, log_ns)
            if msgtype not in RECORD_TYPES:
                self.skipped[topic] = self.skipped.get(topic, 0) + 1
                continue
            try:
                msg = self.deserialize(key, msgtype, data)
                rec = convert(msgtype, msg, log_ns, use_log, static=topic == "/tf_static",
                              left_joint=lj, right_joint=rj)
            except Exception as err:  # noqa: BLE001 - rosbags on a lying schema or a cut
                self.reject(topic, msgtype, log_ns, err)  # payload raises any kind
                continue
            if rec is not None:
                yield topic, log_ns, rec
