#!/usr/bin/env python3
"""A plain rclpy CPAP controller that reads only what a device measures (docs/trials.md).

Subscribes ``device_breath`` (preterm_lung_msgs/DeviceBreath), publishes
``cpap_pressure`` (std_msgs/Float64) and, after every breath, ``breath_ack``
(std_msgs/UInt32, the breath index) so a trial runs it in lockstep.  Rule: the
median measured V_T of the first 60 breaths is the infant's baseline; CPAP 5
cmH2O once the median of the last 20 falls below 85% of it.

    preterm-lung trial --controller "python3 examples/device_cpap_controller.py" \\
        --observation device --suite smoke --out trials/device_example
"""

from __future__ import annotations

import statistics

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, UInt32

from preterm_lung_msgs.msg import DeviceBreath


class DeviceCpap(Node):
    def __init__(self) -> None:
        super().__init__("device_cpap")
        self.first: list[float] = []
        self.recent: list[float] = []
        self.sent = False
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.cpap = self.create_publisher(Float64, "cpap_pressure", latched)
        self.create_subscription(DeviceBreath, "device_breath", self.on_breath, 100)
        self.ack = self.create_publisher(UInt32, "breath_ack", 100)  # last: "I am ready"

    def on_breath(self, msg: DeviceBreath) -> None:
        vt = msg.tidal_volume_ml
        if not self.sent and vt == vt:  # NaN: nothing measured
            if len(self.first) < 60:
                self.first.append(vt)
            else:
                self.recent = (self.recent + [vt])[-20:]
                if len(self.recent) == 20 and statistics.median(self.recent) \
                        < 0.85 * statistics.median(self.first):
                    self.cpap.publish(Float64(data=5.0))
                    self.sent = True
        self.ack.publish(UInt32(data=msg.breath_index))  # after the command


def main() -> None:
    rclpy.init()
    node = DeviceCpap()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
