"""QoS profiles in the rosbag2 (metadata version 9, Jazzy) YAML form.

rosbag2 stores, per topic, the list of QoS profiles offered by the recorded
publishers as a YAML sequence of mappings with string policy names
(``keep_last``, ``reliable``, ``transient_local`` ...) and ``{sec, nsec}``
durations.  The MCAP channel metadata key ``offered_qos_profiles`` holds the
same sequence serialised as a YAML string.
"""

from __future__ import annotations

from typing import Any

import yaml

from preterm_lung_sim.interface import contract

#: RMW_DURATION_INFINITE as rosbag2 (Jazzy) writes it.
INFINITE = {"sec": 9223372036, "nsec": 854775807}


def qos_dict(
    reliability: str = "reliable",
    durability: str = "volatile",
    depth: int = 10,
    history: str = "keep_last",
) -> dict[str, Any]:
    """One offered QoS profile as a rosbag2 YAML mapping."""
    return {
        "history": history,
        "depth": int(depth),
        "reliability": reliability,
        "durability": durability,
        "deadline": dict(INFINITE),
        "lifespan": dict(INFINITE),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(INFINITE),
        "avoid_ros_namespace_conventions": False,
    }


def default_qos(topic: str) -> list[dict[str, Any]]:
    """Offered QoS profile list of the patient's publisher of ``topic``.

    From the interface contract (``interface.contract``), matched on the last
    name component, so ``/ns/state`` gets the ``state`` profile; unknown
    topics get the ROS default (reliable, volatile, depth 10).
    """
    try:
        spec = contract.topic(topic).qos
    except KeyError:
        return [qos_dict("reliable", "volatile", 10)]
    return [qos_dict(spec.reliability, spec.durability, spec.depth, spec.history)]


def dump_profiles(profiles: list[dict[str, Any]]) -> str:
    """Serialise a profile list to the YAML string stored in MCAP channel metadata."""
    return yaml.safe_dump(profiles, default_flow_style=False, sort_keys=False)


def parse_profiles(text: str | list | None) -> list[dict[str, Any]]:
    """Parse ``offered_qos_profiles`` (YAML string or already-parsed list)."""
    if text is None or text == "":
        return []
    data = yaml.safe_load(text) if isinstance(text, str) else text
    return [p for p in data if isinstance(p, dict)] if isinstance(data, list) else []
