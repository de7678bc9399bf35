"""Helpers shared by the recorder and replay nodes (imported only with rclpy).

* message classes from type strings (``pkg/msg/Type`` -> ``pkg.msg.Type``),
* rosbag2-style QoS dicts <-> ``rclpy.qos.QoSProfile``,
* the simulated-time stamp of a CDR-serialised message read from its bytes.
"""

from __future__ import annotations

import importlib
import struct
from typing import Any

from .definitions import CLOCK, COMMAND_TOPICS, TOPIC_TYPES, normalize_type
from .qos import INFINITE

#: Types whose first field is a ``std_msgs/Header`` or ``builtin_interfaces/Time``.
STAMPED_TYPES = frozenset(
    {
        "preterm_lung_msgs/msg/RespiratoryState",
        "preterm_lung_msgs/msg/BreathMetrics",
        "diagnostic_msgs/msg/DiagnosticArray",
        CLOCK,
    }
)


def message_class(msgtype: str) -> Any:
    """Import the rclpy message class of ``msgtype`` (raises ImportError/AttributeError)."""
    pkg, _, name = normalize_type(msgtype).split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def leading_stamp_ns(data: bytes) -> int | None:
    """Nanoseconds of a leading ``builtin_interfaces/Time`` in a CDR buffer (little endian)."""
    if len(data) < 12 or data[1] != 0x01:  # CDR_LE encapsulation
        return None
    sec, nanosec = struct.unpack_from("<iI", data, 4)
    value = sec * 1_000_000_000 + nanosec
    return value if value > 0 else None


def default_type(topic: str) -> str | None:
    """Type of a patient topic, matched on its last name component(s)."""
    if topic in TOPIC_TYPES:
        return TOPIC_TYPES[topic]
    base = "/" + topic.rstrip("/").rsplit("/", 1)[-1]
    return TOPIC_TYPES.get(base)


def subscription_qos(topic: str) -> Any:
    """QoS the recorder requests (compatible with the patient's publishers)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    base = "/" + topic.rstrip("/").rsplit("/", 1)[-1]
    if base in COMMAND_TOPICS:
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
    if base == "/clock":
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=10,
            reliability=ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.VOLATILE,
        )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=100,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def _duration_dict(duration: Any) -> dict[str, int]:
    ns = int(getattr(duration, "nanoseconds", 0))
    if ns <= 0 or ns >= INFINITE["sec"] * 1_000_000_000:
        return dict(INFINITE)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _policy_name(policy: Any) -> str:
    name = getattr(policy, "name", str(policy))
    return name.lower().replace("system_default", "system_default")


def profile_to_dict(qos: Any) -> dict[str, Any]:
    """``rclpy.qos.QoSProfile`` -> rosbag2 YAML mapping."""
    return {
        "history": _policy_name(qos.history),
        "depth": int(qos.depth),
        "reliability": _policy_name(qos.reliability),
        "durability": _policy_name(qos.durability),
        "deadline": _duration_dict(qos.deadline),
        "lifespan": _duration_dict(qos.lifespan),
        "liveliness": _policy_name(qos.liveliness),
        "liveliness_lease_duration": _duration_dict(qos.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def dict_to_profile(profile: dict[str, Any] | None, topic: str) -> Any:
    """rosbag2 YAML mapping -> ``QoSProfile`` for a replay publisher (durations ignored)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if not profile:
        return subscription_qos(topic)
    reliability = str(profile.get("reliability", "reliable")).upper()
    durability = str(profile.get("durability", "volatile")).upper()
    history = str(profile.get("history", "keep_last")).upper()
    depth = max(1, int(profile.get("depth", 10) or 10))
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if history == "KEEP_ALL" else HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=getattr(ReliabilityPolicy, reliability, ReliabilityPolicy.RELIABLE),
        durability=getattr(DurabilityPolicy, durability, DurabilityPolicy.VOLATILE),
    )
