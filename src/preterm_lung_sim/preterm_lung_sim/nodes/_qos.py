"""QoS profiles shared by the patient node, the CPAP controller and the tools.

=====================  ===========  ===============  ============  ==========================
topic                  reliability  durability       history       why
=====================  ===========  ===============  ============  ==========================
streams (``state``,    reliable     volatile         keep_last 100 a patient running faster than
``alveolar_pressure``,                                             real time does not drop
``pleural_pressure``,                                              samples for a subscriber
``flow``, ``volume``)                                              that keeps up on average
``breath``             reliable     transient_local  keep_last 1000 late joiners get the recent
                                                                   breath history
commands               reliable     transient_local  keep_last 1   "latched": a patient started
(``cpap_pressure``,                                                late gets the last setting;
``larynx_resistance``)                                             publishers AND subscribers
                                                                   must use this profile
``/clock``             best_effort  volatile         keep_last 1   as rclcpp ``ClockQoS`` and
                                                                   rclpy's TimeSource subscription
``/diagnostics``       reliable     volatile         keep_last 10  ROS default
``breath_ack``         reliable     volatile         keep_last 100 lockstep acknowledgements
(controller -> patient)                                            (``breath_sync``)
=====================  ===========  ===============  ============  ==========================

``preterm_lung_sim.recording.qos.default_qos(topic)`` gives the same profiles in
the rosbag2 YAML form (offered QoS stored in a bag); a test checks they agree.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# The rosbag2 YAML form of these profiles (``recording.qos.default_qos``) lives
# in the recording library, which needs no rclpy; the depths are defined there.
from preterm_lung_sim.recording.qos import BREATH_DEPTH, STREAM_DEPTH

STREAM_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=STREAM_DEPTH,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)
BREATH_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=BREATH_DEPTH,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
COMMAND_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE,
)
ACK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=100,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)

STREAM_TOPICS = ("alveolar_pressure", "pleural_pressure", "flow", "volume", "state")
COMMAND_TOPICS = ("cpap_pressure", "larynx_resistance")
