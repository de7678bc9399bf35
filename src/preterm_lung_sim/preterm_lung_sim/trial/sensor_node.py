"""``trial_sensor`` node: the CPAP device between the patient and a ``device`` controller.

Started by a trial with ``--observation device`` (``python -m
preterm_lung_sim.trial.sensor_node``).  The patient runs in ``publish_mode``
breaths with ``breath_waveforms``; this node reads each ``breath_waveform``
(the breath's 100 Hz P_ao, flow and volume), runs the device model
(:class:`preterm_lung_sim.sensors.Device`, seeded by ``seed``) and publishes
``device_breath`` (preterm_lung_msgs/DeviceBreath) with the waveform's stamp
and breath index.  It never reads ``breath``: in a device trial a subscriber of
``breath`` is the controller reading the model's truth, a fault the scorecard
names.  Parameters: ``seed`` and :data:`preterm_lung_sim.sensors.SENSOR_PARAMETERS`.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
from rclpy.node import Node

from preterm_lung_msgs.msg import BreathWaveform, DeviceBreath
from preterm_lung_sim.interface.contract import BREATH_QOS, INFANT_SEED, WAVEFORM_QOS
from preterm_lung_sim.model.params import ParameterError
from preterm_lung_sim.nodes import _qos
from preterm_lung_sim.nodes._startup import declare_given
from preterm_lung_sim.nodes.lockstep import run_controller
from preterm_lung_sim.sensors import DEVICE_FIELDS, SENSOR_PARAMETERS, Device, SensorConfig

NODE_NAME = "trial_sensor"


class SensorNode(Node):
    """breath_waveform -> the device model -> device_breath."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        seed = INFANT_SEED.check(declare_given(self, INFANT_SEED.name, INFANT_SEED.default,
                                               INFANT_SEED.description, INFANT_SEED.allowed()))
        given = {p.name: declare_given(self, p.name, p.default, p.description, p.allowed())
                 for p in SENSOR_PARAMETERS}
        config = SensorConfig.make(given)  # ParameterError, one line
        self.device = Device(config, seed)
        self.pub = self.create_publisher(DeviceBreath, "device_breath", _qos.profile(BREATH_QOS))
        self.create_subscription(BreathWaveform, "breath_waveform", self._on_waveform,
                                 _qos.profile(WAVEFORM_QOS))
        self.get_logger().info(f"device: seed {seed}, " + ", ".join(
            f"{k}={v}" for k, v in config.values))

    def _on_waveform(self, msg: BreathWaveform) -> None:
        p_ao = np.asarray(msg.p_ao_cmh2o, float)
        obs = self.device.observe(np.asarray(msg.t_s, float), p_ao,
                                  np.asarray(msg.flow_ml_s, float),
                                  np.asarray(msg.volume_ml, float), int(msg.breath_index),
                                  float(p_ao[-1]) if len(p_ao) else 0.0)
        out = DeviceBreath()
        out.header.stamp = msg.header.stamp
        for name in DEVICE_FIELDS:
            setattr(out, name, int(obs[name]) if name == "breath_index" else float(obs[name]))
        self.pub.publish(out)


def main(args: list[str] | None = None) -> int:
    """Entry point (started by a trial: ``python -m preterm_lung_sim.trial.sensor_node``)."""
    return run_controller(SensorNode, args, NODE_NAME, (ParameterError,))


if __name__ == "__main__":
    sys.exit(main())
