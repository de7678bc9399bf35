#!/usr/bin/env python3
"""A CPAP controller that sees only what a device measures (README, docs/trials.md).

One rule, two ways to run it:

* ``DeviceCpap``: a plain Python class (``reset`` per infant, ``decide`` per breath),
  run in process: ``PYTHONPATH=examples preterm-lung trial --cohort ... --policy
  device_cpap_controller:DeviceCpap --observation device``;
* ``main()``: the same class as a plain rclpy node: subscribes ``device_breath``
  (preterm_lung_msgs/DeviceBreath), publishes ``cpap_pressure`` (std_msgs/Float64,
  latched) and, after every breath, ``breath_ack`` (std_msgs/UInt32, the breath index)
  so a trial runs it in lockstep: ``preterm-lung trial --cohort ... --controller
  "python3 examples/device_cpap_controller.py" --observation device``.

Rule: the median measured V_T of the first 60 breaths is the infant's baseline; CPAP
5 cmH2O once the median of the last 20 falls below 85% of it (the ``vt_drop``
reference with ``window_breaths=20``).
"""

from __future__ import annotations

import statistics


class DeviceCpap:
    OBSERVATIONS = ("device",)  # reads only the device's fields (DeviceBreath.msg)

    def reset(self, context: object = None) -> None:  # a new infant
        self.first: list[float] = []
        self.recent: list[float] = []
        self.sent = False

    def decide(self, obs: dict[str, float]) -> float | None:  # one completed breath
        vt = obs["tidal_volume_ml"]
        if self.sent or vt != vt:  # CPAP already on, or NaN: nothing measured
            return None
        if len(self.first) < 60:
            self.first.append(vt)
            return None
        self.recent = (self.recent + [vt])[-20:]
        if len(self.recent) == 20 and \
                statistics.median(self.recent) < 0.85 * statistics.median(self.first):
            self.sent = True
            return 5.0  # CPAP, cmH2O
        return None  # no change


def main() -> None:
    # ROS imported here, so that --policy loads the class without a ROS environment
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64, UInt32

    from preterm_lung_msgs.msg import DeviceBreath

    rclpy.init()
    node = rclpy.create_node("device_cpap")
    rule = DeviceCpap()
    rule.reset()  # one bed = one infant
    fields = [f for f in DeviceBreath.get_fields_and_field_types() if f != "header"]
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

    def on_breath(msg: DeviceBreath) -> None:
        cmh2o = rule.decide({f: getattr(msg, f) for f in fields})
        if cmh2o is not None:
            cpap.publish(Float64(data=cmh2o))
        ack.publish(UInt32(data=msg.breath_index))  # after the command: "ready for the next"

    node.create_subscription(DeviceBreath, "device_breath", on_breath, 100)  # subscriptions
    cpap = node.create_publisher(Float64, "cpap_pressure", latched)           # first, then
    ack = node.create_publisher(UInt32, "breath_ack", 100)                    # publishers
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
