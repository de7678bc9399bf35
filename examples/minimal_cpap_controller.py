"""Minimal CPAP controller: 5 cmH2O once F_rec,EI < trigger_frec. Copy it and edit on_breath.

Plain rclpy, default QoS. Run it against a patient (same ROS_DOMAIN_ID), or score it:
    preterm-lung trial --controller "python3 examples/minimal_cpap_controller.py" --suite smoke
It sends no breath_ack, so the patient runs free; subclass
preterm_lung_sim.nodes.lockstep.LockstepController instead for reproducible trials.
"""
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64

from preterm_lung_msgs.msg import BreathMetrics


class MinimalCpap(Node):
    def __init__(self) -> None:
        super().__init__("minimal_cpap")
        self.trigger = self.declare_parameter("trigger_frec", 0.9).value
        self.cpap_on = False
        self.create_subscription(BreathMetrics, "breath", self.on_breath, 10)
        self.pub = self.create_publisher(Float64, "cpap_pressure", 10)

    def on_breath(self, msg: BreathMetrics) -> None:
        if not self.cpap_on and msg.f_rec_ei < self.trigger:
            self.pub.publish(Float64(data=5.0))  # cmH2O, accepted range [0, 30]
            self.cpap_on = True
            self.get_logger().info(f"F_rec,EI {msg.f_rec_ei:.3f}: CPAP 5 cmH2O")


def main() -> None:
    rclpy.init()
    node = MinimalCpap()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
