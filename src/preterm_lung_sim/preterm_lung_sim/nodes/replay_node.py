"""``replay_node`` / ``preterm-lung replay``: republish a recorded bag (like ``ros2 bag play``).

Serialised messages are published unchanged with their recorded QoS; timing
follows the recorded log time scaled by ``rate`` and is scheduled against a
monotonic start instant (no drift accumulation).  ``/clock`` is replayed from
the recording, or synthesised from the log times (at most 100 Hz) when it
was not recorded.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

from preterm_lung_sim.recording.bag_reader import BagError, open_bag
from preterm_lung_sim.recording.definitions import CLOCK

CLOCK_PERIOD_NS = 10_000_000  # synthesised /clock at most 100 Hz
BATCH = 256  # messages per prefetched batch
PREFETCH_BATCHES = 256  # bounded read-ahead (~65k messages)


class _Replayer:
    """Publishers for one bag plus the timing loop."""

    def __init__(self, node: Any, bag: Any, topics: Iterable[str] | None) -> None:
        from preterm_lung_sim.recording.ros_types import dict_to_profile, message_class

        self.node, self.bag = node, bag
        wanted = set(topics) if topics else None
        self.topics = [t for t in bag.topics if wanted is None or t in wanted]
        qos = bag.qos_profiles
        self.publishers: dict[str, Any] = {}
        for topic in self.topics:
            try:
                cls = message_class(bag.topics[topic])
            except (ImportError, AttributeError):
                node.get_logger().warning(f"cannot import {bag.topics[topic]}; skipping {topic}")
                continue
            profiles = qos.get(topic) or [None]
            self.publishers[topic] = node.create_publisher(
                cls, topic, dict_to_profile(profiles[0], topic)
            )
        self.has_clock = "/clock" in self.publishers
        self.clock_pub = None if self.has_clock else self._clock_publisher()
        self._last_clock_ns: int | None = None

    def _clock_publisher(self) -> Any:
        from preterm_lung_sim.recording.ros_types import message_class, subscription_qos

        return self.node.create_publisher(
            message_class(CLOCK), "/clock", subscription_qos("/clock")
        )

    def _publish_clock(self, log_ns: int) -> None:
        if self.clock_pub is None:
            return
        if self._last_clock_ns is not None and 0 <= log_ns - self._last_clock_ns < CLOCK_PERIOD_NS:
            return
        msg = self.clock_pub.msg_type()
        msg.clock.sec, msg.clock.nanosec = divmod(int(log_ns), 1_000_000_000)
        self.clock_pub.publish(msg)
        self._last_clock_ns = log_ns

    def subscriber_count(self) -> int:
        """Matched subscriptions, summed over the replay publishers."""
        pubs = list(self.publishers.values()) + ([self.clock_pub] if self.clock_pub else [])
        return sum(p.get_subscription_count() for p in pubs)

    def wait_for_subscribers(self, count: int, timeout_s: float) -> bool:
        """Wait until ``count`` subscriptions are matched; False on timeout (then play anyway)."""
        deadline = time.monotonic() + timeout_s
        while self.subscriber_count() < count:
            if time.monotonic() > deadline:
                self.node.get_logger().warning(
                    f"only {self.subscriber_count()} of {count} subscribers after "
                    f"{timeout_s:g} s; replaying anyway")
                return False
            time.sleep(0.02)
        return True

    def wait_for_acks(self, timeout_s: float) -> None:
        """Let reliable subscribers acknowledge the last messages before the node goes away."""
        from rclpy.duration import Duration

        deadline = time.monotonic() + timeout_s
        for pub in self.publishers.values():
            remaining = max(0.0, deadline - time.monotonic())
            try:
                pub.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9)))
            except Exception:  # noqa: BLE001  (best effort publishers / older rmw)
                continue

    def _batches(self) -> Iterator[list[tuple[str, int, bytes]]]:
        """The selected messages in file order, in lists of up to BATCH messages."""
        batch: list[tuple[str, int, bytes]] = []
        for topic, _msgtype, log_ns, data in self.bag.raw_messages(list(self.publishers)):
            batch.append((topic, log_ns, data))
            if len(batch) >= BATCH:
                yield batch
                batch = []
        if batch:
            yield batch

    def play_once(self, rate: float) -> int:
        """Publish all selected messages once; return the number published.

        A reader thread decompresses and indexes the chunks ahead (bounded
        queue), so loading a chunk does not delay the publishing schedule,
        which is anchored at the first message.
        """
        prefetch: queue.Queue[Any] = queue.Queue(maxsize=PREFETCH_BATCHES)
        stop = threading.Event()

        def reader() -> None:
            try:
                for batch in self._batches():
                    while not stop.is_set():
                        try:
                            prefetch.put(batch, timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    if stop.is_set():
                        return
                prefetch.put(None)
            except BaseException as exc:  # noqa: BLE001  (re-raised in the player thread)
                prefetch.put(exc)

        thread = threading.Thread(target=reader, name="replay-reader", daemon=True)
        thread.start()
        start = 0.0
        t0: int | None = None
        count = 0
        self._last_clock_ns = None
        try:
            while True:
                item = prefetch.get()
                if item is None:
                    break
                if isinstance(item, BaseException):
                    raise item
                for topic, log_ns, data in item:
                    if t0 is None:
                        t0, start = log_ns, time.monotonic()
                    _sleep_until(start + (log_ns - t0) * 1e-9 / rate)
                    self._publish_clock(log_ns)
                    self.publishers[topic].publish(data)
                    count += 1
        finally:
            stop.set()
            thread.join(timeout=2.0)
        return count


def _sleep_until(deadline: float) -> None:
    """Sleep until ``deadline`` (monotonic seconds); coarse sleep then a short spin."""
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return
        time.sleep(remaining if remaining < 0.002 else remaining - 0.001)


def replay(
    bag_path: str,
    rate: float = 1.0,
    loop: bool = False,
    topics: Sequence[str] | None = None,
    node: Any = None,
    delay_s: float = 0.5,
    wait_for_subscribers: int = 0,
    wait_timeout_s: float = 30.0,
) -> int:
    """Replay ``bag_path``; return the number of messages published.

    Initialises rclpy (and creates a ``replay_node``) unless ``node`` is given.
    ``delay_s``: wall time between creating the publishers and the first
    message, so that subscribers discover them (as ``ros2 bag play --delay``).
    ``wait_for_subscribers``: first wait (up to ``wait_timeout_s``) until that
    many subscriptions are matched, summed over the replayed topics; then
    ``delay_s`` still applies.
    Raises :class:`BagError` for unusable bags or topics not in the bag,
    ``ValueError`` for ``rate <= 0``.
    """
    if rate <= 0:
        raise ValueError("rate must be > 0")
    bag = open_bag(bag_path)
    if topics:
        missing = sorted(set(topics) - set(bag.topics))
        if missing:
            raise BagError(f"topics not in {bag_path}: {', '.join(missing)}")
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    owns = node is None
    if owns:
        if not rclpy.ok():
            # SIGINT -> KeyboardInterrupt (caught below), not a context shutdown mid-publish
            rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("replay_node")
    total = 0
    try:
        player = _Replayer(node, bag, topics)
        if wait_for_subscribers > 0:
            player.wait_for_subscribers(wait_for_subscribers, wait_timeout_s)
        time.sleep(max(0.0, delay_s))
        while True:
            total += player.play_once(rate)
            if not loop:
                break
        player.wait_for_acks(2.0)
    except KeyboardInterrupt:
        pass
    finally:
        if owns:
            node.destroy_node()
            rclpy.try_shutdown()
    return total


def main(args: list[str] | None = None) -> int:
    """ROS entry point (``ros2 run preterm_lung_sim replay_node BAG ...``)."""
    from rclpy.utilities import remove_ros_args

    from preterm_lung_sim.cli.main import main as cli_main

    argv = remove_ros_args(sys.argv if args is None else args)[1:]
    return cli_main(["replay", *argv])  # one parser and one set of checks for both


if __name__ == "__main__":
    sys.exit(main())
