"""``trial_device`` node: optional device realism between a controller and the patient.

**Beyond the paper; off by default** (``preterm-lung trial --cpap-rise-time-s``,
``--command-delay-s``, ``--sensor-noise``).  The trial then starts the patient
with its ``breath``, ``cpap_pressure`` and ``breath_ack`` remapped into
``/_device/`` and this node in between, so the controller still uses the plain
names and needs no change:

* ``/_device/breath`` -> ``breath``: every float measurement of the breath
  (volumes, pressures, compliances, resistances, rate, minute ventilation,
  F_rec,EI) gets seeded Gaussian noise, relative SD ``sensor_noise``
  (F_rec,EI: absolute SD ``sensor_noise`` x 0.1, clipped to [0, 1]); times,
  indices, flags and the applied commands are passed unchanged.  Seed
  ``noise_seed``: the same trial gives the same noise.
* ``cpap_pressure`` -> ``/_device/cpap_pressure``: a command is delivered
  ``command_delay_s`` simulated seconds after the breath on which it was sent,
  and the delivered CPAP follows the commanded one with a first-order rise,
  time constant ``cpap_rise_time_s``, updated once per breath
  (``p += (u - p) (1 - exp(-T / tau))``, T the breath duration; within
  0.01 cmH2O it snaps to u).  ``larynx_resistance`` is only delayed.
* ``breath_ack`` -> ``/_device/breath_ack``: forwarded after the commands due
  for that breath, so lockstep still closes the loop at the breath boundary.

Resolution is one breath (the patient publishes per breath in trials).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Any

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64, UInt32

from preterm_lung_msgs.msg import BreathMetrics
from preterm_lung_sim.interface.contract import INFANT_SEED, ParamSpec
from preterm_lung_sim.model.ranges import ParameterError
from preterm_lung_sim.nodes import _qos
from preterm_lung_sim.nodes._startup import declare_given
from preterm_lung_sim.nodes.lockstep import run_controller

PREFIX = "/_device"
NOISY_FIELDS = ("tidal_volume_ml", "eelv_ml", "eilv_ml", "pip_cmh2o", "c_l_ml_cmh2o",
                "c_w_ml_cmh2o", "c_rs_ml_cmh2o", "r_rs_min_cmh2o_s_l", "r_rs_max_cmh2o_s_l",
                "minute_ventilation_ml_min", "rate_br_min")
SNAP_CMH2O = 0.01
#: The device's parameters (one range each: ``preterm-lung trial``'s --cpap-rise-time-s,
#: --command-delay-s, --sensor-noise and --noise-seed check the same specs).
DEVICE_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("cpap_rise_time_s", "double", 0.0,
              "first-order CPAP rise time constant (simulated s, updated per breath)",
              0.0, 3600.0),
    ParamSpec("command_delay_s", "double", 0.0,
              "commands reach the patient this many simulated s later", 0.0, 3600.0),
    ParamSpec("sensor_noise", "double", 0.0,
              "relative Gaussian noise on the breath metrics the controller sees", 0.0, 1.0),
    dataclasses.replace(INFANT_SEED, name="noise_seed", description="seed of the sensor noise"),
)
DEVICE_PARAM_BY_NAME = {p.name: p for p in DEVICE_PARAMETERS}


class TrialDevice(Node):
    """Relays breath, commands and acks with noise, delay and rise time."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("trial_device", **kwargs)
        self.cfg: dict[str, float] = {
            p.name: float(p.check(declare_given(self, p.name, p.default, p.description,
                                                p.allowed())))
            for p in DEVICE_PARAMETERS}  # ParameterError, one line
        self.rng = np.random.default_rng(int(self.cfg["noise_seed"]))
        self.queue: list[tuple[float, str, float]] = []  # (due time, topic, value)
        self.target_cpap: float | None = None
        self.delivered_cpap = 0.0
        self.last_t = 0.0
        self.pub = {
            "cpap_pressure": self.create_publisher(Float64, f"{PREFIX}/cpap_pressure",
                                                   _qos.COMMAND_QOS),
            "larynx_resistance": self.create_publisher(Float64, f"{PREFIX}/larynx_resistance",
                                                       _qos.COMMAND_QOS),
        }
        self.pub_breath = self.create_publisher(BreathMetrics, "breath", _qos.BREATH_QOS)
        for name in ("cpap_pressure", "larynx_resistance"):
            self.create_subscription(Float64, name, self._command_cb(name), 10)
        self.create_subscription(UInt32, "breath_ack", self._on_ack, _qos.ACK_QOS)
        self.create_subscription(BreathMetrics, f"{PREFIX}/breath", self._on_breath,
                                 _qos.BREATH_QOS)
        # the ack relay appears only once the controller publishes acks, so a controller
        # without acks does not put the patient into lockstep through this node
        self.pub_ack: Any = None
        self.create_timer(0.05, self._check_ack_publisher)
        self.get_logger().info("device: " + ", ".join(f"{k}={v:g}" for k, v in self.cfg.items()))

    def _command_cb(self, name: str) -> Any:
        def callback(msg: Float64) -> None:
            due = self.last_t + self.cfg["command_delay_s"]
            self.queue.append((due, name, float(msg.data)))
            if self.cfg["command_delay_s"] == 0.0:
                self._release(self.last_t)
        return callback

    def _release(self, t_s: float) -> None:
        """Deliver (or, for CPAP with a rise time, start following) what is due."""
        due = [q for q in self.queue if q[0] <= t_s + 1e-9]
        self.queue = [q for q in self.queue if q[0] > t_s + 1e-9]
        for _, name, value in due:
            if name == "cpap_pressure" and self.cfg["cpap_rise_time_s"] > 0.0 \
                    and math.isfinite(value):
                self.target_cpap = value
            else:
                self.pub[name].publish(Float64(data=value))
                if name == "cpap_pressure" and math.isfinite(value):
                    self.delivered_cpap = value

    def _rise(self, duration_s: float) -> None:
        if self.target_cpap is None or self.delivered_cpap == self.target_cpap:
            return
        alpha = 1.0 - math.exp(-duration_s / self.cfg["cpap_rise_time_s"])
        value = self.delivered_cpap + (self.target_cpap - self.delivered_cpap) * alpha
        if abs(value - self.target_cpap) < SNAP_CMH2O:
            value = self.target_cpap
        self.delivered_cpap = value
        self.pub["cpap_pressure"].publish(Float64(data=value))

    def _on_breath(self, msg: BreathMetrics) -> None:
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self.last_t = t
        self._release(t)
        self._rise(msg.duration_s)
        sd = self.cfg["sensor_noise"]
        if sd > 0.0:
            for name in NOISY_FIELDS:
                value = getattr(msg, name)
                if math.isfinite(value):
                    setattr(msg, name, value * (1.0 + sd * float(self.rng.standard_normal())))
            noisy = msg.f_rec_ei + 0.1 * sd * float(self.rng.standard_normal())
            msg.f_rec_ei = min(max(noisy, 0.0), 1.0)
        self.pub_breath.publish(msg)

    def _check_ack_publisher(self) -> None:
        if self.pub_ack is None and self.count_publishers("/breath_ack") > 0:
            self.pub_ack = self.create_publisher(UInt32, f"{PREFIX}/breath_ack", _qos.ACK_QOS)

    def _on_ack(self, msg: UInt32) -> None:
        self._release(self.last_t)
        if self.pub_ack is None:
            self._check_ack_publisher()
        if self.pub_ack is not None:
            self.pub_ack.publish(msg)


def main(args: list[str] | None = None) -> int:
    """Entry point (started by the trial: ``python -m preterm_lung_sim.trial.device_node``)."""
    return run_controller(TrialDevice, args, "trial_device", (ParameterError,))


if __name__ == "__main__":
    sys.exit(main())
