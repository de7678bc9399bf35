"""``recorder_node``: record patient topics into a rosbag2 MCAP bag (like ``ros2 bag record``).

Parameters:
    record_path (str)        bag directory (default ``bags/recording_<UTC timestamp>``)
    topics (str[])           topics to record (default: patient topics, commands,
                             ``/clock`` and ``/diagnostics``); relative names are
                             resolved in the node's namespace
    compression (str)        ``zstd`` (default), ``lz4`` or ``none``
    flush_interval_s (float) forced chunk close + fsync interval (default 1.0)

Messages are received serialised (``raw=True``) and written unchanged.  The
log time is the simulated time: ``header.stamp`` (or ``Clock.clock``) read
from the CDR bytes; for messages without a stamp (``Float64``) the latest
``/clock`` time, falling back to the node clock.  The offered QoS of the
publishers is stored like rosbag2 does.  SIGINT/SIGTERM finalise the bag.
"""

from __future__ import annotations

import datetime as _dt
import sys
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from preterm_lung_sim.recording.bag_writer import BagWriter, RecordingError
from preterm_lung_sim.recording.definitions import CLOCK, TOPIC_TYPES
from preterm_lung_sim.recording.ros_types import (
    STAMPED_TYPES,
    default_type,
    leading_stamp_ns,
    message_class,
    profile_to_dict,
    subscription_qos,
)

DEFAULT_TOPICS = [t.lstrip("/") if t not in ("/clock", "/diagnostics") else t for t in TOPIC_TYPES]


def default_record_path() -> str:
    """``bags/recording_<UTC timestamp>``."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"bags/recording_{stamp}"


class RecorderNode(Node):
    """Subscribes raw to the configured topics and writes them to a BagWriter."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("recorder_node", **kwargs)
        self.declare_parameter("record_path", default_record_path())
        self.declare_parameter("topics", DEFAULT_TOPICS)
        self.declare_parameter("compression", "zstd")
        self.declare_parameter("flush_interval_s", 1.0)
        path = self.get_parameter("record_path").value or default_record_path()
        flush = float(self.get_parameter("flush_interval_s").value)
        self.writer = BagWriter(
            path,
            metadata={"recorder": "recorder_node", "node_namespace": self.get_namespace()},
            compression=str(self.get_parameter("compression").value),
            flush_interval_s=flush,
        )
        self._clock_ns: int | None = None
        self._pending = [self._resolve(t) for t in self.get_parameter("topics").value]
        self._subs: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self._subscribe_pending()
        self.create_timer(1.0, self._subscribe_pending)
        self.create_timer(max(0.1, flush), self.writer.flush)
        self.get_logger().info(f"recording {len(self._pending) + len(self._subs)} topics to {path}")

    def _resolve(self, topic: str) -> str:
        """Fully qualified topic name."""
        try:
            return self.resolve_topic_name(topic)
        except (AttributeError, Exception):  # noqa: BLE001  (older rclpy)
            return topic if topic.startswith("/") else "/" + topic

    def _graph_type(self, topic: str) -> str | None:
        for name, types in self.get_topic_names_and_types():
            if name == topic and types:
                return types[0]
        return None

    def _subscribe_pending(self) -> None:
        """Subscribe to topics whose type is known (patient default or discovered)."""
        still = []
        for topic in self._pending:
            msgtype = default_type(topic) or self._graph_type(topic)
            if msgtype is None:
                still.append(topic)
                continue
            try:
                cls = message_class(msgtype)
            except (ImportError, AttributeError):
                self.get_logger().warning(f"cannot import {msgtype}; not recording {topic}")
                continue
            self._types[topic] = msgtype
            self._subs[topic] = self.create_subscription(
                cls,
                topic,
                self._callback(topic),
                subscription_qos(topic),
                raw=True,
            )
        self._pending = still

    def _offered_qos(self, topic: str) -> list[dict[str, Any]] | None:
        try:
            infos = self.get_publishers_info_by_topic(topic)
            return [profile_to_dict(i.qos_profile) for i in infos] or None
        except Exception:  # noqa: BLE001  (graph query is best effort)
            return None

    def _log_time(self, msgtype: str, data: bytes) -> int:
        stamp = leading_stamp_ns(data) if msgtype in STAMPED_TYPES else None
        if msgtype == CLOCK and stamp is not None:
            self._clock_ns = stamp
        if stamp is not None:
            return stamp
        if self._clock_ns is not None:
            return self._clock_ns
        return self.get_clock().now().nanoseconds

    def _callback(self, topic: str) -> Callable[[bytes], None]:
        def callback(data: bytes) -> None:
            self._on_message(topic, data)
        return callback

    def _on_message(self, topic: str, data: bytes) -> None:
        msgtype = self._types[topic]
        if topic not in self.writer.topics:
            self.writer.add_topic(topic, msgtype, self._offered_qos(topic))
        try:
            self.writer.write_serialized(topic, self._log_time(msgtype, data), data)
        except RecordingError as exc:
            self.get_logger().error(str(exc))
            raise


def main(args: list[str] | None = None) -> int:
    """Entry point: spin until SIGINT/SIGTERM, then finalise the bag."""
    rclpy.init(args=args)
    node = None
    try:
        node = RecorderNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RecordingError as exc:
        print(f"recorder_node: {exc}", file=sys.stderr)
        return 1
    finally:
        if node is not None:
            node.writer.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
