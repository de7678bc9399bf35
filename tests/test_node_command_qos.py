"""A default-QoS command publisher: the command applies and the log says so (issue 15 item 5).

The patient reads each command topic with a latched (transient_local) and a
volatile reader.  A default-QoS publisher (``ros2 topic pub``,
``create_publisher(Float64, "cpap_pressure", 10)``) cannot match the latched
one; rclpy's default event message for that ("offering incompatible QoS. No
messages will be received from it") was logged although the volatile reader
applies the command.  The node now handles the latched reader's
incompatible-QoS event and logs what happens.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import ProcessGroup
from test_node_support import RosClient, diag_values, start_node

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from preterm_lung_sim.nodes import _qos  # noqa: E402


def test_default_qos_command_publisher_is_reported_truthfully(ros_env: dict[str, str],
                                                              tmp_path: Path) -> None:
    log = tmp_path / "patient.log"
    with ProcessGroup(env=ros_env) as pg:
        client = RosClient("default_qos_commander")
        try:
            diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)
            pub = client.node.create_publisher(Float64, "cpap_pressure", 10)  # default QoS
            patient = start_node(pg, "patient_node", ["-p", "real_time_factor:=1.0"], log=log)
            client.wait_for(lambda: pub.get_subscription_count() > 0, 90,
                            "the patient's volatile command reader", patient)

            def applied() -> bool:
                pub.publish(Float64(data=3.0))
                return bool(diag.msgs) and diag_values(diag.last).get(
                    "cpap_pressure_cmh2o") == "3"
            client.wait_for(applied, 30, "CPAP 3 in the diagnostics", patient)
            client.wait_for(lambda: "volatile (default QoS) publisher on /cpap_pressure"
                            in log.read_text(), 10, "the node's note on the publisher", patient)
        finally:
            client.close()
    text = log.read_text()
    assert "cpap_pressure = 3 from t" in text
    # the publisher's node by name, unless DDS has not told the patient its name yet
    assert "(default_qos_commander)" in text or "(its node is not discovered yet)" in text
    assert "incompatible QoS" not in text and "No messages will be received" not in text, text
