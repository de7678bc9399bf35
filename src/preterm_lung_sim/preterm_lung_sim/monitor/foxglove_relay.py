"""The patient's topics on a Foxglove WebSocket server (``foxglove-sdk``), as ROS sees them.

Each topic is a channel under its ROS name (``/state``, ``/bed1/breath``) with
its ROS type as the schema name, the full ``ros2msg`` definition as rosbag2
writes it (:func:`~preterm_lung_sim.recording.definitions.schema_text`) and
message encoding ``cdr``: the bytes relayed are the very CDR bytes the monitor's
raw subscriptions receive, so Foxglove decodes them as it decodes a bag.  Log
times are simulated time (the messages' stamps); the server's time follows the
patient's clock (``Capability.Time``), so Foxglove's plots run on simulated time.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from preterm_lung_sim.recording.definitions import schema_text

TIME_BROADCAST_S = 0.05  # wall seconds between server time broadcasts


class FoxgloveRelay:
    """A Foxglove server in its own context; :meth:`add` a topic, :meth:`log` its bytes."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove

        self._fg = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name="preterm-lung-sim monitor", host=host, port=port, context=self.context,
            capabilities=[foxglove.Capability.Time])
        self.port = int(self.server.port)
        self.host = host
        self.channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._time_wall = 0.0
        self.messages = 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def add(self, topic: str, msgtype: str) -> None:
        """Advertise ``topic`` (idempotent)."""
        with self._lock:
            if topic in self.channels:
                return
            schema = self._fg.Schema(name=msgtype, encoding="ros2msg",
                                     data=schema_text(msgtype).encode("utf-8"))
            self.channels[topic] = self._fg.Channel(topic, schema=schema, message_encoding="cdr",
                                                    context=self.context)

    def log(self, topic: str, data: bytes, t_ns: int | None) -> None:
        """Relay one CDR message (log time = simulated ns; None: now)."""
        channel = self.channels.get(topic)
        if channel is None:
            return
        channel.log(bytes(data), log_time=t_ns)
        self.messages += 1

    def time(self, t_ns: int) -> None:
        """The server's time (simulated), at most every :data:`TIME_BROADCAST_S` wall s."""
        now = time.monotonic()
        if now - self._time_wall >= TIME_BROADCAST_S:
            self._time_wall = now
            self.server.broadcast_time(int(t_ns))

    def stop(self) -> None:
        for channel in list(self.channels.values()):
            channel.close()
        self.server.stop()
