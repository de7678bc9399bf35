"""Republish a recorded bag (like ``ros2 bag play``): ``preterm-lung replay`` and ``replay_node``.

Serialised messages are published unchanged with their recorded QoS; timing
follows the recorded log time scaled by ``rate`` and is scheduled against a
monotonic start instant (no drift accumulation).  ``/clock`` is replayed from
the recording, or synthesised from the log times (at most 100 Hz) when it
was not recorded.  A corrupt chunk is skipped with a warning naming the
simulated span it held (:class:`~.bag_reader.Gap`); playback keeps the
recorded timing across it (the span plays as silence).

This module is the one implementation: the CLI (``cli/recording_cmds.py``)
and the ROS executable (``nodes/replay_node.py``) both use
:func:`add_arguments`, :func:`check_arguments` and :func:`replay`.  rclpy is
imported only inside :func:`replay` (and the publisher helpers it calls), so
importing this module needs no ROS.
"""

from __future__ import annotations

import argparse
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

from .bag_reader import BagError, open_bag
from .definitions import CLOCK
from .ros_types import dict_to_profile, message_class, subscription_qos

if TYPE_CHECKING:  # the reader needs the mcap packages: imported where used
    from .bag_reader import Gap


#: Longest accepted ``--delay`` (a day; ``time.sleep`` overflows on larger values).
MAX_DELAY_S = 86400.0


class ReplayArgumentError(ValueError):
    """An invalid replay option (one-line, user-facing message)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The replay options (shared by ``preterm-lung replay`` and ``replay_node``)."""
    parser.add_argument("bag", help="bag directory or .mcap file")
    parser.add_argument(
        "--rate", type=float, default=1.0, help="playback rate factor, finite > 0 (default 1)"
    )
    parser.add_argument("--loop", action="store_true", help="replay until interrupted")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    parser.add_argument(
        "--delay",
        type=float,
        default=0.5,
        metavar="S",
        help="wall seconds to wait for subscribers before the first message, "
        f"0..{MAX_DELAY_S:g} (default 0.5)",
    )
    parser.add_argument(
        "--wait-for-subscribers",
        type=int,
        default=0,
        metavar="N",
        help="before playing, wait (up to 30 s) until N subscriptions are matched "
        "(summed over the replayed topics); --delay still applies after that",
    )


def check_arguments(args: argparse.Namespace) -> None:
    """Raise :class:`ReplayArgumentError` for out-of-range options (NaN and inf included)."""
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise ReplayArgumentError(f"--rate must be a finite number > 0, got {args.rate:g}")
    if not (math.isfinite(args.delay) and 0 <= args.delay <= MAX_DELAY_S):
        raise ReplayArgumentError(
            f"--delay must be between 0 and {MAX_DELAY_S:g} s, got {args.delay:g}"
        )
    if args.wait_for_subscribers < 0:
        raise ReplayArgumentError(
            f"--wait-for-subscribers must be >= 0, got {args.wait_for_subscribers}"
        )


def run_from_arguments(
    args: argparse.Namespace, warn: Callable[[str], None] | None = None
) -> tuple[int, list[Gap]]:
    """Check ``args``, open the bag (one-line errors before ROS starts), replay it.

    Returns (messages published, corrupt chunks skipped).  Raises
    :class:`ReplayArgumentError` / :class:`BagError`; ``ImportError`` if rclpy
    is missing.
    """

    check_arguments(args)
    open_bag(args.bag)  # a bad bag is a one-line error before ROS starts
    topics = ["/" + t.lstrip("/") for t in args.topics] if args.topics else None
    gaps: list[Gap] = []
    count = replay(
        args.bag,
        rate=args.rate,
        loop=args.loop,
        topics=topics,
        delay_s=args.delay,
        wait_for_subscribers=args.wait_for_subscribers,
        gaps=gaps,
        warn=warn,
    )
    return count, gaps


def gaps_summary(gaps: list[Gap]) -> str:
    """``; skipped 1 corrupt chunk (simulated 420.00-480.00 s)`` or ``""``."""
    if not gaps:
        return ""
    spans = ", ".join(
        f"{'start' if g.start_s is None else f'{g.start_s:.2f}'}-"
        f"{'end' if g.end_s is None else f'{g.end_s:.2f}'} s"
        for g in gaps[:5]
    )
    more = ", ..." if len(gaps) > 5 else ""
    plural = "s" if len(gaps) > 1 else ""
    return f"; skipped {len(gaps)} corrupt chunk{plural} (simulated {spans}{more})"


CLOCK_PERIOD_NS = 10_000_000  # synthesised /clock at most 100 Hz
BATCH = 256  # messages per prefetched batch
PREFETCH_BATCHES = 256  # bounded read-ahead (~65k messages)


class _Replayer:
    """Publishers for one bag plus the timing loop."""

    def __init__(self, node: Any, bag: Any, topics: Iterable[str] | None) -> None:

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
    gaps: list[Gap] | None = None,
    warn: Callable[[str], None] | None = None,
) -> int:
    """Replay ``bag_path``; return the number of messages published.

    Initialises rclpy (and creates a ``replay_node``) unless ``node`` is given.
    ``delay_s``: wall time between creating the publishers and the first
    message, so that subscribers discover them (as ``ros2 bag play --delay``).
    ``wait_for_subscribers``: first wait (up to ``wait_timeout_s``) until that
    many subscriptions are matched, summed over the replayed topics; then
    ``delay_s`` still applies.
    ``gaps``: filled with the corrupt chunks skipped (each also reported to
    ``warn``, default the node's logger, as the reader meets it).
    Raises :class:`BagError` for unusable bags or topics not in the bag,
    ``ValueError`` for a rate that is not finite and > 0.
    """

    if not (math.isfinite(rate) and rate > 0):
        raise ValueError("rate must be a finite number > 0")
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
    report = warn or node.get_logger().warning
    seen: list[Gap] = [] if gaps is None else gaps

    def on_gap(gap: Gap) -> None:
        if all(g.offset != gap.offset for g in seen):
            seen.append(gap)
        report(f"skipping {gap.describe()}")

    bag.on_gap = on_gap
    try:
        player = _Replayer(node, bag, topics)
        if wait_for_subscribers > 0:
            player.wait_for_subscribers(wait_for_subscribers, wait_timeout_s)
        time.sleep(min(max(0.0, delay_s), MAX_DELAY_S))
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
