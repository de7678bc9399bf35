"""rclpy QoS profiles built from the interface contract (:mod:`..interface.contract`).

The profiles, and why each topic has its own, are defined once in the
contract; this module only turns them into ``rclpy.qos.QoSProfile`` objects.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from preterm_lung_sim.interface import contract as c


def profile(spec: c.QosSpec) -> QoSProfile:
    """The rclpy profile of a contract QoS spec."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST if spec.history == "keep_last" else HistoryPolicy.KEEP_ALL,
        depth=spec.depth,
        reliability=(ReliabilityPolicy.RELIABLE if spec.reliability == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE),
    )


STREAM_QOS = profile(c.STREAM_QOS)
BREATH_QOS = profile(c.BREATH_QOS)
COMMAND_QOS = profile(c.COMMAND_QOS)
COMMAND_VOLATILE_QOS = profile(c.COMMAND_VOLATILE_QOS)
CLOCK_QOS = profile(c.CLOCK_QOS)
ACK_QOS = profile(c.ACK_QOS)
DIAGNOSTICS_QOS = profile(c.DIAGNOSTICS_QOS)
WAVEFORM_QOS = profile(c.WAVEFORM_QOS)
STREAM_TOPICS = c.STREAM_TOPICS
COMMAND_TOPICS = c.COMMAND_TOPICS
